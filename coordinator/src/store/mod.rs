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
//! Write transactions of this process first take turns at the writer gate (`gate`: polls and
//! other short writes before result writes, within a bound), then write through one dedicated
//! connection, whose page cache survives from turn to turn (SQLite drops a connection's cache
//! whenever another connection wrote since its last transaction). Polls and shard reports that
//! queue there are written together, one writer turn and one transaction per batch
//! (`polls`, `combine`). Writes that are single statements, each atomic
//! on its own (a poll's heartbeat, lease extension and lease grant; a chunk of results), run
//! in autocommit under the turn instead: every statement is a round trip to the connection's
//! thread, and `BEGIN`/`COMMIT` would double them while the write lock is held. Automatic WAL checkpoints are off: SQLite runs
//! them inside the commit that crosses the threshold, holding the write lock for tens of
//! milliseconds while it copies pages, and every poll queued behind it waited as long.
//! Instead [`Store::checkpoint`] runs from a background task (the server's checkpointer): a
//! `PASSIVE` checkpoint, which never takes the write lock, and, once the WAL has grown past
//! [`WAL_TRUNCATE_BYTES`], a `TRUNCATE` one. A passive checkpoint never resets the WAL while a
//! reader (a dashboard, Datasette) holds a snapshot taken before its last frame, so with
//! readers that keep overlapping, or writes that never stop, the WAL would grow without bound.
//! `TRUNCATE` waits for the readers of old snapshots to finish (new ones read the database file
//! once every frame is copied) and empties the file; it holds the write lock meanwhile, so it
//! takes this process's writer turn and gives up after [`WAL_TRUNCATE_WAIT`] (busy readers:
//! the next pass tries again). The WAL's size is the `drfsearch_wal_bytes` gauge.
//!
//! Submodules own one table family each: [`batches`] (batches, scenes, shards at submit time,
//! their read models and lifecycle), [`leases`] (leasing, heartbeats, the reaper), [`results`]
//! (results, critical picks, augmentation jobs), [`rounds`] (training rounds of augmentation
//! jobs), [`policies`] and [`workers`]; [`backup`] checks a file before it is opened and copies
//! a live database. [`status`] holds
//! the lifecycles as enums, [`encoding`] the BLOB encodings (prost messages of the wire
//! contract), [`migrations`] the schema and the one data conversion.
//!
//! Rows are read column by column through `Columns`: a value of the wrong type (a database
//! edited by hand or by another program) is an [`Error::Corrupt`] naming its table and
//! column, never a panic.

pub mod backup;
pub mod batches;
mod combine;
pub mod encoding;
mod gate;
pub mod leases;
pub mod migrations;
pub mod policies;
mod polls;
pub mod results;
pub mod rounds;
pub mod status;
pub mod workers;

#[cfg(test)]
pub(crate) mod corruption_tests;
#[cfg(test)]
mod cost_tests;
#[cfg(test)]
mod lease_tests;
#[cfg(test)]
mod row_tests;
#[cfg(test)]
mod wal_tests;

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
    /// The one connection every write under the writer turn uses ([`gate`]): SQLite drops a
    /// connection's page cache whenever another connection wrote since its last transaction,
    /// so writes spread over the pool re-read the pages they touch from the file, one system
    /// call a page; a single writer keeps its cache.
    writer: SqlitePool,
    /// The database file (its WAL is beside it, `-wal`).
    path: std::path::PathBuf,
    /// Serialises this process's write transactions before they ask SQLite for its write
    /// lock, small ones first (see [`gate`]). busy_timeout still covers other processes
    /// (dashboards, a second coordinator by mistake).
    gate: Gate,
    /// When this process last wrote each worker's heartbeat.
    heartbeats: std::sync::Arc<Heartbeats>,
    /// Truncating checkpoints given up in a row (readers kept old snapshots past the wait):
    /// each doubles the next one's wait, up to [`WAL_TRUNCATE_MAX_WAIT`].
    truncations_given_up: std::sync::Arc<std::sync::atomic::AtomicU32>,
    /// Polls waiting to be written together ([`polls`]).
    polls: std::sync::Arc<polls::PollQueue>,
    /// Shard reports waiting to be written together ([`results::Report`]).
    reports: std::sync::Arc<combine::Combiner<results::Report>>,
    /// Shards whose reports arrived and are not answered yet (the reaper leaves them).
    reporting: std::sync::Arc<results::Reporting>,
}

/// The WAL size past which a checkpoint pass also truncates the WAL (64 MiB): a bound on the
/// file that holds whatever the readers do, up to what the writers add during one pass.
pub const WAL_TRUNCATE_BYTES: u64 = 64 << 20;

