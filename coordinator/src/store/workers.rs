//! Registered workers, the SHA-256 of the secret each registration returned (the worker's
//! credential for every later call), and their heartbeats (`last_seen_ms`, refreshed by every
//! poll).

use sqlx::SqliteConnection;

use super::Store;
use crate::error::{Error, Result};
use crate::ids::WorkerId;

/// What a worker does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Search,
    Trainer,
}

impl Role {
    pub fn as_str(&self) -> &'static str {
        match self {
            Role::Search => "search",
            Role::Trainer => "trainer",
        }
    }
}

impl Store {
    /// Registers a worker whose later calls must present a secret hashing to `secret_sha256`
    /// (lower-case hex).
    pub async fn register_worker(
        &self,
        role: Role,
        capacity: u32,
        name: &str,
        protocol: u32,
        secret_sha256: &str,
        now: i64,
    ) -> Result<WorkerId> {
        let id = WorkerId::random();
        // One statement, atomic on its own: autocommit under the writer turn, a round trip to
        // the connection's thread instead of three (a fleet starting at once registers
        // hundreds of workers in the same moment, one writer turn each).
        let mut c = self.write_statements().await?;
        sqlx::query(
            "INSERT INTO workers (id, role, capacity, name, protocol_version, registered_ms,
                 last_seen_ms, secret_sha256) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&id.0)
        .bind(role.as_str())
        .bind(capacity as i64)
        .bind(name)
        .bind(protocol as i64)
        .bind(now)
        .bind(now)
        .bind(secret_sha256)
        .execute(&mut *c)
        .await
        .map_err(Error::db("registering a worker"))?;
        Ok(id)
    }

    /// Records a heartbeat; `NotFound` for an unknown worker (it must register again, e.g.
    /// after the database was replaced).
    pub async fn touch_worker(&self, id: &WorkerId, now: i64) -> Result<()> {
        if !self.heartbeats.due(&id.0, now) {
            return Ok(());
        }
        let mut c = self.write_statements().await?;
        self.heartbeat(&mut c, id, now).await
    }

    /// Writes `worker`'s heartbeat on `c` (checking that the worker is registered) unless this
    /// process wrote one less than [`super::HEARTBEAT_WRITE_MS`] ago. Inside a transaction that
    /// then rolls back, the next write is at most that much late.
    pub(crate) async fn heartbeat(
        &self,
        c: &mut SqliteConnection,
        worker: &WorkerId,
        now: i64,
    ) -> Result<()> {
        if self.heartbeats.due(&worker.0, now) {
            touch(c, worker, now).await?;
            self.heartbeats.written(&worker.0, now);
        }
        Ok(())
    }

    /// The SHA-256 (hex) of `id`'s registration secret: `NotFound` for an unknown worker,
    /// `None` for one registered before secrets existed.
    pub async fn worker_secret_sha256(&self, id: &WorkerId) -> Result<Option<String>> {
        let row: Option<Option<String>> =
            sqlx::query_scalar("SELECT secret_sha256 FROM workers WHERE id = ?")
                .bind(&id.0)
                .fetch_optional(&self.pool)
                .await
                .map_err(super::read_error(
                    "workers",
                    "secret_sha256",
                    "reading a worker's credentials",
                ))?;
        row.ok_or_else(|| Error::NotFound {
            kind: "worker",
            id: id.0.clone(),
        })
    }

    /// The role `id` registered with; `NotFound` for an unknown worker.
    pub async fn worker_role(&self, id: &WorkerId) -> Result<Role> {
        let role: Option<String> = sqlx::query_scalar("SELECT role FROM workers WHERE id = ?")
            .bind(&id.0)
            .fetch_optional(&self.pool)
            .await
            .map_err(super::read_error(
                "workers",
                "role",
                "reading a worker's role",
            ))?;
        match role.as_deref() {
            Some("search") => Ok(Role::Search),
            Some("trainer") => Ok(Role::Trainer),
            Some(other) => Err(super::corrupt("workers", "role", id, format!("`{other}`"))),
            None => Err(Error::NotFound {
                kind: "worker",
                id: id.0.clone(),
            }),
        }
    }

    /// Workers seen since `since_ms`.
    pub async fn live_workers(&self, since_ms: i64) -> Result<u64> {
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM workers WHERE last_seen_ms >= ?")
            .bind(since_ms)
            .fetch_one(&self.pool)
            .await
            .map_err(Error::db("counting workers"))?;
        Ok(n as u64)
    }
}

/// Records a heartbeat inside a write transaction.
pub(crate) async fn touch(c: &mut SqliteConnection, id: &WorkerId, now: i64) -> Result<()> {
    let done = sqlx::query("UPDATE workers SET last_seen_ms = ? WHERE id = ?")
        .bind(now)
        .bind(&id.0)
        .execute(&mut *c)
        .await
        .map_err(Error::db("recording a heartbeat"))?;
    if done.rows_affected() == 0 {
        return Err(Error::NotFound {
            kind: "worker",
            id: id.0.clone(),
        });
    }
    Ok(())
}
