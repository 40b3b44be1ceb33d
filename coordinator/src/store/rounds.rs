//! Training rounds: the pending augmentation jobs of one policy version, leased to one trainer
//! as a unit that publishes one child version.
//!
//! A round is formed when a trainer polls and some version's jobs are *ready* under the
//! coordinator's [`RoundTrigger`] (or an operator asked for that version with
//! RequestTrainingRound). Its lease works like a shard's: polls naming it extend the deadline,
//! the reaper returns an expired round to `pending` (the same jobs, the next trainer gets it
//! whole) and fails it after the last attempt with its last error. Only the lease holder at the
//! granted attempt can complete or fail it; anything else is *stale* and changes nothing, so a
//! trainer that was presumed dead cannot overwrite its successor's outcome.

use std::collections::BTreeMap;

use drfsearch_sim::metrics::CategoryCounts;
use sqlx::SqliteConnection;

use super::batches::StoredWindow;
use super::{Columns, Store, read_error};
use crate::error::{Error, Result};
use crate::ids::{BatchId, JobId, PolicyVersion, RoundId, SceneId, WorkerId};

/// When the pending jobs of a version become a round.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RoundTrigger {
    /// When the batch that produced the jobs has finished (the default): a round sees every
    /// critical scenario of its batch.
    #[default]
    BatchComplete,
    /// When at least this many jobs of one version are pending, whatever their batches.
    Pending(u32),
    /// Only when asked (RequestTrainingRound, `drfsearch retrain --policy V`).
    OnDemand,
}

impl std::str::FromStr for RoundTrigger {
    type Err = String;

    /// `batch-complete`, `pending:N` (N >= 1) or `on-demand`.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "batch-complete" => Ok(Self::BatchComplete),
            "on-demand" => Ok(Self::OnDemand),
            _ => match s.strip_prefix("pending:").map(str::parse::<u32>) {
                Some(Ok(n)) if n >= 1 => Ok(Self::Pending(n)),
                _ => Err(format!(
                    "`{s}` is not a round trigger (batch-complete, pending:N with N >= 1, on-demand)"
                )),
            },
        }
    }
}

/// Lifecycle of a round.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RoundStatus {
    Pending,
    Leased,
    Done,
    Failed,
}

impl RoundStatus {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Pending => "pending",
            Self::Leased => "leased",
            Self::Done => "done",
            Self::Failed => "failed",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "pending" => Self::Pending,
            "leased" => Self::Leased,
            "done" => Self::Done,
            "failed" => Self::Failed,
            _ => return None,
        })
    }
}

/// One job of a leased round, with where its scenario comes from.
#[derive(Debug, Clone, PartialEq)]
pub struct RoundJob {
    pub id: JobId,
    pub scene: SceneId,
    pub batch: BatchId,
    pub combination: u64,
    pub cost: f64,
    /// The dataset reference of the scene (None for an inline window).
    pub dataset_path: Option<String>,
    pub scene_index: u64,
    pub start_frame: u64,
}

/// A granted round lease.
#[derive(Debug, Clone, PartialEq)]
pub struct RoundLease {
    pub id: RoundId,
    pub attempt: u32,
    pub deadline_ms: i64,
    pub parent: PolicyVersion,
    /// Lower-case hex SHA-256 of the parent's weights.
    pub parent_sha256: String,
    pub generation: u32,
    pub jobs: Vec<RoundJob>,
    /// The version an earlier attempt published, if any.
    pub published: Option<PolicyVersion>,
    /// The control an earlier attempt published, if any.
    pub published_control: Option<PolicyVersion>,
    /// The lineage's cycle settings (of the batch the first job came from).
    pub cycle: Option<drfsearch_proto::v1::CycleSettings>,
    /// Every (dataset path, scene index) held out in the batches the round's jobs came from.
    pub held_out: Vec<(String, u64)>,
}

/// A held-out window of a searched batch, with what re-validation needs.
#[derive(Debug, Clone, PartialEq)]
pub struct HeldOutWindow {
    pub scene: SceneId,
    pub dataset_path: Option<String>,
    pub scene_index: u64,
    pub start_frame: u64,
    /// The window as stored (its bytes, or the hash of the window its reference names).
    pub window: StoredWindow,
    /// The DRF agents, nearest first.
    pub agents: Vec<u64>,
    /// The searched policy's critical combination (None while the scene has no pick).
    pub pick: Option<u64>,
}

/// Which arm of a round a published version is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arm {
    /// Fine-tuned with the round's critical data.
    Child,
    /// Fine-tuned from the same parent, iterations and seed without it.
    Control,
}

impl Arm {
    pub fn as_str(&self) -> &'static str {
        match self {
            Arm::Child => "child",
            Arm::Control => "control",
        }
    }
}

/// A round as dashboards and ListTrainingRounds see it.
#[derive(Debug, Clone, PartialEq)]
pub struct RoundRow {
    pub id: RoundId,
    pub status: RoundStatus,
    pub parent: PolicyVersion,
    pub child: Option<PolicyVersion>,
    pub generation: u32,
    pub jobs: u32,
    pub accepted: u32,
    pub rejected: u32,
    pub attempts: u32,
    pub last_error: Option<String>,
    pub validation_batches: Vec<BatchId>,
    pub search_batch: Option<BatchId>,
    /// The control version (with a control arm).
    pub control: Option<PolicyVersion>,
    /// The control's search of the held-out windows.
    pub control_search_batch: Option<BatchId>,
    /// Held-out windows the round validates on.
    pub held_out_windows: u32,
    pub created_ms: i64,
    pub updated_ms: i64,
}

