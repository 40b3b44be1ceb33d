//! The SQLite store (sqlx): the coordinator's only state. Everything the services know is read
//! from here, so a restarted coordinator resumes from the database alone.
//!
//! Connections use WAL, `synchronous=NORMAL` (a commit appends to the WAL without an fsync; a
//! process crash loses nothing, a power cut at most the last commits), a 30 s busy timeout and
//! foreign keys; every write transaction starts with `BEGIN IMMEDIATE` so concurrent writers
//! queue on the write lock instead of failing on upgrade. [`Store::open`] creates the file and
//! runs the migrations on a single connection before the pool opens, so no two connections
//! race to create it.
//!
//! Write transactions of this process first take turns at the writer [`gate`](gate) (polls and
//! other short writes before result writes). Automatic WAL checkpoints are off: SQLite runs
//! them inside the commit that crosses the threshold, holding the write lock for tens of
//! milliseconds while it copies pages, and every poll queued behind it waited as long.
//! Instead [`Store::checkpoint`] runs a `PASSIVE` checkpoint, which never takes the write lock,
//! from a background task (the server's checkpointer).
//!
//! Submodules own one table family each: [`batches`] (batches, scenes, shards at submit time),
//! [`leases`] (leasing, heartbeats, the reaper), [`results`] (results, critical picks,
//! augmentation jobs), [`policies`] and [`workers`].

pub mod batches;
mod gate;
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

use sqlx::{Sqlite, SqliteConnection, Transaction};

use self::gate::{Gate, Priority, Turn};
use crate::error::{Error, Result};

/// A handle on the results database (cheap to clone).
#[derive(Debug, Clone)]
pub struct Store {
    pool: SqlitePool,
    /// Serialises this process's write transactions before they ask SQLite for its write
    /// lock, small ones first (see [`gate`]). busy_timeout still covers other processes
    /// (dashboards, a second coordinator by mistake).
    gate: Gate,
    /// Scenes and batches this process has seen leave `pending`.
    started: std::sync::Arc<Started>,
}

/// Scenes and batches known to be past `pending` (statuses never go back), so a lease grant
/// skips the two no-op `UPDATE ... WHERE status = 'pending'` statements for them: each
/// statement is a round trip to the connection's thread while the write lock is held.
/// Derived state only: after a restart it starts empty and the first lease of a scene runs
/// the updates again (no-ops where the scene was already running).
#[derive(Debug, Default)]
pub(crate) struct Started {
    inner: std::sync::Mutex<StartedSets>,
}

#[derive(Debug, Default)]
struct StartedSets {
    scenes: std::collections::HashSet<i64>,
    batches: std::collections::HashSet<String>,
}

/// Entries kept at most; the sets are simply cleared beyond (only an optimisation).
const STARTED_CAP: usize = 100_000;

impl Started {
    fn sets(&self) -> std::sync::MutexGuard<'_, StartedSets> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub(crate) fn scene(&self, id: i64) -> bool {
        self.sets().scenes.contains(&id)
    }

    pub(crate) fn batch(&self, id: &str) -> bool {
        self.sets().batches.contains(id)
    }

    /// Records the scenes and batches of leases just committed (they are running now).
    pub(crate) fn remember(&self, leases: &[leases::Lease]) {
        let mut s = self.sets();
        if s.scenes.len() + leases.len() > STARTED_CAP {
            s.scenes.clear();
        }
        if s.batches.len() + leases.len() > STARTED_CAP {
            s.batches.clear();
        }
        for l in leases {
            s.scenes.insert(l.scene.0);
            if !s.batches.contains(&l.batch.0) {
                s.batches.insert(l.batch.0.clone());
            }
        }
    }
}

/// A `BEGIN IMMEDIATE` transaction holding this process's writer turn. Field order matters:
/// the transaction ends (rolls back if not committed) before the turn passes on.
#[derive(Debug)]
pub(crate) struct WriteTx {
    tx: Transaction<'static, Sqlite>,
    _turn: Turn,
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
        // No checkpoint inside commits (see the module doc): `Store::checkpoint` does it.
        .pragma("wal_autocheckpoint", "0")
        // After a checkpoint lets a writer rewind the WAL, trim the file back to 64 MiB.
        .pragma("journal_size_limit", "67108864")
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
            gate: Gate::default(),
            started: Default::default(),
        })
    }

    /// The underlying pool (read-only dashboards, tests).
    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// A write transaction holding SQLite's write lock from its start.
    pub(crate) async fn write(&self) -> Result<WriteTx> {
        self.begin(Priority::Small).await
    }

    /// A write transaction for bulk work (results): it waits while small writers wait.
    pub(crate) async fn write_bulk(&self) -> Result<WriteTx> {
        self.begin(Priority::Bulk).await
    }

    async fn begin(&self, priority: Priority) -> Result<WriteTx> {
        let turn = self.gate.enter(priority).await;
        let tx = self
            .pool
            .begin_with("BEGIN IMMEDIATE")
            .await
            .map_err(Error::db("starting a write transaction"))?;
        Ok(WriteTx { tx, _turn: turn })
    }

    /// One `PASSIVE` WAL checkpoint: copies committed pages into the database file as far as
    /// readers allow, without taking the write lock (writers go on appending meanwhile).
    /// Returns the WAL's size and the frames checkpointed so far, in pages.
    pub async fn checkpoint(&self) -> Result<(i64, i64)> {
        let row: (i64, i64, i64) = sqlx::query_as("PRAGMA wal_checkpoint(PASSIVE)")
            .fetch_one(&self.pool)
            .await
            .map_err(Error::db("checkpointing the WAL"))?;
        Ok((row.1, row.2))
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
