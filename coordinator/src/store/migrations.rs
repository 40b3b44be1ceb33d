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
//!
//! Databases written before the columnar results kept one `combination_results` row per
//! combination. [`run`] migrates up to [`SHARD_RESULTS`] (which adds `shard_results`), turns
//! each done shard's rows into its `shard_results` row ([`convert_combination_rows`]), and
//! only then runs the migration that replaces the table with a view.

use std::borrow::Cow;

use drfsearch_proto::v1 as pb;
use drfsearch_sim::metrics::Metrics;
use drfsearch_sim::scenario::Scenario;
use prost::Message;
use sqlx::migrate::{Migration, MigrationType, Migrator};
use sqlx::{SqlSafeStr, SqlitePool};
use tracing::info;

use drfsearch_proto::convert::columns::{self, Expected, SeriesKept, to_columns};
use drfsearch_sim::search::CombinationResult;

use super::encoding::{StoredMetrics, StoredShard, Verdict, verdicts_json};
use super::{Columns, corrupt};
use crate::error::{Error, Result};
use crate::settings::BatchSettings;

/// The migration that adds the BLOB columns beside the JSON ones.
pub const PROTOBUF_COLUMNS: i64 = 20261218100000;

/// The migration that adds `shard_results` beside the per-combination rows.
pub const SHARD_RESULTS: i64 = 20261224400000;

