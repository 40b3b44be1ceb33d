//! Shard leases: granting them in one write transaction (so no shard is leased twice at once),
//! extending them on heartbeats, failures reported by workers, hand-backs (a stopping worker's
//! unfinished leases: back to the queue at once, counted in `handed_back`, not as failed
//! attempts) and the reaper that returns expired leases to the queue or fails a shard after its
//! last failed attempt (an expired lease on which no progress was reported lost nothing and is
//! counted as a hand-back, within a bound: [`Store::reap_expired`]).
//!
//! A lease is (shard, owner, attempt). Only that triple is heard when a worker fails or hands
//! back a shard (here) or reports its results (`results.rs`): a worker whose lease expired and
//! was granted again, presumed dead but only slow, would otherwise fail the new owner's scene
//! or overwrite nothing but still be counted. Anything else is [`FailureOutcome::Stale`].

use sqlx::SqliteConnection;

use super::batches::StoredWindow;
use super::batches::lifecycle::finish_batch_if_done;
use super::status::ShardStatus;
use super::{Columns, Store};
use crate::error::{Error, Result};
use crate::ids::{BatchId, SceneId, ShardId, WorkerId};

/// A shard just leased.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Lease {
    pub shard: ShardId,
    pub scene: SceneId,
    pub batch: BatchId,
    pub start: u64,
    pub end: u64,
    pub attempt: u32,
    pub deadline_ms: i64,
}

/// A shard a worker's poll lists as its own: its lease is extended, and `progress`, the
/// combination steps its unroll has done (`None` while it waits to start), must keep growing
/// for the lease to keep being extended (see [`Store::poll`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ActiveShard {
    pub shard: ShardId,
    pub progress: Option<u64>,
}

impl ActiveShard {
    /// A shard listed without progress (queued, or a worker that reports none).
    pub fn waiting(shard: ShardId) -> Self {
        Self {
            shard,
            progress: None,
        }
    }
}

/// The coordinator's clock and lease timings, as a poll applies them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LeaseClock {
    pub now: i64,
    /// A lease granted or extended now lasts until `now + lease_ms`.
    pub lease_ms: i64,
    /// A listed shard whose progress has not grown for this long is not extended.
    pub stall_ms: i64,
}

/// What a lease carries besides the range: the scene's window and the batch's settings, as
/// stored (prost-encoded `Scenario` and `SearchSettings`; the agents as a JSON array), and the
/// scene's dataset reference, which gives the window when only its hash is stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ScenePayload {
    pub batch: BatchId,
    pub window: StoredWindow,
    pub dataset_path: Option<String>,
    pub scene_index: u64,
    pub start_frame: u64,
    pub agents_json: String,
    pub settings_pb: Vec<u8>,
    pub policy_version: String,
    pub weights_sha256: String,
}

/// What one reaper pass did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Reaped {
    /// Expired leases returned to the queue.
    pub requeued: Vec<ShardId>,
    /// Expired leases that were the shard's last attempt.
    pub failed: Vec<ShardId>,
}

/// What a starting coordinator's lease renewal did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Renewed {
    /// Shard leases renewed.
    pub shards: u64,
    /// Of those, the ones whose deadline had passed (the reaper would have taken them back,
    /// each a failed attempt).
    pub shards_run_out: u64,
    /// Training round leases renewed.
    pub rounds: u64,
}

/// Every shard of a batch, its leases and its outcome (the crash checks of `drfsearch chaos`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LeaseAudit {
    pub shards: u64,
    pub done: u64,
    /// Leases granted over all shards.
    pub leases: u64,
    /// Shards leased more than once.
    pub leased_again: u64,
    /// Leases handed back or expired before any progress (no failed attempts).
    pub handed_back: u64,
    /// The most failed attempts (leases not handed back) of one shard.
    pub most_failed_attempts: u64,
    /// Shards whose stored rows are not exactly their range.
    pub bad_ranges: u64,
    /// Stored rows whose `shard_id` is not the shard whose range holds them.
    pub misattributed: u64,
}

/// How a reported failure was handled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailureOutcome {
    Requeued,
    Failed,
    /// The shard was closed meanwhile (cancelled or failed): nothing changed.
    Ignored,
    /// The shard is not leased to this worker at this attempt (its lease expired and was
    /// granted again, it was done by its owner, or the attempt is not the lease's): nothing
    /// changed.
    Stale,
}