/// How long a truncating checkpoint waits for readers of old snapshots (and holds the write
/// lock while it waits) before it gives up until the next pass. Each pass given up in a row
/// doubles the wait, up to [`WAL_TRUNCATE_MAX_WAIT`]: readers whose queries each last longer
/// than the wait (a dashboard expanding every combination of a large database) would otherwise
/// keep the WAL from ever being reset, while writers wait only as long as such a pass takes,
/// and only while the WAL stays past the threshold.
pub const WAL_TRUNCATE_WAIT: Duration = Duration::from_millis(200);

/// The longest wait of a truncating checkpoint (see [`WAL_TRUNCATE_WAIT`]).
pub const WAL_TRUNCATE_MAX_WAIT: Duration = Duration::from_millis(3200);

/// What one checkpoint pass did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Checkpoint {
    /// Frames in the WAL and frames copied into the database file, by the passive checkpoint.
    pub wal_pages: i64,
    pub checkpointed_pages: i64,
    /// The WAL file's size after the pass.
    pub wal_bytes: u64,
    /// Whether a truncating checkpoint ran (`Some`) and emptied the WAL (`true`) or was kept
    /// from it by readers or writers (`false`).
    pub truncated: Option<bool>,
}

/// How often a worker's `last_seen_ms` is written (ms): a poll or report within this long of
/// the last written heartbeat skips the UPDATE (one round trip to SQLite under the write lock).
/// The column feeds dashboards and the live-worker gauge; leases carry their own deadlines.
pub const HEARTBEAT_WRITE_MS: i64 = 1_000;

/// The last heartbeat this process wrote per worker. Derived state only: after a restart it
/// starts empty and the first poll of each worker writes (and so checks) its row again.
/// Workers get a new id at every start, so entries older than [`HEARTBEAT_WRITE_MS`] (whose
/// next heartbeat is due anyway) are dropped whenever the map has doubled since the last
/// sweep: it holds about as many entries as workers poll, amortised O(1) per write.
#[derive(Debug, Default)]
pub(crate) struct Heartbeats {
    last: std::sync::Mutex<HeartbeatMap>,
}

#[derive(Debug, Default)]
struct HeartbeatMap {
    last: std::collections::HashMap<String, i64>,
    /// Entries left by the last sweep.
    swept_to: usize,
}

impl Heartbeats {
    fn map(&self) -> std::sync::MutexGuard<'_, HeartbeatMap> {
        // A map of plain numbers, consistent after every statement.
        self.last.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Whether `worker`'s heartbeat at `now` must be written (and its row checked).
    pub(crate) fn due(&self, worker: &str, now: i64) -> bool {
        self.map()
            .last
            .get(worker)
            .is_none_or(|&last| now - last >= HEARTBEAT_WRITE_MS || now < last)
    }

    /// Records a heartbeat written (committed) at `now`.
    pub(crate) fn written(&self, worker: &str, now: i64) {
        let mut m = self.map();
        m.last.insert(worker.to_string(), now);
        if m.last.len() >= 2 * m.swept_to.max(32) {
            m.last
                .retain(|_, &mut last| now - last < HEARTBEAT_WRITE_MS && now >= last);
            m.swept_to = m.last.len();
        }
    }

