//! The schema migrations of `/migrations`, embedded at compile time.
//!
//! `sqlx::migrate!` needs sqlx's `macros` feature (a proc-macro build of sqlx on 2 cores);
//! listing the files here with `include_str!` embeds the same migrations without it. A test
//! checks that every file in the folder is listed.

use std::borrow::Cow;

use sqlx::SqlSafeStr;
use sqlx::migrate::{Migration, MigrationType, Migrator};

/// (version, description, SQL) of every migration, oldest first.
const MIGRATIONS: [(i64, &str, &str); 4] = [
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
        20261218200000,
        "training_rounds",
        include_str!("../../../migrations/20261218200000_training_rounds.sql"),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ids::SceneId;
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
    /// moves them out of `scenes`, and lease payloads read them from the new table.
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

        let store = Store::open(&path)
            .await
            .expect("migrating the old database");
        let payload = store.scene_payload(SceneId(7)).await.expect("payload");
        assert_eq!(payload.scenario_json, r#"{"window": 1}"#);
        assert_eq!(payload.agents_json, "[3]");
        let columns: Vec<String> =
            sqlx::query_scalar("SELECT name FROM pragma_table_info('scenes')")
                .fetch_all(store.pool())
                .await
                .expect("columns of scenes");
        assert!(columns.contains(&"done_combinations".to_string()));
        assert!(!columns.contains(&"scenario_json".to_string()));
    }
}