impl Store {
    /// A worker's poll: its heartbeat, the extension of the leases it still runs (returning
    /// those it lost) and up to `n` new leases. Polls waiting for the writer together are
    /// written together, in one writer turn (the `polls` module); a poll alone runs its
    /// statements in autocommit, one or two round trips to SQLite while it holds the write
    /// lock (the heartbeat is written at most once a second).
    ///
    /// A listed shard with progress keeps the furthest count; its lease is extended while
    /// the count grew within the last `clock.stall_ms` (an unroll that hangs while the
    /// worker's heartbeats go on is not extended, and the reaper takes the shard back).
    pub async fn poll(
        &self,
        worker: &WorkerId,
        active: &[ActiveShard],
        n: u32,
        prefetch: u32,
        clock: LeaseClock,
    ) -> Result<(Vec<ShardId>, Vec<Lease>)> {
        self.poll_batched(worker, active, n, prefetch, clock).await
    }

    /// Leases up to `n` pending shards (oldest first) to `worker` until `now + lease_ms`.
    pub async fn lease_shards(
        &self,
        worker: &WorkerId,
        n: u32,
        now: i64,
        lease_ms: i64,
    ) -> Result<Vec<Lease>> {
        let mut c = self.write_statements().await?;
        lease(&mut c, worker, n, 0, now, lease_ms).await
    }

    /// Returns leases just granted to `worker` that its poll's response had no room for: back
    /// to pending as if never granted (the attempt is not counted), for the next poll.
    pub async fn hand_back_unsent(&self, worker: &WorkerId, shards: &[ShardId]) -> Result<()> {
        if shards.is_empty() {
            return Ok(());
        }
        let ids = serde_json::to_string(shards).map_err(|e| Error::Internal(e.to_string()))?;
        let mut c = self.write_statements().await?;
        sqlx::query(
            "UPDATE shards SET status = 'pending', lease_owner = NULL, lease_deadline_ms = NULL,
                 attempts = attempts - 1
             WHERE id IN (SELECT value FROM json_each(?1)) AND status = 'leased'
                 AND lease_owner = ?2",
        )
        .bind(ids)
        .bind(&worker.0)
        .execute(&mut *c)
        .await
        .map_err(Error::db("handing back unsent leases"))?;
        Ok(())
    }

    /// The payload of a scene's leases.
    pub async fn scene_payload(&self, scene: SceneId) -> Result<ScenePayload> {
        let row = sqlx::query(
            "SELECT s.batch_id, w.scenario_pb, w.window_sha256, s.dataset_path, s.scene_index,
                    s.start_frame, s.agent_track_ids, b.settings_pb, b.policy_version,
                    p.weights_sha256
             FROM scenes s JOIN scene_scenarios w ON w.scene_id = s.id
             JOIN batches b ON b.id = s.batch_id
             JOIN policies p ON p.version = b.policy_version
             WHERE s.id = ?",
        )
        .bind(scene.0)
        .fetch_optional(&self.pool)
        .await
        .map_err(Error::db("reading a lease payload"))?
        .ok_or_else(|| Error::NotFound {
            kind: "scene",
            id: scene.to_string(),
        })?;
        let scenes = Columns::of("scenes", &row);
        let blob = |table: &'static str, column: &'static str| -> Result<Vec<u8>> {
            scenes
                .from(table)
                .get::<Option<Vec<u8>>>(column)?
                .ok_or_else(|| super::corrupt(table, column, scene, "NULL"))
        };
        let window = StoredWindow::read(&scenes, scene)?;
        Ok(ScenePayload {
            batch: BatchId(scenes.get("batch_id")?),
            window,
            dataset_path: scenes.get("dataset_path")?,
            scene_index: scenes.int("scene_index")?,
            start_frame: scenes.int("start_frame")?,
            agents_json: scenes.get("agent_track_ids")?,
            settings_pb: blob("batches", "settings_pb")?,
            policy_version: scenes.from("batches").get("policy_version")?,
            weights_sha256: scenes.from("policies").get("weights_sha256")?,
        })
    }

