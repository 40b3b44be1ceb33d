//! The schema migrations of `/migrations`, embedded at compile time.
//!
//! `sqlx::migrate!` needs sqlx's `macros` feature (a proc-macro build of sqlx on 2 cores);
//! listing the files here with `include_str!` embeds the same migrations without it. A test
//! checks that every file in the folder is listed.

use std::borrow::Cow;

use sqlx::SqlSafeStr;
use sqlx::migrate::{Migration, MigrationType, Migrator};

/// (version, description, SQL) of every migration, oldest first.
const MIGRATIONS: [(i64, &str, &str); 2] = [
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
}
