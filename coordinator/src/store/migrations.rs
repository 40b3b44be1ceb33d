//! The schema migrations of `/migrations`, embedded at compile time, and the one data
//! migration SQL cannot do.
//!
//! `sqlx::migrate!` needs sqlx's `macros` feature (a proc-macro build of sqlx on 2 cores);
//! listing the files here with `include_str!` embeds the same migrations without it. A test
//! checks that every file in the folder is listed.
//!
//! Databases written before the stable encodings kept the serde JSON of `sim` structs
//! (`settings_json`, `scenario_json`, `metrics_json`). [`run`] migrates up to
//! [`PROTOBUF_COLUMNS`] (which adds the BLOB columns), converts every row's JSON into the
//! prost-encoded messages here in Rust ([`convert_json_columns`]), and only then runs the
//! migration that drops the JSON. This is the only code that still reads those serde forms.

use std::borrow::Cow;

use drfsearch_proto::v1 as pb;
use drfsearch_sim::metrics::Metrics;
use drfsearch_sim::scenario::Scenario;
use prost::Message;
use sqlx::migrate::{Migration, MigrationType, Migrator};
use sqlx::{SqlSafeStr, SqlitePool};
use tracing::info;

use super::encoding::StoredMetrics;
use super::{Columns, corrupt};
use crate::error::{Error, Result};
use crate::settings::BatchSettings;

/// The migration that adds the BLOB columns beside the JSON ones.
pub const PROTOBUF_COLUMNS: i64 = 20261218100000;

/// (version, description, SQL) of every migration, oldest first.
const MIGRATIONS: [(i64, &str, &str); 12] = [
    (
        20261201000000,
        "initial",
        include_str!("../../../migrations/20261201000000_initial.sql"),
    ),
    (
        20261214000000,
        "lease_starts_scene",
        include_str!("../../../migrations/20261214000000_lease_starts_scene.sql"),
    ),
    (
        20261214010000,
        "scene_scenarios",
        include_str!("../../../migrations/20261214010000_scene_scenarios.sql"),
    ),
    (
        PROTOBUF_COLUMNS,
        "protobuf_columns",
        include_str!("../../../migrations/20261218100000_protobuf_columns.sql"),
    ),
    (
        20261218100100,
        "drop_json_columns",
        include_str!("../../../migrations/20261218100100_drop_json_columns.sql"),
    ),
    (
        20261218200000,
        "training_rounds",
        include_str!("../../../migrations/20261218200000_training_rounds.sql"),
    ),
    (
        20261223100000,
        "at_fault",
        include_str!("../../../migrations/20261223100000_at_fault.sql"),
    ),
    (
        20261223110000,
        "cycle_split",
        include_str!("../../../migrations/20261223110000_cycle_split.sql"),
    ),
    (
        20261223200000,
        "hand_backs",
        include_str!("../../../migrations/20261223200000_hand_backs.sql"),
    ),
    (
        20261223300000,
        "worker_secrets",
        include_str!("../../../migrations/20261223300000_worker_secrets.sql"),
    ),
    (
        20261224100000,
        "shard_work",
        include_str!("../../../migrations/20261224100000_shard_work.sql"),
    ),
    (
        20261224300000,
        "client_quota",
        include_str!("../../../migrations/20261224300000_client_quota.sql"),
    ),
];

/// The migrator the store runs at start-up.
pub fn migrator() -> Migrator {
    let migrations: Vec<Migration> = MIGRATIONS
        .iter()
        .map(|(version, description, sql)| {
            Migration::new(
                *version,
                Cow::Borrowed(*description),
                MigrationType::Simple,
                sql.into_sql_str(),
                false,
            )
        })
        .collect();
    Migrator {
        migrations: Cow::Owned(migrations),
        ..Migrator::DEFAULT
    }
}

/// Migrates the database behind `pool` (one connection) to the latest schema, converting the
/// JSON columns of an older database on the way.
pub async fn run(pool: &SqlitePool) -> Result<()> {
    let m = migrator();
    m.run_to(PROTOBUF_COLUMNS, pool).await?;
    convert_json_columns(pool).await?;
    m.run(pool).await?;
    Ok(())
}