    /// Extends the leases `worker` still holds among `active`; returns the ones it does not
    /// hold any more (cancelled, failed, done or leased to another worker).
    pub async fn extend_leases(
        &self,
        worker: &WorkerId,
        active: &[ActiveShard],
        clock: LeaseClock,
    ) -> Result<Vec<ShardId>> {
        let mut c = self.write_statements().await?;
        extend(&mut c, worker, active, clock).await
    }

    /// Records a failure `worker` reported for a shard it holds at `attempt` (a retryable one
    /// hands the shard back while attempts remain); from anyone else it changes nothing.
    #[allow(clippy::too_many_arguments)]
    pub async fn fail_shard(
        &self,
        worker: &WorkerId,
        shard: ShardId,
        attempt: u32,
        retryable: bool,
        reason: &str,
        max_attempts: u32,
        now: i64,
    ) -> Result<FailureOutcome> {
        let mut tx = self.write().await?;
        let row = sqlx::query(
            "SELECT status, attempts, handed_back, lease_owner FROM shards WHERE id = ?",
        )
        .bind(shard.0)
        .fetch_optional(&mut *tx)
        .await
        .map_err(Error::db("reading a shard"))?
        .ok_or_else(|| Error::NotFound {
            kind: "shard",
            id: shard.to_string(),
        })?;
        let shards = Columns::of("shards", &row);
        let status: ShardStatus = shards.get("status")?;
        let attempts: i64 = shards.get("attempts")?;
        let failed_attempts = attempts - shards.get::<i64>("handed_back")?;
        let owner: Option<String> = shards.get("lease_owner")?;
        match status {
            ShardStatus::Cancelled | ShardStatus::Failed => return Ok(FailureOutcome::Ignored),
            ShardStatus::Leased
                if owner.as_deref() == Some(worker.0.as_str())
                    && attempts == i64::from(attempt) => {}
            _ => return Ok(FailureOutcome::Stale),
        }
        let outcome = if retryable && failed_attempts < i64::from(max_attempts) {
            sqlx::query(
                "UPDATE shards SET status = 'pending', lease_owner = NULL, lease_deadline_ms = NULL,
                     last_error = ?2, updated_ms = ?3 WHERE id = ?1",
            )
            .bind(shard.0)
            .bind(reason)
            .bind(now)
            .execute(&mut *tx)
            .await
            .map_err(Error::db("requeueing a shard"))?;
            FailureOutcome::Requeued
        } else {
            let why = if retryable {
                format!("{reason} (failed attempt {failed_attempts} of {max_attempts})")
            } else {
                reason.to_string()
            };
            fail_shards(&mut tx, &[shard], &why, now).await?;
            FailureOutcome::Failed
        };
        tx.commit().await.map_err(Error::db("failing a shard"))?;
        Ok(outcome)
    }

    /// A lease `worker` gives back unfinished at `attempt` (it is stopping): the shard returns
    /// to the queue at once and the lease is not counted as a failed attempt. From anyone
    /// else it changes nothing.
    pub async fn hand_back_shard(
        &self,
        worker: &WorkerId,
        shard: ShardId,
        attempt: u32,
        reason: &str,
        now: i64,
    ) -> Result<FailureOutcome> {
        let mut c = self.write_statements().await?;
        let back = sqlx::query(
            "UPDATE shards SET status = 'pending', lease_owner = NULL, lease_deadline_ms = NULL,
                 handed_back = handed_back + 1, last_error = ?4, updated_ms = ?5
             WHERE id = ?1 AND status = 'leased' AND lease_owner = ?2 AND attempts = ?3",
        )
        .bind(shard.0)
        .bind(&worker.0)
        .bind(i64::from(attempt))
        .bind(reason)
        .bind(now)
        .execute(&mut *c)
        .await
        .map_err(Error::db("handing a shard back"))?;
        if back.rows_affected() == 1 {
            return Ok(FailureOutcome::Requeued);
        }
        let status: Option<ShardStatus> =
            sqlx::query_scalar("SELECT status FROM shards WHERE id = ?")
                .bind(shard.0)
                .fetch_optional(&mut *c)
                .await
                .map_err(super::read_error("shards", "status", "reading a shard"))?;
        match status {
            None => Err(Error::NotFound {
                kind: "shard",
                id: shard.to_string(),
            }),
            Some(ShardStatus::Cancelled | ShardStatus::Failed) => Ok(FailureOutcome::Ignored),
            Some(_) => Ok(FailureOutcome::Stale),
        }
    }