/// What a round published: its child and, when the round trained one, its control.
#[derive(Debug, Clone, Copy)]
pub struct Published<'a> {
    pub child: &'a PolicyVersion,
    pub control: Option<&'a PolicyVersion>,
}

/// One job's outcome as the trainer reported it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JobOutcome {
    pub job: JobId,
    pub accepted: bool,
    pub rejection: Option<String>,
}

/// What a completion or failure report did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Reported {
    /// Applied.
    Applied,
    /// Ignored: the round is not leased to this worker at this attempt.
    Stale,
}

/// What the reaper did to rounds.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReapedRounds {
    pub requeued: Vec<RoundId>,
    pub failed: Vec<RoundId>,
}

/// One row of the paper's Table 2 (the `cycle_table` view).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CycleRow {
    /// `parent` or `child`.
    pub policy: String,
    pub policy_version: String,
    /// `held-out` or `in-sample`.
    pub windows: String,
    /// `log-replay`, `critical` or `own-critical`.
    pub scenario: String,
    pub scenarios: u32,
    pub collision_front: u32,
    pub collision_rear: u32,
    pub collision_side: u32,
    pub off_road: u32,
    pub aggressive_driving: u32,
    pub interventions: u32,
    /// Scenarios whose results carry nuPlan's classification (all but results stored before
    /// it existed).
    pub classified: u32,
    /// Scenarios with a collision the ego could have avoided.
    pub at_fault: u32,
    /// At-fault collisions, one per track and scenario.
    pub at_fault_collisions: u32,
    /// Scenarios with a collision of each nuPlan category.
    pub categories: CategoryCounts,
    /// Scenarios with an at-fault collision or off-road.
    pub at_fault_or_off_road: u32,
}

/// The columns two policies are compared on, window by window, in [`CycleComparison`].
pub const COMPARED: [&str; 8] = [
    "collision_front",
    "collision_rear",
    "collision_side",
    "off_road",
    "aggressive_driving",
    "interventions",
    "at_fault",
    "at_fault_or_off_road",
];

/// Policy `a` against `b` on the windows of one kind both have a result for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CycleComparison {
    pub windows: String,
    pub scenario: String,
    pub a: String,
    pub b: String,
    pub paired: u32,
    /// Per column of [`COMPARED`]: windows failing for `a` only, for `b` only.
    pub discordant: Vec<(&'static str, u32, u32)>,
}

const ROUND_SELECT: &str = "
SELECT r.id, r.status, r.parent_version, r.child_version, r.generation, r.attempts,
       r.last_error, r.created_ms, r.updated_ms,
       (SELECT COUNT(*) FROM augmentation_jobs j WHERE j.round_id = r.id) AS n_jobs,
       (SELECT COUNT(*) FROM augmentation_jobs j WHERE j.round_id = r.id AND j.accepted = 1)
           AS n_accepted,
       (SELECT COUNT(*) FROM augmentation_jobs j WHERE j.round_id = r.id AND j.accepted = 0)
           AS n_rejected,
       r.control_version,
       (SELECT COUNT(*) FROM round_held_out h WHERE h.round_id = r.id) AS n_held_out
FROM training_rounds r";

impl Store {
    /// Leases a round to `worker`: a round handed back earlier first (oldest first), else a new
    /// one from the oldest ready version's pending jobs (at most `max_jobs`, oldest batch first, in scene order).
    pub async fn lease_round(
        &self,
        worker: &WorkerId,
        max_jobs: u32,
        trigger: RoundTrigger,
        now: i64,
        lease_ms: i64,
    ) -> Result<Option<RoundLease>> {
        const OP: &str = "leasing a training round";
        let mut tx = self.write().await?;
        let deadline = now + lease_ms;
        let requeued: Option<String> = sqlx::query_scalar(
            "UPDATE training_rounds SET status = 'leased', lease_owner = ?1,
                 lease_deadline_ms = ?2, attempts = attempts + 1, leased_ms = ?3, updated_ms = ?3
             WHERE id = (SELECT id FROM training_rounds WHERE status = 'pending'
                         ORDER BY created_ms, id LIMIT 1)
             RETURNING id",
        )
        .bind(&worker.0)
        .bind(deadline)
        .bind(now)
        .fetch_optional(&mut *tx)
        .await
        .map_err(Error::db(OP))?;
        let id = match requeued {
            Some(id) => {
                sqlx::query(
                    "UPDATE augmentation_jobs SET status = 'leased', updated_ms = ?2
                     WHERE round_id = ?1",
                )
                .bind(&id)
                .bind(now)
                .execute(&mut *tx)
                .await
                .map_err(Error::db(OP))?;
                RoundId(id)
            }
            None => match form_round(&mut tx, worker, max_jobs, trigger, now, deadline).await? {
                Some(id) => id,
                None => return Ok(None),
            },
        };
        let lease = read_lease(&mut tx, &id).await?;
        tx.commit().await.map_err(Error::db(OP))?;
        Ok(Some(lease))
    }

    /// Extends the lease of `round` held by `worker` at `attempt`; false when it is no longer
    /// theirs (revoked).
    pub async fn extend_round(
        &self,
        worker: &WorkerId,
        round: &RoundId,
        attempt: u32,
        now: i64,
        lease_ms: i64,
    ) -> Result<bool> {
        let mut c = self.write_statements().await?;
        let done = sqlx::query(
            "UPDATE training_rounds SET lease_deadline_ms = ?4, updated_ms = ?5
             WHERE id = ?1 AND lease_owner = ?2 AND attempts = ?3 AND status = 'leased'",
        )
        .bind(&round.0)
        .bind(&worker.0)
        .bind(attempt)
        .bind(now + lease_ms)
        .bind(now)
        .execute(&mut *c)
        .await
        .map_err(Error::db("extending a round lease"))?;
        Ok(done.rows_affected() == 1)
    }