/// Whether `table` still has `column` (the JSON columns are gone once the last migration ran).
async fn has_column(pool: &SqlitePool, table: &str, column: &str) -> Result<bool> {
    let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM pragma_table_info(?1) WHERE name = ?2")
        .bind(table)
        .bind(column)
        .fetch_one(pool)
        .await
        .map_err(Error::db("reading the schema"))?;
    Ok(n > 0)
}

/// Rows converted per transaction: bounded memory and WAL growth on a large database. A window
/// is about 1 MB of JSON, a result about 2 kB.
const BATCH_ROWS: i64 = 256;
const SCENARIO_ROWS: i64 = 8;
const RESULT_ROWS: i64 = 2048;

/// One table's conversion: which rows (by rowid, oldest first, still without their BLOBs),
/// and how a row's JSON becomes its UPDATE.
struct Conversion {
    table: &'static str,
    json_column: &'static str,
    select: &'static str,
    chunk: i64,
}

/// Fills the BLOB columns of every row that has only its JSON (a database written before
/// [`PROTOBUF_COLUMNS`]). Each chunk is its own transaction and only rows whose BLOB is still
/// NULL are read, so a conversion interrupted by a crash resumes where it stopped. A row whose
/// JSON does not parse stops the migration with an error naming it, before any JSON is
/// dropped.
pub async fn convert_json_columns(pool: &SqlitePool) -> Result<()> {
    let conversions = [
        Conversion {
            table: "batches",
            json_column: "settings_json",
            select: "SELECT rowid AS row_key, id, settings_json FROM batches
                     WHERE rowid > ? AND settings_pb IS NULL ORDER BY rowid LIMIT ?",
            chunk: BATCH_ROWS,
        },
        Conversion {
            table: "scene_scenarios",
            json_column: "scenario_json",
            select: "SELECT rowid AS row_key, scene_id, scenario_json FROM scene_scenarios
                     WHERE rowid > ? AND scenario_pb IS NULL ORDER BY rowid LIMIT ?",
            chunk: SCENARIO_ROWS,
        },
        Conversion {
            table: "combination_results",
            json_column: "metrics_json",
            select: "SELECT rowid AS row_key, scene_id, combination, metrics_json FROM combination_results
                     WHERE rowid > ? AND metrics_pb IS NULL ORDER BY rowid LIMIT ?",
            chunk: RESULT_ROWS,
        },
    ];
    for c in conversions {
        if !has_column(pool, c.table, c.json_column).await? {
            continue;
        }
        let mut after = 0i64;
        let mut converted = 0u64;
        loop {
            let rows = sqlx::query(c.select)
                .bind(after)
                .bind(c.chunk)
                .fetch_all(pool)
                .await
                .map_err(Error::db("reading rows to convert"))?;
            let Some(last) = rows.last() else { break };
            after = Columns::of(c.table, last).get("row_key")?;
            let mut tx = pool
                .begin_with("BEGIN IMMEDIATE")
                .await
                .map_err(Error::db("starting a conversion transaction"))?;
            for r in &rows {
                let json: &str = Columns::of(c.table, r).get(c.json_column)?;
                match c.table {
                    "batches" => {
                        let id: String = Columns::of("batches", r).get("id")?;
                        let s: BatchSettings = serde_json::from_str(json)
                            .map_err(|e| corrupt("batches", "settings_json", &id, e))?;
                        sqlx::query("UPDATE batches SET settings_pb = ? WHERE id = ?")
                            .bind(pb::SearchSettings::from(&s).encode_to_vec())
                            .bind(&id)
                            .execute(&mut *tx)
                            .await
                            .map_err(Error::db("converting batch settings"))?;
                    }
                    "scene_scenarios" => {
                        let scene: i64 = Columns::of("scene_scenarios", r).get("scene_id")?;
                        let s: Scenario = serde_json::from_str(json)
                            .map_err(|e| corrupt("scene_scenarios", "scenario_json", scene, e))?;
                        sqlx::query(
                            "UPDATE scene_scenarios SET scenario_pb = ? WHERE scene_id = ?",
                        )
                        .bind(pb::Scenario::from(&s).encode_to_vec())
                        .bind(scene)
                        .execute(&mut *tx)
                        .await
                        .map_err(Error::db("converting a scenario window"))?;
                    }
                    _ => {
                        let r = Columns::of("combination_results", r);
                        let scene: i64 = r.get("scene_id")?;
                        let combination: i64 = r.get("combination")?;
                        let m: Metrics = serde_json::from_str(json).map_err(|e| {
                            let row = format!("{scene}/{combination}");
                            corrupt("combination_results", "metrics_json", row, e)
                        })?;
                        let stored = StoredMetrics::encode(&m, true);
                        sqlx::query(
                            "UPDATE combination_results SET metrics_pb = ?, series_pb = ?
                             WHERE scene_id = ? AND combination = ?",
                        )
                        .bind(stored.summary)
                        .bind(stored.series)
                        .bind(scene)
                        .bind(combination)
                        .execute(&mut *tx)
                        .await
                        .map_err(Error::db("converting a result"))?;
                    }
                }
            }
            tx.commit()
                .await
                .map_err(Error::db("committing a conversion"))?;
            converted += rows.len() as u64;
        }
        if converted > 0 {
            info!(
                table = c.table,
                rows = converted,
                "converted JSON to protobuf"
            );
        }
    }
    Ok(())
}