    /// A coordinator starting: every open shard lease runs until at least `now + lease_ms`
    /// and every open round lease until `now + round_lease_ms`, and the stall clock of each
    /// leased shard starts again. No worker could heartbeat while no coordinator ran, so a
    /// lease that ran out meanwhile says nothing about its holder: reaping it would spend an
    /// attempt of every shard in flight on each restart (three restarts fail a batch at the
    /// default limit) and take running shards from live workers. A holder that died during
    /// the outage is found one lease period after the start.
    pub async fn renew_leases_on_start(
        &self,
        now: i64,
        lease_ms: i64,
        round_lease_ms: i64,
    ) -> Result<Renewed> {
        let mut tx = self.write().await?;
        let run_out: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM shards WHERE status = 'leased' AND lease_deadline_ms < ?",
        )
        .bind(now)
        .fetch_one(&mut *tx)
        .await
        .map_err(Error::db("counting leases that ran out"))?;
        let shards = sqlx::query(
            "UPDATE shards SET lease_deadline_ms = MAX(COALESCE(lease_deadline_ms, ?1), ?1),
                 progress_ms = MAX(COALESCE(progress_ms, ?2), ?2)
             WHERE status = 'leased'",
        )
        .bind(now.saturating_add(lease_ms))
        .bind(now)
        .execute(&mut *tx)
        .await
        .map_err(Error::db("renewing shard leases"))?
        .rows_affected();
        let rounds = sqlx::query(
            "UPDATE training_rounds SET lease_deadline_ms = MAX(COALESCE(lease_deadline_ms, ?1), ?1)
             WHERE status = 'leased'",
        )
        .bind(now.saturating_add(round_lease_ms))
        .execute(&mut *tx)
        .await
        .map_err(Error::db("renewing training round leases"))?
        .rows_affected();
        tx.commit().await.map_err(Error::db("renewing leases"))?;
        Ok(Renewed {
            shards,
            shards_run_out: run_out as u64,
            rounds,
        })
    }

    /// One reaper pass: leases past their deadline go back to the queue, or fail the shard when
    /// they were its last attempt. A lease that expired because its unroll stopped making
    /// progress for `stall_ms` says so in the shard's error.
    ///
    /// A lease on which no combination step was reported (queued behind another on its
    /// worker, or its worker killed or frozen before the first heartbeat of the unroll) lost no
    /// work: it is returned as a hand-back is, not as a failed attempt, so a worker that dies
    /// with prefetched leases costs their shards nothing. Only while the shard has had fewer
    /// than `2 * max_attempts` leases, so that a shard that kills every worker before its first
    /// heartbeat still fails, after at most `3 * max_attempts - 1` leases.
    ///
    /// A lease whose results have arrived and wait for the writer (see `Store::complete_shard`)
    /// is not reaped: its worker reported in time, and taking the shard back would discard the
    /// report and grant the work again.
    pub async fn reap_expired(&self, now: i64, max_attempts: u32, stall_ms: i64) -> Result<Reaped> {
        let mut tx = self.write().await?;
        let reporting = self.reporting.ids_json();
        let rows = sqlx::query(
            "SELECT id, attempts, attempts - handed_back AS failed_attempts, lease_owner,
                    progress_steps, progress_ms
             FROM shards WHERE status = 'leased' AND lease_deadline_ms < ?1
                 AND id NOT IN (SELECT value FROM json_each(?2))
             ORDER BY id",
        )
        .bind(now)
        .bind(reporting)
        .fetch_all(&mut *tx)
        .await
        .map_err(Error::db("finding expired leases"))?;
        let mut out = Reaped::default();
        for r in &rows {
            let r = Columns::of("shards", r);
            let id = ShardId(r.get("id")?);
            let leases: i64 = r.get("attempts")?;
            let failed: i64 = r.get("failed_attempts")?;
            let owner: Option<String> = r.get("lease_owner")?;
            let progress_ms: Option<i64> = r.get("progress_ms")?;
            let progress: i64 = r.get("progress_steps")?;
            let stalled = progress_ms.filter(|&p| now - p > stall_ms);
            // No combination step reported: nothing was lost, the lease goes back as a
            // hand-back does (within the bound).
            let lost_nothing = progress == 0 && leases < 2 * i64::from(max_attempts);
            // Clients read a shard's last error: the worker's id stays in the log.
            tracing::debug!(shard = %id, worker = owner.as_deref().unwrap_or(""), failed,
                            stalled = stalled.is_some(), lost_nothing, "lease expired");
            let why = match stalled {
                _ if lost_nothing => format!(
                    "lease expired before any progress was reported (lease {leases}; not a \
                     failed attempt)"
                ),
                Some(p) => format!(
                    "lease expired: its unroll made no progress for {:.0} s (stuck at {progress} \
                     combination steps; failed attempt {failed} of {max_attempts})",
                    (now - p) as f64 / 1e3
                ),
                None => format!("lease expired (failed attempt {failed} of {max_attempts})"),
            };
            if !lost_nothing && failed >= i64::from(max_attempts) {
                fail_shards(&mut tx, &[id], &why, now).await?;
                out.failed.push(id);
            } else {
                sqlx::query(
                    "UPDATE shards SET status = 'pending', lease_owner = NULL,
                         lease_deadline_ms = NULL, handed_back = handed_back + ?4,
                         last_error = ?2, updated_ms = ?3 WHERE id = ?1",
                )
                .bind(id.0)
                .bind(&why)
                .bind(now)
                .bind(i64::from(lost_nothing))
                .execute(&mut *tx)
                .await
                .map_err(Error::db("requeueing an expired lease"))?;
                out.requeued.push(id);
            }
        }
        tx.commit().await.map_err(Error::db("reaping leases"))?;
        Ok(out)
    }

    /// Every shard of `batch`: leases, hand-backs, outcomes, and whether its stored rows are
    /// exactly its range and name it.
    pub async fn lease_audit(&self, batch: &BatchId) -> Result<LeaseAudit> {
        const OP: &str = "auditing a batch's leases";
        let row = sqlx::query(
            "SELECT COUNT(*) AS shards, COALESCE(SUM(status = 'done'), 0) AS done,
                    COALESCE(SUM(attempts), 0) AS leases,
                    COALESCE(SUM(attempts > 1), 0) AS leased_again,
                    COALESCE(SUM(handed_back), 0) AS handed_back,
                    COALESCE(MAX(attempts - handed_back), 0) AS most_failed_attempts,
                    COALESCE(SUM(combination_end - combination_start <>
                        (SELECT COUNT(*) FROM combination_results r WHERE r.scene_id = h.scene_id
                            AND r.combination >= h.combination_start
                            AND r.combination < h.combination_end)), 0) AS bad_ranges,
                    (SELECT COUNT(*) FROM combination_results r JOIN shards s ON s.id = r.shard_id
                     JOIN scenes c ON c.id = r.scene_id
                     WHERE c.batch_id = ?1 AND (s.scene_id <> r.scene_id
                        OR r.combination < s.combination_start
                        OR r.combination >= s.combination_end)) AS misattributed
             FROM shards h WHERE h.batch_id = ?1",
        )
        .bind(&batch.0)
        .fetch_one(&self.pool)
        .await
        .map_err(Error::db(OP))?;
        let r = Columns::of("shards", &row);
        Ok(LeaseAudit {
            shards: r.int("shards")?,
            done: r.int("done")?,
            leases: r.int("leases")?,
            leased_again: r.int("leased_again")?,
            handed_back: r.int("handed_back")?,
            most_failed_attempts: r.int("most_failed_attempts")?,
            bad_ranges: r.int("bad_ranges")?,
            misattributed: r.int("misattributed")?,
        })
    }

    /// Pending shards over all batches (the queue-depth gauge).
    pub async fn queue_depth(&self) -> Result<u64> {
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM shards WHERE status = 'pending'")
            .fetch_one(&self.pool)
            .await
            .map_err(Error::db("counting pending shards"))?;
        Ok(n as u64)
    }
}