    /// Asks for a round of `version` now (whatever the trigger); returns its pending jobs.
    pub async fn request_round(&self, version: &PolicyVersion, now: i64) -> Result<u32> {
        const OP: &str = "requesting a training round";
        let mut tx = self.write_client().await?;
        let known: Option<i64> = sqlx::query_scalar("SELECT 1 FROM policies WHERE version = ?")
            .bind(&version.0)
            .fetch_optional(&mut *tx)
            .await
            .map_err(Error::db(OP))?;
        if known.is_none() {
            return Err(Error::NotFound {
                kind: "policy version",
                id: version.0.clone(),
            });
        }
        let pending: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM augmentation_jobs
             WHERE policy_version = ? AND status = 'pending' AND round_id IS NULL",
        )
        .bind(&version.0)
        .fetch_one(&mut *tx)
        .await
        .map_err(Error::db(OP))?;
        if pending == 0 {
            return Err(Error::FailedPrecondition(format!(
                "policy version `{version}` has no pending augmentation job to retrain on"
            )));
        }
        sqlx::query(
            "INSERT INTO round_requests (policy_version, requested_ms) VALUES (?, ?)
             ON CONFLICT (policy_version) DO NOTHING",
        )
        .bind(&version.0)
        .bind(now)
        .execute(&mut *tx)
        .await
        .map_err(Error::db(OP))?;
        tx.commit().await.map_err(Error::db(OP))?;
        Ok(pending as u32)
    }

    /// The version `round` published, if any.
    pub async fn round_child(&self, round: &RoundId) -> Result<Option<PolicyVersion>> {
        self.round_published(round, Arm::Child).await
    }

    /// The version `round` published as `arm`, if any.
    pub async fn round_published(
        &self,
        round: &RoundId,
        arm: Arm,
    ) -> Result<Option<PolicyVersion>> {
        let v: Option<String> =
            sqlx::query_scalar("SELECT version FROM policies WHERE round_id = ? AND arm = ?")
                .bind(&round.0)
                .bind(arm.as_str())
                .fetch_optional(self.pool())
                .await
                .map_err(Error::db("reading a round's published version"))?;
        Ok(v.map(PolicyVersion))
    }

    /// The held-out windows of a searched batch, in submission order, with the searched
    /// policy's critical pick of each.
    pub async fn held_out_windows(&self, batch: &BatchId) -> Result<Vec<HeldOutWindow>> {
        let rows = sqlx::query(
            "SELECT s.id, s.dataset_path, s.scene_index, s.start_frame, s.agent_track_ids,
                    w.scenario_pb, w.window_sha256, p.combination
             FROM scenes s JOIN scene_scenarios w ON w.scene_id = s.id
             LEFT JOIN critical_picks p ON p.scene_id = s.id
             WHERE s.batch_id = ? AND s.holdout = 1 ORDER BY s.position",
        )
        .bind(&batch.0)
        .fetch_all(self.pool())
        .await
        .map_err(Error::db("reading a batch's held-out windows"))?;
        rows.iter()
            .map(|row| {
                let r = Columns::of("scenes", row);
                let scene = SceneId(r.get("id")?);
                let agents: String = r.get("agent_track_ids")?;
                Ok(HeldOutWindow {
                    scene,
                    dataset_path: r.get("dataset_path")?,
                    scene_index: r.int("scene_index")?,
                    start_frame: r.int("start_frame")?,
                    agents: serde_json::from_str(&agents)
                        .map_err(|e| super::corrupt("scenes", "agent_track_ids", scene, e))?,
                    window: StoredWindow::read(&r, scene)?,
                    pick: r.from("critical_picks").opt_int("combination")?,
                })
            })
            .collect()
    }

    /// Checks a round's result as [`Store::complete_round`] will, without writing: the
    /// service runs it before it creates the child's re-validation batches, so a report that
    /// cannot complete the round creates none. Stale when the round is not leased to `worker`
    /// at `attempt`.
    pub async fn check_round_result(
        &self,
        worker: &WorkerId,
        round: &RoundId,
        attempt: u32,
        published: Published<'_>,
        outcomes: &[JobOutcome],
    ) -> Result<Reported> {
        let mut c = self
            .pool()
            .acquire()
            .await
            .map_err(Error::db("acquiring a connection"))?;
        if !holds(&mut c, worker, round, attempt).await? {
            return Ok(Reported::Stale);
        }
        check_result(&mut c, round, published, outcomes).await?;
        Ok(Reported::Applied)
    }

    /// Records a successful round: its published versions and every job's outcome, after the
    /// checks of [`Store::check_round_result`] made again inside the transaction. Stale when the
    /// round is not leased to `worker` at `attempt`.
    pub async fn complete_round(
        &self,
        worker: &WorkerId,
        round: &RoundId,
        attempt: u32,
        published: Published<'_>,
        outcomes: &[JobOutcome],
        now: i64,
    ) -> Result<Reported> {
        const OP: &str = "completing a training round";
        let Published { child, control } = published;
        let mut tx = self.write().await?;
        if !holds(&mut tx, worker, round, attempt).await? {
            return Ok(Reported::Stale);
        }
        check_result(&mut tx, round, published, outcomes).await?;
        for o in outcomes {
            sqlx::query(
                "UPDATE augmentation_jobs SET status = 'done', accepted = ?2, rejection = ?3,
                     updated_ms = ?4 WHERE id = ?1",
            )
            .bind(&o.job.0)
            .bind(o.accepted)
            .bind(o.rejection.as_deref())
            .bind(now)
            .execute(&mut *tx)
            .await
            .map_err(Error::db(OP))?;
        }
        sqlx::query(
            "UPDATE training_rounds SET status = 'done', child_version = ?2, control_version = ?4,
                 lease_owner = NULL, lease_deadline_ms = NULL, finished_ms = ?3, updated_ms = ?3
             WHERE id = ?1",
        )
        .bind(&round.0)
        .bind(&child.0)
        .bind(now)
        .bind(control.map(|c| c.0.as_str()))
        .execute(&mut *tx)
        .await
        .map_err(Error::db(OP))?;
        tx.commit().await.map_err(Error::db(OP))?;
        Ok(Reported::Applied)
    }

    /// Records a failed attempt: back to `pending` when `retryable` and attempts remain, else
    /// the round and its jobs fail with `reason`.
    #[allow(clippy::too_many_arguments)]
    pub async fn fail_round(
        &self,
        worker: &WorkerId,
        round: &RoundId,
        attempt: u32,
        retryable: bool,
        reason: &str,
        max_attempts: u32,
        now: i64,
    ) -> Result<(Reported, RoundStatus)> {
        const OP: &str = "failing a training round";
        let mut tx = self.write().await?;
        if !holds(&mut tx, worker, round, attempt).await? {
            return Ok((Reported::Stale, RoundStatus::Leased));
        }
        let handed_back: i64 =
            sqlx::query_scalar("SELECT handed_back FROM training_rounds WHERE id = ?")
                .bind(&round.0)
                .fetch_one(&mut *tx)
                .await
                .map_err(read_error("training_rounds", "handed_back", OP))?;
        let status = if retryable && i64::from(attempt) - handed_back < i64::from(max_attempts) {
            RoundStatus::Pending
        } else {
            RoundStatus::Failed
        };
        set_outcome(&mut tx, round, status, reason, now).await?;
        tx.commit().await.map_err(Error::db(OP))?;
        Ok((Reported::Applied, status))
    }

    /// A round `worker` gives back unfinished at `attempt` (the trainer is stopping): back to
    /// `pending` with its jobs, not counted as a failed attempt. Stale when the round is not
    /// leased to `worker` at `attempt`.
    pub async fn hand_back_round(
        &self,
        worker: &WorkerId,
        round: &RoundId,
        attempt: u32,
        reason: &str,
        now: i64,
    ) -> Result<Reported> {
        const OP: &str = "handing a training round back";
        let mut tx = self.write().await?;
        if !holds(&mut tx, worker, round, attempt).await? {
            return Ok(Reported::Stale);
        }
        sqlx::query("UPDATE training_rounds SET handed_back = handed_back + 1 WHERE id = ?")
            .bind(&round.0)
            .execute(&mut *tx)
            .await
            .map_err(Error::db(OP))?;
        set_outcome(&mut tx, round, RoundStatus::Pending, reason, now).await?;
        tx.commit().await.map_err(Error::db(OP))?;
        Ok(Reported::Applied)
    }

    /// Returns expired round leases to `pending`, or fails them after `max_attempts` failed
    /// attempts (hand-backs do not count).
    pub async fn reap_rounds(&self, now: i64, max_attempts: u32) -> Result<ReapedRounds> {
        const OP: &str = "reaping training rounds";
        let mut tx = self.write().await?;
        let expired = sqlx::query(
            "SELECT id, attempts - handed_back AS failed_attempts FROM training_rounds
             WHERE status = 'leased' AND lease_deadline_ms < ?",
        )
        .bind(now)
        .fetch_all(&mut *tx)
        .await
        .map_err(Error::db(OP))?;
        let mut out = ReapedRounds::default();
        for r in expired {
            let r = Columns::of("training_rounds", &r);
            let id = RoundId(r.get("id")?);
            let failed: i64 = r.get("failed_attempts")?;
            let status = if failed < i64::from(max_attempts) {
                out.requeued.push(id.clone());
                RoundStatus::Pending
            } else {
                out.failed.push(id.clone());
                RoundStatus::Failed
            };
            set_outcome(&mut tx, &id, status, "lease expired", now).await?;
        }
        tx.commit().await.map_err(Error::db(OP))?;
        Ok(out)
    }

    /// Every round (of `parent`, when given), oldest first.
    pub async fn list_rounds(&self, parent: Option<&PolicyVersion>) -> Result<Vec<RoundRow>> {
        let sql = format!(
            "{ROUND_SELECT} WHERE (?1 IS NULL OR r.parent_version = ?1) ORDER BY r.created_ms, r.id"
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(parent.map(|p| p.0.as_str()))
            .fetch_all(self.pool())
            .await
            .map_err(Error::db("listing training rounds"))?;
        let mut out = Vec::with_capacity(rows.len());
        for r in rows {
            out.push(self.round_row(r).await?);
        }
        Ok(out)
    }

    /// One round; `NotFound` when unknown.
    pub async fn round(&self, id: &RoundId) -> Result<RoundRow> {
        let sql = format!("{ROUND_SELECT} WHERE r.id = ?1");
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(&id.0)
            .fetch_optional(self.pool())
            .await
            .map_err(Error::db("reading a training round"))?
            .ok_or_else(|| Error::NotFound {
                kind: "training round",
                id: id.0.clone(),
            })?;
        self.round_row(row).await
    }

    /// The round that published `child`, if any.
    pub async fn round_of_child(&self, child: &PolicyVersion) -> Result<Option<RoundRow>> {
        let sql = format!("{ROUND_SELECT} WHERE r.child_version = ?1");
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(&child.0)
            .fetch_optional(self.pool())
            .await
            .map_err(Error::db("reading a training round"))?;
        match row {
            Some(r) => Ok(Some(self.round_row(r).await?)),
            None => Ok(None),
        }
    }

    async fn round_row(&self, r: sqlx::sqlite::SqliteRow) -> Result<RoundRow> {
        let r = Columns::of("training_rounds", &r);
        let id = RoundId(r.get("id")?);
        let status: String = r.get("status")?;
        let control: Option<PolicyVersion> = r
            .get::<Option<String>>("control_version")?
            .map(PolicyVersion);
        let batches = sqlx::query(
            "SELECT id, purpose, policy_version FROM batches WHERE round_id = ?
             ORDER BY created_ms, id",
        )
        .bind(&id.0)
        .fetch_all(self.pool())
        .await
        .map_err(Error::db("reading a round's batches"))?;
        let (mut validation, mut search, mut control_search) = (Vec::new(), None, None);
        for b in &batches {
            let b = Columns::of("batches", b);
            let bid = BatchId(b.get("id")?);
            let policy: String = b.get("policy_version")?;
            if b.get::<String>("purpose")? == "validation" {
                validation.push(bid);
            } else if control.as_ref().is_some_and(|c| c.0 == policy) {
                control_search = Some(bid);
            } else {
                search = Some(bid);
            }
        }
        Ok(RoundRow {
            status: RoundStatus::parse(&status).ok_or_else(|| {
                super::corrupt("training_rounds", "status", &id, format!("`{status}`"))
            })?,
            parent: PolicyVersion(r.get("parent_version")?),
            child: r.get::<Option<String>>("child_version")?.map(PolicyVersion),
            generation: r.int("generation")?,
            jobs: r.from("augmentation_jobs").int("n_jobs")?,
            accepted: r.from("augmentation_jobs").int("n_accepted")?,
            rejected: r.from("augmentation_jobs").int("n_rejected")?,
            attempts: r.int("attempts")?,
            last_error: r.get("last_error")?,
            validation_batches: validation,
            search_batch: search,
            control,
            control_search_batch: control_search,
            held_out_windows: r.from("scenes").int("n_held_out")?,
            created_ms: r.get("created_ms")?,
            updated_ms: r.get("updated_ms")?,
            id,
        })
    }

    /// The `cycle_table` rows of `round`: log-replay then critical, parent then child.
    pub async fn cycle_table(&self, round: &RoundId) -> Result<Vec<CycleRow>> {
        let rows = sqlx::query(
            "SELECT windows, policy, policy_version, scenario, scenarios, collision_front,
                    collision_rear, collision_side, off_road, aggressive_driving, interventions,
                    classified, at_fault, at_fault_collisions, stopped_ego, stopped_track,
                    active_front, active_rear, active_lateral, at_fault_or_off_road
             FROM cycle_table WHERE round_id = ?
             ORDER BY windows,
                      CASE scenario WHEN 'log-replay' THEN 0 WHEN 'critical' THEN 1 ELSE 2 END,
                      CASE policy WHEN 'parent' THEN 0 WHEN 'control' THEN 1 ELSE 2 END",
        )
        .bind(&round.0)
        .fetch_all(self.pool())
        .await
        .map_err(Error::db("reading the cycle table"))?;
        rows.iter()
            .map(|r| {
                let r = Columns::of("cycle_table", r);
                let n = |c: &'static str| -> Result<u32> { Ok(r.opt_int(c)?.unwrap_or(0)) };
                Ok(CycleRow {
                    windows: r.get("windows")?,
                    policy: r.get("policy")?,
                    policy_version: r.get("policy_version")?,
                    scenario: r.get("scenario")?,
                    scenarios: n("scenarios")?,
                    collision_front: n("collision_front")?,
                    collision_rear: n("collision_rear")?,
                    collision_side: n("collision_side")?,
                    off_road: n("off_road")?,
                    aggressive_driving: n("aggressive_driving")?,
                    interventions: n("interventions")?,
                    classified: n("classified")?,
                    at_fault: n("at_fault")?,
                    at_fault_collisions: n("at_fault_collisions")?,
                    categories: CategoryCounts {
                        stopped_ego: n("stopped_ego")? as usize,
                        stopped_track: n("stopped_track")? as usize,
                        active_front: n("active_front")? as usize,
                        active_rear: n("active_rear")? as usize,
                        active_lateral: n("active_lateral")? as usize,
                    },
                    at_fault_or_off_road: n("at_fault_or_off_road")?,
                })
            })
            .collect()
    }

    /// The child against the control and against the parent, window by window, for every
    /// (windows, scenario) of `round`'s `cycle_results`.
    pub async fn cycle_comparisons(&self, round: &RoundId) -> Result<Vec<CycleComparison>> {
        let rows = sqlx::query(
            "SELECT windows, scenario, policy, window_id, collision_front, collision_rear,
                    collision_side, off_road, aggressive_driving, intervention IS NOT NULL
                        AS interventions,
                    COALESCE(at_fault, 0) AS at_fault,
                    (COALESCE(at_fault, 0) = 1 OR off_road = 1) AS at_fault_or_off_road
             FROM cycle_results WHERE round_id = ?
             ORDER BY windows,
                      CASE scenario WHEN 'log-replay' THEN 0 WHEN 'critical' THEN 1 ELSE 2 END,
                      CASE policy WHEN 'parent' THEN 0 WHEN 'control' THEN 1 ELSE 2 END, window_id",
        )
        .bind(&round.0)
        .fetch_all(self.pool())
        .await
        .map_err(Error::db("reading the cycle results"))?;
        type Key = (String, String);
        // (windows, scenario) -> policy -> window -> failing columns.
        let mut by_kind: BTreeMap<Key, BTreeMap<String, BTreeMap<i64, [bool; 8]>>> =
            BTreeMap::new();
        let mut order: Vec<Key> = Vec::new();
        for row in &rows {
            let r = Columns::of("cycle_results", row);
            let key: Key = (r.get("windows")?, r.get("scenario")?);
            if !order.contains(&key) {
                order.push(key.clone());
            }
            let mut flags = [false; 8];
            for (f, c) in flags.iter_mut().zip(COMPARED) {
                *f = r.get::<i64>(c)? != 0;
            }
            by_kind
                .entry(key)
                .or_default()
                .entry(r.get("policy")?)
                .or_default()
                .insert(r.get("window_id")?, flags);
        }
        let mut out = Vec::new();
        for key in order {
            let policies = &by_kind[&key];
            let Some(child) = policies.get("child") else {
                continue;
            };
            for other in ["control", "parent"] {
                let Some(b) = policies.get(other) else {
                    continue;
                };
                let paired: Vec<(&[bool; 8], &[bool; 8])> = child
                    .iter()
                    .filter_map(|(w, fa)| b.get(w).map(|fb| (fa, fb)))
                    .collect();
                let discordant = COMPARED
                    .iter()
                    .enumerate()
                    .map(|(i, c)| {
                        let a_only = paired.iter().filter(|(x, y)| x[i] && !y[i]).count();
                        let b_only = paired.iter().filter(|(x, y)| !x[i] && y[i]).count();
                        (*c, a_only as u32, b_only as u32)
                    })
                    .collect();
                out.push(CycleComparison {
                    windows: key.0.clone(),
                    scenario: key.1.clone(),
                    a: "child".into(),
                    b: other.into(),
                    paired: paired.len() as u32,
                    discordant,
                });
            }
        }
        Ok(out)
    }

    /// The jobs of `round`, in submission order (see `round_jobs`).
    pub async fn round_jobs(&self, round: &RoundId) -> Result<Vec<RoundJob>> {
        let mut c = self
            .pool()
            .acquire()
            .await
            .map_err(Error::db("acquiring a connection"))?;
        round_jobs(&mut c, round).await
    }

    /// Validation scenes of `round` without a result yet.
    pub async fn round_validation_pending(&self, round: &RoundId) -> Result<u32> {
        let n: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM scenes s JOIN batches b ON b.id = s.batch_id
             WHERE b.round_id = ?
               AND (b.purpose = 'validation' OR s.validates_scene IS NOT NULL)
               AND s.status IN ('pending', 'running')",
        )
        .bind(&round.0)
        .fetch_one(self.pool())
        .await
        .map_err(Error::db("counting a round's validation scenes"))?;
        Ok(n as u32)
    }

    /// Jobs by status (for the Prometheus gauge).
    pub async fn job_counts(&self) -> Result<Vec<(String, u64)>> {
        let rows: Vec<(String, i64)> =
            sqlx::query_as("SELECT status, COUNT(*) FROM augmentation_jobs GROUP BY status")
                .fetch_all(self.pool())
                .await
                .map_err(read_error(
                    "augmentation_jobs",
                    "status",
                    "counting augmentation jobs",
                ))?;
        Ok(rows.into_iter().map(|(s, n)| (s, n as u64)).collect())
    }
}