#[cfg(test)]
#[path = "migrations_fixture.rs"]
mod fixture;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::Store;
    use sqlx::sqlite::SqlitePoolOptions;

    #[test]
    fn every_migration_file_is_embedded() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../migrations");
        let mut files: Vec<String> = std::fs::read_dir(dir)
            .expect("migrations folder")
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".sql"))
            .collect();
        files.sort();
        let listed: Vec<String> = MIGRATIONS
            .iter()
            .map(|(v, d, _)| format!("{v}_{d}.sql"))
            .collect();
        assert_eq!(files, listed);
    }

    /// A database written before `scene_scenarios` keeps its scenario windows: the migration
    /// moves them out of `scenes`.
    #[tokio::test]
    async fn scenario_windows_move_out_of_scenes() {
        let dir = tempfile::tempdir().expect("temp folder");
        let path = dir.path().join("old.db");
        let old = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(super::super::options(&path).create_if_missing(true))
            .await
            .expect("creating the old database");
        let mut before = migrator();
        before.migrations.to_mut().truncate(2);
        before.run(&old).await.expect("the first two migrations");
        for sql in [
            "INSERT INTO policies (version, manifest_json, weights_sha256, weights, weights_bytes,
                 created_ms)
             VALUES ('p', '{}', printf('%064d', 0), x'00', 1, 0)",
            "INSERT INTO batches (id, status, policy_version, request_sha256, settings_json,
                 agents, steps, total_combinations, created_ms, updated_ms)
             VALUES ('b', 'running', 'p', 'h', '{}', 1, 40, 2, 0, 0)",
            "INSERT INTO scenes (id, batch_id, position, status, scene_index, start_frame,
                 scenario_json, agent_track_ids, total_combinations, done_combinations,
                 created_ms, updated_ms)
             VALUES (7, 'b', 0, 'running', 0, 10, '{\"window\": 1}', '[3]', 2, 1, 0, 0)",
        ] {
            sqlx::query(sql).execute(&old).await.expect(sql);
        }
        old.close().await;

        let old = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(super::super::options(&path))
            .await
            .expect("reopening the old database");
        migrator()
            .run_to(20261214010000, &old)
            .await
            .expect("migrating to scene_scenarios");
        let window: String =
            sqlx::query_scalar("SELECT scenario_json FROM scene_scenarios WHERE scene_id = 7")
                .fetch_one(&old)
                .await
                .expect("the moved window");
        assert_eq!(window, r#"{"window": 1}"#);
        let columns: Vec<String> =
            sqlx::query_scalar("SELECT name FROM pragma_table_info('scenes')")
                .fetch_all(&old)
                .await
                .expect("columns of scenes");
        assert!(columns.contains(&"done_combinations".to_string()));
        assert!(!columns.contains(&"scenario_json".to_string()));
        // The next step converts that JSON: settings that are not a batch's stop the
        // migration with an error naming the row, and the JSON stays.
        old.close().await;
        let err = Store::open(&path)
            .await
            .expect_err("not a batch's settings");
        assert!(err.to_string().contains("unreadable"), "{err}");
    }
}
