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
//! other short writes before result writes). Writes that are single statements, each atomic
//! on its own (a poll's heartbeat, lease extension and lease grant; a chunk of results), run
//! in autocommit under the turn instead: every statement is a round trip to the connection's
//! thread, and `BEGIN`/`COMMIT` would double them while the write lock is held. Automatic WAL checkpoints are off: SQLite runs
//! them inside the commit that crosses the threshold, holding the write lock for tens of
//! milliseconds while it copies pages, and every poll queued behind it waited as long.
//! Instead [`Store::checkpoint`] runs a `PASSIVE` checkpoint, which never takes the write lock,
//! from a background task (the server's checkpointer).
//!
//! Submodules own one table family each: [`batches`] (batches, scenes, shards at submit time,
//! their read models and lifecycle), [`leases`] (leasing, heartbeats, the reaper), [`results`]
//! (results, critical picks, augmentation jobs), [`rounds`] (training rounds of augmentation
//! jobs), [`policies`] and [`workers`]; [`backup`] checks a file before it is opened and copies
//! a live database. [`status`] holds
//! the lifecycles as enums, [`encoding`] the BLOB encodings (prost messages of the wire
//! contract), [`migrations`] the schema and the one data conversion.
//!
//! Rows are read column by column through [`Columns`]: a value of the wrong type (a database
//! edited by hand or by another program) is an [`Error::Corrupt`] naming its table and
//! column, never a panic.

pub mod backup;
pub mod batches;
pub mod encoding;
mod gate;
pub mod leases;
pub mod migrations;
pub mod policies;
pub mod results;
pub mod rounds;
pub mod status;
pub mod workers;

#[cfg(test)]
mod corruption_tests;

use std::path::Path;
use std::time::Duration;

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use std::ops::{Deref, DerefMut};

use sqlx::pool::PoolConnection;
use sqlx::sqlite::SqliteRow;
use sqlx::{Row, Sqlite, SqliteConnection, Transaction};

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
    /// When this process last wrote each worker's heartbeat.
    heartbeats: std::sync::Arc<Heartbeats>,
}

/// How often a worker's `last_seen_ms` is written (ms): a poll or report within this long of
/// the last written heartbeat skips the UPDATE (one round trip to SQLite under the write lock).
/// The column feeds dashboards and the live-worker gauge; leases carry their own deadlines.
pub const HEARTBEAT_WRITE_MS: i64 = 1_000;

/// The last heartbeat this process wrote per worker. Derived state only: after a restart it
/// starts empty and the first poll of each worker writes (and so checks) its row again.
#[derive(Debug, Default)]
pub(crate) struct Heartbeats {
    last: std::sync::Mutex<std::collections::HashMap<String, i64>>,
}

impl Heartbeats {
    fn map(&self) -> std::sync::MutexGuard<'_, std::collections::HashMap<String, i64>> {
        // A map of plain numbers, consistent after every statement.
        self.last.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Whether `worker`'s heartbeat at `now` must be written (and its row checked).
    pub(crate) fn due(&self, worker: &str, now: i64) -> bool {
        self.map()
            .get(worker)
            .is_none_or(|&last| now - last >= HEARTBEAT_WRITE_MS || now < last)
    }