/// Whether `round` is leased to `worker` at `attempt`.
/// Why a round's result cannot be recorded, read on `c`: the child (and the control, when one
/// is named) published for this round by PublishPolicy under the names the result gives; each
/// job of the round named once; a control exactly when the round's cycle settings ask for one.
async fn check_result(
    c: &mut SqliteConnection,
    round: &RoundId,
    published: Published<'_>,
    outcomes: &[JobOutcome],
) -> Result<()> {
    const OP: &str = "checking a training round's result";
    let Published { child, control } = published;
    let arms = [
        (Arm::Child, Some(child), "result.published_version"),
        (Arm::Control, control, "result.control_version"),
    ];
    for (arm, named, field) in arms {
        let Some(named) = named else { continue };
        let published: Option<String> =
            sqlx::query_scalar("SELECT version FROM policies WHERE round_id = ? AND arm = ?")
                .bind(&round.0)
                .bind(arm.as_str())
                .fetch_optional(&mut *c)
                .await
                .map_err(Error::db(OP))?;
        match published {
            Some(v) if v == named.0 => {}
            Some(v) => {
                return Err(Error::invalid(
                    field,
                    format!(
                        "round {round} published `{v}` as its {}, not `{named}`",
                        arm.as_str()
                    ),
                ));
            }
            None => {
                return Err(Error::invalid(
                    field,
                    format!(
                        "`{named}` was not published as round {round}'s {} (PublishPolicy \
                         with round_id first)",
                        arm.as_str()
                    ),
                ));
            }
        }
    }
    let jobs = round_jobs(c, round).await?;
    let mut expected: Vec<&str> = jobs.iter().map(|j| j.id.0.as_str()).collect();
    expected.sort_unstable();
    let mut named: Vec<&str> = outcomes.iter().map(|o| o.job.0.as_str()).collect();
    named.sort_unstable();
    if named != expected {
        return Err(Error::invalid(
            "result.jobs",
            format!(
                "must name each of the round's {} jobs once ({} outcomes given)",
                jobs.len(),
                outcomes.len()
            ),
        ));
    }
    let wants_control = round_cycle(c, &jobs).await?.is_some_and(|c| c.control);
    match (control, wants_control) {
        (None, true) => Err(Error::invalid(
            "result.control_version",
            "required: the round's cycle settings ask for a control arm",
        )),
        (Some(_), false) => Err(Error::invalid(
            "result.control_version",
            "the round's cycle settings ask for no control arm",
        )),
        _ => Ok(()),
    }
}