impl Store {
    /// Fails `scene` with `why` (its open shards failed or cancelled, the batch finished when
    /// no scene is left open): a scene whose lease cannot be built (its window's dataset gone
    /// or changed) would otherwise be granted and lost again at every poll. Nothing when the
    /// scene has no open shard.
    pub async fn fail_scene(&self, scene: SceneId, why: &str, now: i64) -> Result<()> {
        let mut tx = self.write().await?;
        let open: Option<i64> = sqlx::query_scalar(
            "SELECT id FROM shards WHERE scene_id = ? AND status IN ('pending', 'leased')
             ORDER BY id LIMIT 1",
        )
        .bind(scene.0)
        .fetch_optional(&mut *tx)
        .await
        .map_err(Error::db("finding a scene's open shards"))?;
        if let Some(id) = open {
            fail_shards(&mut tx, &[ShardId(id)], why, now).await?;
        }
        tx.commit().await.map_err(Error::db("failing a scene"))?;
        Ok(())
    }
}

/// Fails shards with `why`: their scene fails, its other open shards are cancelled (the leased
/// ones too: their holders are told at their next poll, and their results are not stored), and
/// the batch finishes when it has no open scene left.
async fn fail_shards(
    c: &mut SqliteConnection,
    shards: &[ShardId],
    why: &str,
    now: i64,
) -> Result<()> {
    for s in shards {
        let row = sqlx::query(
            "UPDATE shards SET status = 'failed', lease_owner = NULL, lease_deadline_ms = NULL,
                 last_error = ?2, updated_ms = ?3 WHERE id = ?1
             RETURNING scene_id, batch_id",
        )
        .bind(s.0)
        .bind(why)
        .bind(now)
        .fetch_one(&mut *c)
        .await
        .map_err(Error::db("failing a shard"))?;
        let row = Columns::of("shards", &row);
        let scene: i64 = row.get("scene_id")?;
        let batch: String = row.get("batch_id")?;
        sqlx::query(
            "UPDATE scenes SET status = 'failed', error = ?2, updated_ms = ?3
             WHERE id = ?1 AND status IN ('pending', 'running')",
        )
        .bind(scene)
        .bind(format!("shard {s}: {why}"))
        .bind(now)
        .execute(&mut *c)
        .await
        .map_err(Error::db("failing a scene"))?;
        sqlx::query(
            "UPDATE shards SET status = 'cancelled', lease_owner = NULL, lease_deadline_ms = NULL,
                 updated_ms = ?2
             WHERE scene_id = ?1 AND status IN ('pending', 'leased')",
        )
        .bind(scene)
        .bind(now)
        .execute(&mut *c)
        .await
        .map_err(Error::db("cancelling a failed scene's shards"))?;
        finish_batch_if_done(c, &batch, now).await?;
    }
    Ok(())
}