/// (version, description, SQL) of every migration, oldest first.
const MIGRATIONS: [(i64, &str, &str); 16] = [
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
    (
        SHARD_RESULTS,
        "shard_results",
        include_str!("../../../migrations/20261224400000_shard_results.sql"),
    ),
    (
        20261224400100,
        "combination_results_view",
        include_str!("../../../migrations/20261224400100_combination_results_view.sql"),
    ),
    (
        20261224900000,
        "window_refs",
        include_str!("../../../migrations/20261224900000_window_refs.sql"),
    ),
    (
        20261225000000,
        "scene_end_indexes",
        include_str!("../../../migrations/20261225000000_scene_end_indexes.sql"),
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
    m.run_to(SHARD_RESULTS, pool).await?;
    convert_combination_rows(pool).await?;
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

/// Shards converted per transaction (a shard holds up to a few thousand rows).
const SHARD_CHUNK: i64 = 32;

/// Whether `name` is a table (the per-combination rows are a view once the last migration
/// ran).
async fn is_table(pool: &SqlitePool, name: &str) -> Result<bool> {
    let n: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM sqlite_master WHERE type = 'table' AND name = ?")
            .bind(name)
            .fetch_one(pool)
            .await
            .map_err(Error::db("reading the schema"))?;
    Ok(n > 0)
}

/// Writes every done shard's `combination_results` rows as its `shard_results` row (a
/// database written before [`SHARD_RESULTS`]): its columns are rebuilt from each row's stored
/// metrics, its series from the rows that kept theirs, and its verdicts are those the rows
/// state (the at-fault ones NULL where the rows' are). Each chunk of shards is its own
/// transaction and only shards without a row are read, so an interrupted conversion resumes
/// where it stopped. A done shard whose rows do not cover its range, or whose metrics do not
/// decode, stops the migration with an error naming it, before the rows are dropped.
pub async fn convert_combination_rows(pool: &SqlitePool) -> Result<()> {
    if !is_table(pool, "combination_results").await? {
        return Ok(());
    }
    let mut after = 0i64;
    let mut converted = 0u64;
    loop {
        let shards = sqlx::query(
            "SELECT id, scene_id, combination_start, combination_end FROM shards h
             WHERE id > ? AND status = 'done'
               AND NOT EXISTS (SELECT 1 FROM shard_results r WHERE r.shard_id = h.id)
             ORDER BY id LIMIT ?",
        )
        .bind(after)
        .bind(SHARD_CHUNK)
        .fetch_all(pool)
        .await
        .map_err(Error::db("reading shards to convert"))?;
        let Some(last) = shards.last() else { break };
        after = Columns::of("shards", last).get("id")?;
        let mut tx = pool
            .begin_with("BEGIN IMMEDIATE")
            .await
            .map_err(Error::db("starting a conversion transaction"))?;
        for h in &shards {
            let h = Columns::of("shards", h);
            let shard: i64 = h.get("id")?;
            let scene: i64 = h.get("scene_id")?;
            let start: u64 = h.int("combination_start")?;
            let end: u64 = h.int("combination_end")?;
            let rows = sqlx::query(
                "SELECT combination, distance, accidents, cost, metrics_pb, series_pb,
                        at_fault IS NULL AS unclassified, created_ms
                 FROM combination_results
                 WHERE scene_id = ? AND combination >= ? AND combination < ?
                 ORDER BY combination",
            )
            .bind(scene)
            .bind(start as i64)
            .bind(end as i64)
            .fetch_all(&mut *tx)
            .await
            .map_err(Error::db("reading results to convert"))?;
            let Some(stored) = shard_from_rows(shard, start, end, &rows)? else {
                continue;
            };
            let created: i64 = rows
                .iter()
                .filter_map(|r| Columns::of("combination_results", r).get("created_ms").ok())
                .min()
                .unwrap_or(0);
            let insert = sqlx::query(
                "INSERT INTO shard_results (shard_id, scene_id, combination_start, combinations,
                     columns_pb, series_pb, verdicts, best_combination, best_cost,
                     best_distance, best_accidents, created_ms)
                 VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            );
            stored
                .bind_row(insert, shard, scene, start, created)
                .execute(&mut *tx)
                .await
                .map_err(Error::db("converting a shard's results"))?;
            converted += 1;
        }
        tx.commit()
            .await
            .map_err(Error::db("committing a conversion"))?;
    }
    if converted > 0 {
        info!(
            shards = converted,
            "converted per-combination rows to shard rows"
        );
    }
    Ok(())
}

/// A done shard's `shard_results` row from its per-combination rows (`None`: a shard of an
/// empty range, which has none).
fn shard_from_rows(
    shard: i64,
    start: u64,
    end: u64,
    rows: &[sqlx::sqlite::SqliteRow],
) -> Result<Option<StoredShard>> {
    let bad = |why: String| {
        corrupt(
            "combination_results",
            "combination",
            format!("shard {shard}"),
            why,
        )
    };
    if rows.len() as u64 != end.saturating_sub(start) {
        return Err(bad(format!(
            "{} rows for the done shard's {} combinations {start}..{end}",
            rows.len(),
            end.saturating_sub(start)
        )));
    }
    let mut results = Vec::with_capacity(rows.len());
    let mut series = Vec::new();
    let mut unclassified = Vec::with_capacity(rows.len());
    for (k, r) in rows.iter().enumerate() {
        let r = Columns::of("combination_results", r);
        let index: u64 = r.int("combination")?;
        if index != start + k as u64 {
            return Err(bad(format!("combination {} is missing", start + k as u64)));
        }
        let at = || format!("{shard}/{index}");
        let summary: Option<&[u8]> = r.get("metrics_pb")?;
        let summary =
            summary.ok_or_else(|| corrupt("combination_results", "metrics_pb", at(), "NULL"))?;
        let kept: Option<&[u8]> = r.get("series_pb")?;
        let metrics = pb::Metrics::decode(summary)
            .map_err(|e| corrupt("combination_results", "metrics_pb", at(), e))?;
        if let Some(s) = kept {
            let s = pb::Metrics::decode(s)
                .map_err(|e| corrupt("combination_results", "series_pb", at(), e))?;
            series.push(pb::CombinationSeries {
                index,
                series: Some(s),
            });
        }
        let wire = pb::CombinationResult {
            index,
            terms: Some(pb::CostTerms {
                distance: r.get("distance")?,
                accidents: r.int("accidents")?,
            }),
            cost: r.get("cost")?,
            metrics: Some(metrics),
        };
        results.push(
            CombinationResult::try_from(&wire)
                .map_err(|e| corrupt("combination_results", "metrics_pb", at(), e))?,
        );
        unclassified.push(r.get::<bool>("unclassified")?);
    }
    let mut c = to_columns(&results, SeriesKept::MostCritical(0));
    c.series = series;
    let want = Expected {
        range: start..end,
        steps: c.steps,
    };
    let at = columns::check(&c, &want).map_err(|v| bad(v.to_string()))?;
    let verdicts = verdicts_json((0..results.len()).map(|k| Verdict {
        at_fault: if unclassified[k] {
            None
        } else {
            Some(columns::at_fault_summary(&c, &at, k))
        },
        ..Verdict::of(&c, &at, k)
    }));
    let Some(mut stored) = StoredShard::encode(c, &at, start, SeriesKept::All) else {
        return Ok(None);
    };
    stored.verdicts = verdicts;
    Ok(Some(stored))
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