/// The cycle settings of a round: those of the search batch its jobs come from (every job of a
/// round comes from one batch), if that batch has any.
async fn round_cycle(
    c: &mut SqliteConnection,
    jobs: &[RoundJob],
) -> Result<Option<drfsearch_proto::v1::CycleSettings>> {
    let Some(j) = jobs.first() else {
        return Ok(None);
    };
    let bytes: Option<Vec<u8>> = sqlx::query_scalar("SELECT cycle_pb FROM batches WHERE id = ?")
        .bind(&j.batch.0)
        .fetch_optional(&mut *c)
        .await
        .map_err(read_error(
            "batches",
            "cycle_pb",
            "reading a round's cycle settings",
        ))?
        .flatten();
    bytes
        .map(|b| {
            <drfsearch_proto::v1::CycleSettings as prost::Message>::decode(b.as_slice())
                .map_err(|e| super::corrupt("batches", "cycle_pb", &j.batch.0, e))
        })
        .transpose()
}

async fn holds(
    c: &mut SqliteConnection,
    worker: &WorkerId,
    round: &RoundId,
    attempt: u32,
) -> Result<bool> {
    let ok: Option<i64> = sqlx::query_scalar(
        "SELECT 1 FROM training_rounds
         WHERE id = ? AND lease_owner = ? AND attempts = ? AND status = 'leased'",
    )
    .bind(&round.0)
    .bind(&worker.0)
    .bind(attempt)
    .fetch_optional(&mut *c)
    .await
    .map_err(Error::db("checking a round lease"))?;
    Ok(ok.is_some())
}

