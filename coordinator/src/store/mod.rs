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
use std::ops::{Deref, DerefMut};
use std::sync::Arc;

use sqlx::{Sqlite, SqliteConnection, Transaction};
use tokio::sync::{Mutex, OwnedMutexGuard};

use crate::error::{Error, Result};

/// A handle on the results database (cheap to clone).
#[derive(Debug, Clone)]
pub struct Store {
    pool: SqlitePool,
    /// Serialises this process's write transactions (FIFO) before they ask SQLite for its
    /// write lock: SQLite's busy handler sleeps with back-off, so writers contending inside
    /// SQLite wait far longer than writers queued here. busy_timeout still covers other
    /// processes (dashboards, a second coordinator by mistake).
    writer: Arc<Mutex<()>>,
    /// Bulk writers (result inserts) queue here first, so at most one of them waits for the
    /// writer slot at a time: a poll waits behind at most one result transaction.
    bulk: Arc<Mutex<()>>,
}

/// A `BEGIN IMMEDIATE` transaction holding this process's writer slot.
#[derive(Debug)]
pub(crate) struct WriteTx {
    tx: Transaction<'static, Sqlite>,
    _slot: OwnedMutexGuard<()>,
    _bulk: Option<OwnedMutexGuard<()>>,
}

impl WriteTx {
    pub(crate) async fn commit(self) -> Result<(), sqlx::Error> {
        self.tx.commit().await
    }
}

impl Deref for WriteTx {
    type Target = SqliteConnection;
    fn deref(&self) -> &SqliteConnection {
        &self.tx
    }
}

impl DerefMut for WriteTx {
    fn deref_mut(&mut self) -> &mut SqliteConnection {
        &mut self.tx
    }
}

fn options(path: &Path) -> SqliteConnectOptions {
    SqliteConnectOptions::new()
        .filename(path)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Normal)
        .busy_timeout(Duration::from_secs(30))
        .foreign_keys(true)
        // Checkpoint every ~40 MiB of WAL instead of 4 MiB: the commit that checkpoints holds
        // the writer slot, and result writes fill 4 MiB every couple of shards.
        .pragma("wal_autocheckpoint", "10000")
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
        Ok(Store {
            pool,
            writer: Arc::new(Mutex::new(())),
            bulk: Arc::new(Mutex::new(())),
        })
    }

    /// The underlying pool (read-only dashboards, tests).
    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// A write transaction holding SQLite's write lock from its start.
    pub(crate) async fn write(&self) -> Result<WriteTx> {
        self.begin(None).await
    }

    /// A write transaction for bulk work (results), queued behind other bulk writers first.
    pub(crate) async fn write_bulk(&self) -> Result<WriteTx> {
        let bulk = self.bulk.clone().lock_owned().await;
        self.begin(Some(bulk)).await
    }

    async fn begin(&self, bulk: Option<OwnedMutexGuard<()>>) -> Result<WriteTx> {
        let slot = self.writer.clone().lock_owned().await;
        let tx = self
            .pool
            .begin_with("BEGIN IMMEDIATE")
            .await
            .map_err(Error::db("starting a write transaction"))?;
        Ok(WriteTx {
            tx,
            _slot: slot,
            _bulk: bulk,
        })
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