/// How many pending shards a grant leases, as a SQL expression of its parameters `idle`,
/// `prefetch` and `cutoff`: every idle slot's, and of the `prefetch` slots (those that would
/// queue a lease behind running ones) only as many as there are shards pending beyond one for
/// each live search worker (seen since `cutoff`, a lease ago) and the idle slots, so a
/// batch's last shards are not queued behind running ones while workers come free for them.
/// It is part of the grant's own statement (no round trip of its own), skips the counts when
/// no prefetch slot is asked for, and reads at most that many pending shards (a bounded index
/// range, whatever the queue's length).
pub(super) fn leasable(idle: &str, prefetch: &str, cutoff: &str) -> String {
    let live = format!(
        "(SELECT COUNT(*) FROM workers WHERE role = 'search' AND last_seen_ms >= {cutoff})"
    );
    format!(
        "{idle} + CASE WHEN {prefetch} = 0 THEN 0 ELSE MIN({prefetch}, MAX(0,
             (SELECT COUNT(*) FROM (SELECT 1 FROM shards WHERE status = 'pending'
                  LIMIT {live} + {idle} + {prefetch})) - {live} - {idle})) END"
    )
}

/// [`lease`]'s statement.
static LEASE: std::sync::LazyLock<String> = std::sync::LazyLock::new(|| {
    format!(
        "UPDATE shards SET status = 'leased', lease_owner = ?1, lease_deadline_ms = ?2,
             attempts = attempts + 1, updated_ms = ?3, progress_steps = 0, progress_ms = ?3
         WHERE id IN (SELECT id FROM shards WHERE status = 'pending' ORDER BY id
                      LIMIT {})
         RETURNING id, scene_id, batch_id, combination_start, combination_end, attempts,
             lease_owner, lease_deadline_ms",
        leasable("?4", "?5", "?6")
    )
});