/// Moves a leased round to `pending` (keeping its jobs) or `failed` (failing its jobs).
async fn set_outcome(
    c: &mut SqliteConnection,
    round: &RoundId,
    status: RoundStatus,
    reason: &str,
    now: i64,
) -> Result<()> {
    const OP: &str = "ending a round lease";
    let finished = (status == RoundStatus::Failed).then_some(now);
    sqlx::query(
        "UPDATE training_rounds SET status = ?2, last_error = ?3, lease_owner = NULL,
             lease_deadline_ms = NULL, finished_ms = ?4, updated_ms = ?5 WHERE id = ?1",
    )
    .bind(&round.0)
    .bind(status.as_str())
    .bind(reason)
    .bind(finished)
    .bind(now)
    .execute(&mut *c)
    .await
    .map_err(Error::db(OP))?;
    // The jobs follow: back to `pending` (still in this round) or failed with the round.
    if status != RoundStatus::Leased {
        let job_status = if status == RoundStatus::Failed {
            "failed"
        } else {
            "pending"
        };
        sqlx::query(
            "UPDATE augmentation_jobs SET status = ?4, last_error = ?2, updated_ms = ?3
             WHERE round_id = ?1",
        )
        .bind(&round.0)
        .bind(reason)
        .bind(now)
        .bind(job_status)
        .execute(&mut *c)
        .await
        .map_err(Error::db(OP))?;
    }
    Ok(())
}

