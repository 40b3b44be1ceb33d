//! The SQLite store (sqlx): the coordinator's only state. Everything the services know is read
//! from here, so a restarted coordinator resumes from the database alone.
//!
//! Connections use WAL, `synchronous=NORMAL`, a 30 s busy timeout and foreign keys; every write
//! transaction starts with `BEGIN IMMEDIATE` so concurrent writers queue on the write lock
//! instead of failing on upgrade. [`Store::open`] creates the file and runs the migrations on a
//! single connection before the pool opens, so no two connections race to create it.
//!
//! Submodules own one table family each: [`batches`] (batches, scenes, shards at submit time),
//! [`leases`] (leasing, heartbeats, the reaper), [`results`] (results, critical picks,
//! augmentation jobs), [`policies`] and [`workers`].

pub mod batches;
pub mod jobs;
pub mod leases;
pub mod migrations;
pub mod policies;
pub mod results;
pub mod workers;

use std::path::Path;
use std::time::Duration;

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{Sqlite, Transaction};

use crate::error::{Error, Result};

/// A handle on the results database (cheap to clone).
#[derive(Debug, Clone)]
pub struct Store {
    pool: SqlitePool,
}

fn options(path: &Path) -> SqliteConnectOptions {
    SqliteConnectOptions::new()
        .filename(path)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Normal)
        .busy_timeout(Duration::from_secs(30))
        .foreign_keys(true)
}

impl Store {
    /// Opens (creating if needed) and migrates the database at `path`.
    pub async fn open(path: &Path) -> Result<Store> {
        // One connection creates the file, switches it to WAL and migrates; only then does the
        // pool connect (two connections creating a new file at once get "database is locked").
        {
            let first = SqlitePoolOptions::new()
                .max_connections(1)
                .connect_with(options(path).create_if_missing(true))
                .await
                .map_err(Error::db("creating the database"))?;
            migrations::migrator().run(&first).await?;
            first.close().await;
        }
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(options(path))
            .await
            .map_err(Error::db("opening the database"))?;
        Ok(Store { pool })
    }

    /// The underlying pool (read-only dashboards, tests).
    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// A write transaction holding SQLite's write lock from its start.
    pub(crate) async fn write(&self) -> Result<Transaction<'static, Sqlite>> {
        self.pool
            .begin_with("BEGIN IMMEDIATE")
            .await
            .map_err(Error::db("starting a write transaction"))
    }

    /// Closes every connection (checkpointing the WAL).
    pub async fn close(&self) {
        self.pool.close().await;
    }
}

/// A JSON column that failed to parse: the database was edited by hand or by a newer version.
pub(crate) fn corrupt(kind: &'static str, id: impl ToString, e: impl ToString) -> Error {
    Error::Corrupt {
        kind,
        id: id.to_string(),
        reason: e.to_string(),
    }
}