    /// Records a heartbeat written (committed) at `now`.
    pub(crate) fn written(&self, worker: &str, now: i64) {
        self.map().insert(worker.to_string(), now);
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

/// A pooled connection in autocommit mode holding this process's writer turn: for writes made
/// of single statements, each atomic on its own, where `BEGIN` and `COMMIT` would double the
/// round trips to SQLite's thread while the turn is held.
#[derive(Debug)]
pub(crate) struct WriteConn {
    conn: PoolConnection<Sqlite>,
    _turn: Turn,
}

impl Deref for WriteConn {
    type Target = SqliteConnection;
    fn deref(&self) -> &SqliteConnection {
        &self.conn
    }
}

impl DerefMut for WriteConn {
    fn deref_mut(&mut self) -> &mut SqliteConnection {
        &mut self.conn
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
    /// Opens (creating if needed) and migrates the database at `path`. An existing file that
    /// is not SQLite, is corrupt or belongs to another program is refused unchanged
    /// ([`backup::preflight`]).
    pub async fn open(path: &Path) -> Result<Store> {
        backup::preflight(path).await?;
        // One connection creates the file, switches it to WAL and migrates; only then does the
        // pool connect (two connections creating a new file at once get "database is locked").
        {
            let first = SqlitePoolOptions::new()
                .max_connections(1)
                .connect_with(options(path).create_if_missing(true))
                .await
                .map_err(Error::db("creating the database"))?;
            migrations::run(&first).await?;
            // The start-up check ends with a checkpoint: a WAL that cannot be copied into the
            // database (damaged, or left by a file replaced under a running coordinator) fails
            // here, before anything is served, instead of at the next restart.
            let (busy, log, done): (i64, i64, i64) =
                sqlx::query_as("PRAGMA wal_checkpoint(PASSIVE)")
                    .fetch_one(&first)
                    .await
                    .map_err(Error::db("checkpointing the WAL at start-up"))?;
            if busy != 0 || log != done {
                tracing::warn!(
                    busy,
                    wal_pages = log,
                    checkpointed = done,
                    "the WAL could not be checkpointed completely at start-up: another process \
                     is reading or writing the database"
                );
            }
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
            heartbeats: Default::default(),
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

    /// A write transaction for a client's request (submitting, cancelling), taking turns with
    /// result writes instead of going before them.
    pub(crate) async fn write_client(&self) -> Result<WriteTx> {
        self.begin(Priority::Client).await
    }

    /// An autocommit connection holding the writer turn (small priority).
    pub(crate) async fn write_statements(&self) -> Result<WriteConn> {
        self.statements(Priority::Small).await
    }

    /// An autocommit connection holding the writer turn for bulk work (results).
    pub(crate) async fn write_statements_bulk(&self) -> Result<WriteConn> {
        self.statements(Priority::Bulk).await
    }

    async fn statements(&self, priority: Priority) -> Result<WriteConn> {
        let turn = self.gate.enter(priority).await;
        let conn = self
            .pool
            .acquire()
            .await
            .map_err(Error::db("acquiring a connection"))?;
        Ok(WriteConn { conn, _turn: turn })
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

/// A stored value of `table.column` (in row `row`) that failed to decode: the database was
/// edited by hand or by another program.
pub(crate) fn corrupt(
    table: &'static str,
    column: &'static str,
    row: impl ToString,
    e: impl ToString,
) -> Error {
    Error::Corrupt {
        table,
        column,
        row: Some(row.to_string()),
        reason: e.to_string(),
    }
}

/// A failed read of `table.column` with `query_scalar` or `query_as`: a value that does not
/// decode is [`Error::Corrupt`], anything else a database error while `operation`.
pub(crate) fn read_error(
    table: &'static str,
    column: &'static str,
    operation: &'static str,
) -> impl FnOnce(sqlx::Error) -> Error {
    move |e| match e {
        sqlx::Error::ColumnDecode { source, .. } => Error::Corrupt {
            table,
            column,
            row: None,
            reason: source.to_string(),
        },
        source => Error::Database { operation, source },
    }
}

/// A row's columns read by name. A value of the wrong type, or an integer outside its field's
/// range, is [`Error::Corrupt`] naming the table and column: database content never panics
/// the coordinator (`Row::get` would).
#[derive(Clone, Copy)]
pub(crate) struct Columns<'r> {
    row: &'r SqliteRow,
    table: &'static str,
}

impl std::fmt::Debug for Columns<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Columns")
            .field("table", &self.table)
            .finish()
    }
}

impl<'r> Columns<'r> {
    /// The columns of `row`, read from `table`.
    pub(crate) fn of(table: &'static str, row: &'r SqliteRow) -> Self {
        Columns { row, table }
    }

    /// The same row's columns that come from `table` (a join, a subquery).
    pub(crate) fn from(self, table: &'static str) -> Self {
        Columns { table, ..self }
    }

    fn corrupt(&self, column: &'static str, reason: impl ToString) -> Error {
        Error::Corrupt {
            table: self.table,
            column,
            row: None,
            reason: reason.to_string(),
        }
    }

    /// `column` decoded as `T`.
    pub(crate) fn get<T>(&self, column: &'static str) -> Result<T>
    where
        T: sqlx::Decode<'r, Sqlite> + sqlx::Type<Sqlite>,
    {
        self.row.try_get(column).map_err(|e| match e {
            sqlx::Error::ColumnDecode { source, .. } => self.corrupt(column, source),
            e => self.corrupt(column, e),
        })
    }

    /// An integer column as `T` (`u32`, `u64`...): a value outside `T`'s range is corrupt.
    pub(crate) fn int<T: TryFrom<i64>>(&self, column: &'static str) -> Result<T> {
        let v: i64 = self.get(column)?;
        T::try_from(v).map_err(|_| self.corrupt(column, format!("{v} is out of range")))
    }

    /// A nullable integer column as `T`.
    pub(crate) fn opt_int<T: TryFrom<i64>>(&self, column: &'static str) -> Result<Option<T>> {
        match self.get::<Option<i64>>(column)? {
            None => Ok(None),
            Some(v) => T::try_from(v)
                .map(Some)
                .map_err(|_| self.corrupt(column, format!("{v} is out of range"))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heartbeats_are_written_at_most_once_per_interval_per_worker() {
        let h = Heartbeats::default();
        assert!(h.due("a", 5_000), "a worker never written is due");
        h.written("a", 5_000);
        assert!(!h.due("a", 5_000 + HEARTBEAT_WRITE_MS - 1));
        assert!(h.due("a", 5_000 + HEARTBEAT_WRITE_MS));
        assert!(h.due("b", 5_001), "workers are throttled separately");
        // A clock stepped back (restart on another host) must not silence a worker.
        assert!(h.due("a", 4_000));
    }
}