/// Leases up to `idle` pending shards, oldest first, and up to `prefetch` more while the
/// queue allows ([`leasable`]), in one statement (atomic on its own: no shard can be leased
/// twice at once). The `shard_lease_starts_scene` trigger moves their scenes and batches to
/// `running`.
pub(super) async fn lease(
    c: &mut SqliteConnection,
    worker: &WorkerId,
    idle: u32,
    prefetch: u32,
    now: i64,
    lease_ms: i64,
) -> Result<Vec<Lease>> {
    if idle + prefetch == 0 {
        return Ok(Vec::new());
    }
    let deadline = now + lease_ms;
    let rows = sqlx::query(LEASE.as_str())
        .bind(&worker.0)
        .bind(deadline)
        .bind(now)
        .bind(i64::from(idle))
        .bind(i64::from(prefetch))
        .bind(now - lease_ms)
        .fetch_all(&mut *c)
        .await
        .map_err(Error::db("leasing shards"))?;
    let mut leases: Vec<Lease> = rows
        .iter()
        .map(|r| lease_from_row(r).map(|(_, l)| l))
        .collect::<Result<_>>()?;
    leases.sort_by_key(|l| l.shard);
    Ok(leases)
}

/// Extends `worker`'s leases among `active` in one statement (keeping each listed progress
/// and when it last grew; a shard whose progress has not grown for `clock.stall_ms` is left
/// to expire); returns the lost ones.
pub(super) async fn extend(
    c: &mut SqliteConnection,
    worker: &WorkerId,
    active: &[ActiveShard],
    clock: LeaseClock,
) -> Result<Vec<ShardId>> {
    if active.is_empty() {
        return Ok(Vec::new());
    }
    let listed: Vec<serde_json::Value> = active
        .iter()
        .map(|a| match a.progress {
            Some(p) => serde_json::json!([a.shard.0, p]),
            None => serde_json::json!([a.shard.0]),
        })
        .collect();
    let listed = serde_json::Value::Array(listed).to_string();
    let kept: Vec<i64> = sqlx::query_scalar(
        "UPDATE shards SET
             lease_deadline_ms = CASE
                 WHEN a.steps IS NULL OR a.steps > shards.progress_steps
                     OR COALESCE(shards.progress_ms, ?4) >= ?5 THEN ?3
                 ELSE shards.lease_deadline_ms END,
             progress_ms = CASE WHEN a.steps > shards.progress_steps THEN ?4
                 ELSE shards.progress_ms END,
             progress_steps = MAX(shards.progress_steps, COALESCE(a.steps, 0)),
             updated_ms = ?4
         FROM (SELECT value ->> 0 AS id, value ->> 1 AS steps FROM json_each(?1)) AS a
         WHERE shards.id = a.id AND shards.status = 'leased' AND shards.lease_owner = ?2
         RETURNING shards.id",
    )
    .bind(listed)
    .bind(&worker.0)
    .bind(clock.now + clock.lease_ms)
    .bind(clock.now)
    .bind(clock.now - clock.stall_ms)
    .fetch_all(&mut *c)
    .await
    .map_err(Error::db("extending leases"))?;
    Ok(active
        .iter()
        .map(|a| a.shard)
        .filter(|s| !kept.contains(&s.0))
        .collect())
}

/// A granted lease and its owner from a grant's `RETURNING id, scene_id, batch_id,
/// combination_start, combination_end, attempts, lease_owner, lease_deadline_ms`.
pub(super) fn lease_from_row(r: &sqlx::sqlite::SqliteRow) -> Result<(String, Lease)> {
    let r = Columns::of("shards", r);
    Ok((
        r.get("lease_owner")?,
        Lease {
            shard: ShardId(r.get("id")?),
            scene: SceneId(r.get("scene_id")?),
            batch: BatchId(r.get("batch_id")?),
            start: r.int("combination_start")?,
            end: r.int("combination_end")?,
            attempt: r.int("attempts")?,
            deadline_ms: r.get("lease_deadline_ms")?,
        },
    ))
}