/// The SQL condition on a pending job `j` (of batch `b`) that makes it ready under `trigger`,
/// besides an operator's request for its version. The threshold is the coordinator's own
/// setting, an integer, written into the statement.
fn ready_condition(trigger: RoundTrigger) -> String {
    match trigger {
        RoundTrigger::BatchComplete => "b.status IN ('succeeded', 'failed', 'cancelled')".into(),
        RoundTrigger::Pending(n) => format!(
            "(SELECT COUNT(*) FROM augmentation_jobs p WHERE p.policy_version = j.policy_version
                 AND p.status = 'pending' AND p.round_id IS NULL) >= {n}"
        ),
        RoundTrigger::OnDemand => "0".into(),
    }
}

/// Makes a new round of the oldest ready version's pending jobs and leases it; None when no
/// version is ready.
async fn form_round(
    c: &mut SqliteConnection,
    worker: &WorkerId,
    max_jobs: u32,
    trigger: RoundTrigger,
    now: i64,
    deadline: i64,
) -> Result<Option<RoundId>> {
    const OP: &str = "forming a training round";
    let ready = format!(
        "j.status = 'pending' AND j.round_id IS NULL AND ({} OR j.policy_version IN
             (SELECT policy_version FROM round_requests))",
        ready_condition(trigger)
    );
    let version: Option<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
        "SELECT j.policy_version FROM augmentation_jobs j
         JOIN scenes s ON s.id = j.scene_id JOIN batches b ON b.id = s.batch_id
         WHERE {ready}
         GROUP BY j.policy_version ORDER BY MIN(j.created_ms), j.policy_version LIMIT 1"
    )))
    .fetch_optional(&mut *c)
    .await
    .map_err(Error::db(OP))?;
    let Some(version) = version else {
        return Ok(None);
    };
    let jobs: Vec<(String, Option<i64>)> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
        "SELECT j.id, (SELECT r.generation FROM training_rounds r WHERE r.id = b.round_id)
         FROM augmentation_jobs j
         JOIN scenes s ON s.id = j.scene_id JOIN batches b ON b.id = s.batch_id
         WHERE {ready} AND j.policy_version = ?1
         ORDER BY b.created_ms, b.id, s.position LIMIT ?2"
    )))
    .bind(&version)
    .bind(max_jobs)
    .fetch_all(&mut *c)
    .await
    .map_err(Error::db(OP))?;
    // A job of a batch a round submitted is one generation on from that round.
    let generation = jobs
        .iter()
        .map(|(_, g)| g.map_or(1, |g| g + 1))
        .max()
        .unwrap_or(1);
    let id = RoundId::random();
    sqlx::query(
        "INSERT INTO training_rounds (id, parent_version, generation, status, attempts,
             lease_owner, lease_deadline_ms, created_ms, updated_ms, leased_ms)
         VALUES (?1, ?2, ?3, 'leased', 1, ?4, ?5, ?6, ?6, ?6)",
    )
    .bind(&id.0)
    .bind(&version)
    .bind(generation)
    .bind(&worker.0)
    .bind(deadline)
    .bind(now)
    .execute(&mut *c)
    .await
    .map_err(Error::db(OP))?;
    for (job, _) in &jobs {
        sqlx::query(
            "UPDATE augmentation_jobs SET status = 'leased', round_id = ?2, updated_ms = ?3
             WHERE id = ?1",
        )
        .bind(job)
        .bind(&id.0)
        .bind(now)
        .execute(&mut *c)
        .await
        .map_err(Error::db(OP))?;
    }
    sqlx::query("DELETE FROM round_requests WHERE policy_version = ?")
        .bind(&version)
        .execute(&mut *c)
        .await
        .map_err(Error::db(OP))?;
    Ok(Some(id))
}