    #[cfg(test)]
    fn len(&self) -> usize {
        self.map().last.len()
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
        // No ping before each acquire (sqlx's default): a connection to a local file cannot
        // have hung up, and the ping is a round trip to the connection's thread, two thread
        // hops for every statement set (docs/BENCHMARKS.md).
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .test_before_acquire(false)
            .connect_with(options(path))
            .await
            .map_err(Error::db("opening the database"))?;
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .test_before_acquire(false)
            .connect_with(options(path))
            .await
            .map_err(Error::db("opening the database"))?;
        Ok(Store {
            pool,
            writer,
            path: path.to_path_buf(),
            gate: Gate::default(),
            heartbeats: Default::default(),
            truncations_given_up: Default::default(),
            polls: Default::default(),
            reports: Default::default(),
            reporting: Default::default(),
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

    /// A write transaction taking turns as a shard's results do (tests hold the writer).
    #[cfg(test)]
    pub(crate) async fn write_bulk(&self) -> Result<WriteTx> {
        self.begin(Priority::Bulk).await
    }

    async fn statements(&self, priority: Priority) -> Result<WriteConn> {
        let turn = self.gate.enter(priority).await;
        let conn = self
            .writer
            .acquire()
            .await
            .map_err(Error::db("acquiring a connection"))?;
        Ok(WriteConn { conn, _turn: turn })
    }

    async fn begin(&self, priority: Priority) -> Result<WriteTx> {
        let turn = self.gate.enter(priority).await;
        let tx = self
            .writer
            .begin_with("BEGIN IMMEDIATE")
            .await
            .map_err(Error::db("starting a write transaction"))?;
        Ok(WriteTx { tx, _turn: turn })
    }

    /// One checkpoint pass (see the module doc): `PASSIVE`, which copies committed pages into
    /// the database file as far as readers allow without taking the write lock; then, when the
    /// WAL file is still larger than `truncate_above` bytes, `TRUNCATE`, which empties it
    /// unless readers of old snapshots outlast [`WAL_TRUNCATE_WAIT`].
    pub async fn checkpoint(&self, truncate_above: u64) -> Result<Checkpoint> {
        let row: (i64, i64, i64) = sqlx::query_as("PRAGMA wal_checkpoint(PASSIVE)")
            .fetch_one(&self.pool)
            .await
            .map_err(Error::db("checkpointing the WAL"))?;
        let mut out = Checkpoint {
            wal_pages: row.1,
            checkpointed_pages: row.2,
            wal_bytes: self.wal_bytes(),
            truncated: None,
        };
        if out.wal_bytes > truncate_above {
            let _turn = self.gate.enter(Priority::Bulk).await;
            let mut c = self
                .writer
                .acquire()
                .await
                .map_err(Error::db("acquiring a connection"))?;
            use std::sync::atomic::Ordering;
            let given_up = self.truncations_given_up.load(Ordering::Relaxed).min(16);
            let wait =
                (WAL_TRUNCATE_WAIT.as_millis() << given_up).min(WAL_TRUNCATE_MAX_WAIT.as_millis());
            sqlx::query(sqlx::AssertSqlSafe(format!("PRAGMA busy_timeout = {wait}")))
                .execute(&mut *c)
                .await
                .map_err(Error::db("checkpointing the WAL"))?;
            let truncated: Result<(i64, i64, i64), _> =
                sqlx::query_as("PRAGMA wal_checkpoint(TRUNCATE)")
                    .fetch_one(&mut *c)
                    .await;
            // The pooled connection goes back with the store's busy timeout.
            sqlx::query("PRAGMA busy_timeout = 30000")
                .execute(&mut *c)
                .await
                .map_err(Error::db("checkpointing the WAL"))?;
            // The first column is 1 when readers or writers kept it from finishing.
            let done = truncated.map_err(Error::db("truncating the WAL"))?.0 == 0;
            if done {
                self.truncations_given_up.store(0, Ordering::Relaxed);
            } else {
                self.truncations_given_up.fetch_add(1, Ordering::Relaxed);
            }
            out.truncated = Some(done);
            out.wal_bytes = self.wal_bytes();
        }
        Ok(out)
    }

    /// The size of the WAL file in bytes (0 when there is none).
    pub fn wal_bytes(&self) -> u64 {
        let mut wal = self.path.as_os_str().to_owned();
        wal.push("-wal");
        std::fs::metadata(wal).map_or(0, |m| m.len())
    }

    /// Closes every connection (checkpointing the WAL).
    pub async fn close(&self) {
        self.writer.close().await;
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

    /// The bundled SQLite has the query planner stability guarantee compiled in
    /// (`.cargo/config.toml`): without it every statement with a `LIMIT ?` or a `column = ?`
    /// filter is parsed and planned again at each execution (sqlx clears the bindings before
    /// each one, which expires a statement marked for re-preparation on rebinding).
    #[tokio::test]
    async fn statements_are_planned_once_whatever_is_bound_to_them() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = Store::open(&dir.path().join("q.db")).await.expect("open");
        let qpsg: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM pragma_compile_options WHERE compile_options = 'ENABLE_QPSG'",
        )
        .fetch_one(store.pool())
        .await
        .expect("compile options");
        assert_eq!(
            qpsg, 1,
            "SQLite was built without SQLITE_ENABLE_QPSG (LIBSQLITE3_FLAGS)"
        );
    }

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

    /// Every restart of a worker brings a new id: the map holds the ids seen lately, not
    /// every id ever seen.
    #[test]
    fn heartbeats_forget_workers_that_stopped_polling() {
        let h = Heartbeats::default();
        for i in 0..10_000i64 {
            // A new worker every 10 ms, each polling once.
            h.written(&format!("w{i}"), i * 10);
        }
        assert!(
            h.len() <= 2 * 32.max(HEARTBEAT_WRITE_MS as usize / 10),
            "{}",
            h.len()
        );
        // Throttling of the live ones is intact.
        assert!(!h.due("w9999", 99_990 + HEARTBEAT_WRITE_MS - 1));
    }
}