/// The lease of a round just granted.
async fn read_lease(c: &mut SqliteConnection, id: &RoundId) -> Result<RoundLease> {
    const OP: &str = "reading a round lease";
    let r = sqlx::query(
        "SELECT r.attempts, r.lease_deadline_ms, r.parent_version, r.generation,
                (SELECT version FROM policies p WHERE p.round_id = r.id AND p.arm = 'child')
                    AS published,
                (SELECT version FROM policies p WHERE p.round_id = r.id AND p.arm = 'control')
                    AS published_control,
                (SELECT weights_sha256 FROM policies p WHERE p.version = r.parent_version)
                    AS parent_sha256
         FROM training_rounds r WHERE r.id = ?",
    )
    .bind(&id.0)
    .fetch_one(&mut *c)
    .await
    .map_err(Error::db(OP))?;
    let jobs = round_jobs(c, id).await?;
    let cycle = round_cycle(c, &jobs).await?;
    let held = sqlx::query(
        "SELECT DISTINCT s.dataset_path, s.scene_index FROM round_held_out h
         JOIN scenes s ON s.id = h.scene_id
         WHERE h.round_id = ? AND s.dataset_path IS NOT NULL
         ORDER BY s.dataset_path, s.scene_index",
    )
    .bind(&id.0)
    .fetch_all(&mut *c)
    .await
    .map_err(Error::db(OP))?;
    let held_out = held
        .iter()
        .map(|h| {
            let h = Columns::of("scenes", h);
            Ok((h.get("dataset_path")?, h.int("scene_index")?))
        })
        .collect::<Result<Vec<_>>>()?;
    let r = Columns::of("training_rounds", &r);
    Ok(RoundLease {
        id: id.clone(),
        attempt: r.int("attempts")?,
        deadline_ms: r.get("lease_deadline_ms")?,
        parent: PolicyVersion(r.get("parent_version")?),
        generation: r.int("generation")?,
        published: r
            .from("policies")
            .get::<Option<String>>("published")?
            .map(PolicyVersion),
        published_control: r
            .from("policies")
            .get::<Option<String>>("published_control")?
            .map(PolicyVersion),
        parent_sha256: r.from("policies").get("parent_sha256")?,
        jobs,
        cycle,
        held_out,
    })
}

/// The jobs of round `id` with their scenes' sources, in submission order (batch, then the
/// scene's position): the order the demonstrations are written and sampled in, so it must not
/// depend on when each scene happened to complete (`created_ms`) or on random job ids.
async fn round_jobs(c: &mut SqliteConnection, id: &RoundId) -> Result<Vec<RoundJob>> {
    let jobs = sqlx::query(
        "SELECT j.id, j.scene_id, s.batch_id, j.combination, s.dataset_path, s.scene_index,
                s.start_frame, COALESCE(k.cost, 0.0) AS cost
         FROM augmentation_jobs j JOIN scenes s ON s.id = j.scene_id
         JOIN batches b ON b.id = s.batch_id
         LEFT JOIN critical_picks k ON k.scene_id = j.scene_id
         WHERE j.round_id = ? ORDER BY b.created_ms, b.id, s.position",
    )
    .bind(&id.0)
    .fetch_all(&mut *c)
    .await
    .map_err(Error::db("reading a round's jobs"))?;
    jobs.iter()
        .map(|j| {
            let j = Columns::of("augmentation_jobs", j);
            let s = j.from("scenes");
            Ok(RoundJob {
                id: JobId(j.get("id")?),
                scene: SceneId(j.get("scene_id")?),
                batch: BatchId(s.get("batch_id")?),
                combination: j.int("combination")?,
                cost: j.from("critical_picks").get("cost")?,
                dataset_path: s.get("dataset_path")?,
                scene_index: s.int("scene_index")?,
                start_frame: s.int("start_frame")?,
            })
        })
        .collect()
}
