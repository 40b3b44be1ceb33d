//! A shard's results: one `shard_results` row per shard, written in one statement (see
//! [`super::encoding`]: the shard's columns as the worker sent them, the kept per-frame series
//! apart, each combination's cost terms and verdicts as JSON for SQL, and the shard's most
//! critical combination), and what happens when a scene's last shard lands: its critical pick
//! (argmin cost, ties to the lowest index: the minimum of its shards' own), an augmentation job
//! `pending`, the scene `complete` and possibly the batch finished.
//!
//! Dashboards read one row per combination from the `combination_results` view, which expands
//! the JSON. A batch with `keep_series = k` keeps the per-frame series of only its k most
//! critical combinations per scene (lowest cost first, ties to the lowest index, the critical
//! pick's order): a shard stores the series of its own k most critical only (any of the
//! scene's k most critical is among them), and completing a scene of several shards drops the
//! rest. Costs and verdicts stay for every combination.

use std::collections::HashSet;

use drfsearch_proto::convert::columns::{self, Expected, most_critical};
use drfsearch_proto::v1 as pb;
use prost::Message;
use sqlx::SqliteConnection;

use tokio::sync::oneshot;

use super::batches::lifecycle::{finish_batch, finish_batch_if_done};
use super::encoding::{Best, StoredShard, fill_from_verdicts};
use super::gate::Priority;
use super::polls::RidingPolls;
use super::status::{SceneStatus, ShardStatus};
use super::{Columns, Store, corrupt};
use crate::error::{Error, Result};
use crate::ids::{BatchId, JobId, SceneId, ShardId, WorkerId};

/// A report's row, inserted only while its shard is leased to the reporting worker at the
/// reported attempt: the row's twelve values ([`StoredShard::bind_row`]), then the shard, the
/// worker and the attempt ([`bind_report`]).
macro_rules! insert_results {
    () => {
        "INSERT OR IGNORE INTO shard_results (shard_id, scene_id, combination_start,
             combinations, columns_pb, series_pb, verdicts, best_combination, best_cost,
             best_distance, best_accidents, created_ms)
         SELECT ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?
         WHERE EXISTS (SELECT 1 FROM shards WHERE id = ? AND status = 'leased'
             AND lease_owner = ? AND attempts = ?)"
    };
}

/// A reported shard `done`, under the same guard as its row ([`insert_results`]): its row
/// goes in exactly when this statement returns the shard's batch. Parameters: the time, the
/// four work counters, then the shard, the worker and the attempt ([`bind_finish`]).
macro_rules! finish_shard {
    () => {
        "UPDATE shards SET status = 'done', lease_deadline_ms = NULL, updated_ms = ?,
             combination_steps = ?, worlds_stepped = ?, policy_calls = ?, compute_ms = ?
         WHERE id = ? AND status = 'leased' AND lease_owner = ? AND attempts = ?
         RETURNING batch_id"
    };
}

/// A scene's end: three statements and a question, each a no-op unless the scene is still
/// open (and `$guard` holds): its critical pick, its augmentation job (none unless its batch
/// queues them, nor for a log replay or a held-out scene), its status and count (all its
/// combinations), then the only row: whether it ended here and whether its batch (`$batch`)
/// has scenes still open (from the `scenes_open` index alone, as `finish_batch_if_done` asks
/// it). Parameters: [`bind_scene_end`], then `$batch`'s.
macro_rules! scene_end {
    ($guard:literal, $batch:literal) => {
        concat!(
            "INSERT OR IGNORE INTO critical_picks (scene_id, combination, cost, distance,
                 accidents, created_ms)
             SELECT ?, ?, ?, ?, ?, ?
             WHERE EXISTS (SELECT 1 FROM scenes WHERE id = ? AND status IN ('pending', 'running'))",
            $guard,
            ";
             INSERT OR IGNORE INTO augmentation_jobs (id, scene_id, combination, policy_version,
                 status, created_ms, updated_ms)
             SELECT ?, s.id, ?, b.policy_version, 'pending', ?, ?
             FROM scenes s JOIN batches b ON b.id = s.batch_id
             WHERE s.id = ? AND s.status IN ('pending', 'running') AND b.augment = 1
                 AND s.log_replay = 0 AND s.holdout = 0",
            $guard,
            ";
             UPDATE scenes SET status = ?, done_combinations = total_combinations, updated_ms = ?
             WHERE id = ? AND status IN ('pending', 'running')",
            $guard,
            ";
             SELECT changes() = 1 AS ended, EXISTS (SELECT 1 FROM scenes
                 WHERE batch_id = ",
            $batch,
            " AND status IN ('pending', 'running')) AS batch_open"
        )
    };
}

/// A shard's scene and combination range `[start, end)`, the scene's combinations, and how
/// many of its scene's most critical combinations keep their per-frame series (`None`: all).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShardSpan {
    pub scene: SceneId,
    pub start: u64,
    pub end: u64,
    pub scene_combinations: u64,
    pub keep_series: Option<u32>,
}

impl ShardSpan {
    /// Whether the shard is its scene's only one (a scene leased whole, the default sizing):
    /// its most critical combination is then the scene's, and it has no other shard's series
    /// to drop.
    pub fn whole_scene(&self) -> bool {
        self.start == 0 && self.end == self.scene_combinations
    }
}

/// The work a shard's unroll did, as its worker reported it (stored on the shard; the batch's
/// progress sums it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ShardWork {
    /// Combination steps simulated: each combination's steps, summed.
    pub combination_steps: u64,
    /// Distinct worlds planned and stepped (at most `combination_steps`).
    pub worlds_stepped: u64,
    /// Batched policy calls.
    pub policy_calls: u64,
    /// Wall-clock milliseconds of the unroll on the worker.
    pub compute_ms: u64,
}

/// What storing a shard's results did.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Completion {
    /// The shard was already done: nothing changed.
    pub duplicate: bool,
    /// The shard was cancelled or failed meanwhile, or the report is stale: nothing was
    /// stored.
    pub discarded: bool,
    /// The shard is not leased to the reporting worker at the reported attempt (its lease
    /// expired and was granted again, or the attempt is not the lease's): nothing was stored.
    pub stale: bool,
    /// Combination results stored (the shard's combinations, or 0).
    pub inserted: u64,
    /// Set when this shard completed its scene: (scene, critical combination).
    pub scene_completed: Option<(SceneId, u64)>,
    /// Set when the batch finished with this shard.
    pub batch_finished: Option<BatchId>,
    /// True when this report completed the shard (its work is counted once, here).
    pub completed: bool,
}

/// The shards whose reports have arrived and are not answered yet: their leases are not reaped
/// while the reports wait for the writer (see [`Store::reap_expired`]).
#[derive(Debug, Default)]
pub(crate) struct Reporting {
    shards: std::sync::Mutex<std::collections::HashMap<ShardId, u32>>,
}

/// A report in flight, until dropped.
#[derive(Debug)]
pub(crate) struct Arrived<'a> {
    reporting: &'a Reporting,
    shard: ShardId,
}

impl Reporting {
    fn lock(&self) -> std::sync::MutexGuard<'_, std::collections::HashMap<ShardId, u32>> {
        // A map of counts, consistent after every statement.
        self.shards.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Records a report of `shard` in flight (a shard may have several: a worker's retry).
    pub(crate) fn arrived(&self, shard: ShardId) -> Arrived<'_> {
        *self.lock().entry(shard).or_default() += 1;
        Arrived {
            reporting: self,
            shard,
        }
    }

    /// The shards with reports in flight, as a JSON array of ids.
    pub(crate) fn ids_json(&self) -> String {
        let ids: Vec<i64> = self.lock().keys().map(|s| s.0).collect();
        serde_json::Value::from(ids).to_string()
    }
}

impl Drop for Arrived<'_> {
    fn drop(&mut self) {
        let mut m = self.reporting.lock();
        if let Some(n) = m.get_mut(&self.shard) {
            *n -= 1;
            if *n == 0 {
                m.remove(&self.shard);
            }
        }
    }
}

/// Most shard reports written in one transaction: a batch holds the writer for its whole
/// transaction, so polls waiting behind it wait at most this many reports' statements.
pub const REPORTS_PER_TRANSACTION: usize = 16;

/// A shard's results as its lease holder reported them, for [`Store::complete_shard`].
#[derive(Debug)]
pub struct ShardReport {
    /// The reporting worker, and the lease (shard and attempt) it reports for.
    pub worker: WorkerId,
    pub shard: ShardId,
    pub attempt: u32,
    /// The shard's span, from [`Store::shard_span`].
    pub span: ShardSpan,
    /// Its results encoded ([`StoredShard::encode`], from columns checked against its range
    /// and batch: the caller checks, off the runtime).
    pub stored: StoredShard,
    /// What its unroll did, when the worker said.
    pub work: Option<ShardWork>,
    pub now: i64,
}

/// A shard report waiting for its batch: reports that queue at the writer are stored in one
/// transaction (group commit, [`super::combine`]); should it fail, each is stored again in a
/// transaction of its own, so one report's failure is its answer alone.
#[derive(Debug)]
pub(crate) struct Report {
    report: ShardReport,
    reply: oneshot::Sender<Result<Completion>>,
}

impl Store {
    /// Stores the results of a shard reported by its worker for its lease at its attempt
    /// (the worker's heartbeat is recorded with them).
    /// Only the lease holder at the granted attempt stores anything: any other report is
    /// [`Completion::stale`] and changes nothing, and the shard, once done, keeps its last
    /// owner so that the holder's own second report reads as a duplicate, not as stale.
    ///
    /// One transaction, shared with the reports queued with it (group commit): the shard's row
    /// goes in as a single guarded `INSERT` (inserting only while the shard is still leased to
    /// the worker at the attempt), the shard turns `done`, and the scene completes (critical
    /// pick, augmentation job) and maybe the batch: at once for a scene leased whole (one
    /// query, `WHOLE_SCENE_REPORT`), else when a recount of its stored combinations finds
    /// them all there. Nothing is lost or counted twice: a shard's row is unique and written
    /// with its completion, and the count is set or recounted, not incremented; a scene
    /// completes exactly once (its status guards it).
    pub async fn complete_shard(&self, report: ShardReport) -> Result<Completion> {
        // Until answered (or dropped), the reaper leaves this lease alone.
        let _arrived = self.reporting.arrived(report.shard);
        let (reply, answer) = oneshot::channel();
        let start = self.reports.push(Report { report, reply });
        if start {
            let store = self.clone();
            tokio::spawn(async move { store.run_report_batches().await });
        }
        answer.await.map_err(|_| {
            Error::Internal("the batch of shard reports ended without an answer".into())
        })?
    }

    /// The reports' batch task (see [`Report`]): one writer turn and one transaction per batch
    /// of at most [`REPORTS_PER_TRANSACTION`], until the queue is empty.
    async fn run_report_batches(self) {
        loop {
            let turn = self.gate.enter(Priority::Bulk).await;
            let Some(reports) = self.reports.take(REPORTS_PER_TRANSACTION) else {
                return;
            };
            metrics::histogram!("drfsearch_report_batch_size").record(reports.len() as f64);
            // The polls waiting when the reports are written are granted in their transaction.
            let mut riding = RidingPolls::default();
            let together = match self.complete_together(&reports, Some(&mut riding)).await {
                Ok(outcomes) => Some(outcomes),
                Err(e) => {
                    tracing::warn!(error = %e, reports = reports.len(),
                                   "a batch of shard reports failed: each is stored on its own");
                    None
                }
            };
            riding.answer(&self, together.is_some()).await;
            match together {
                Some(outcomes) => {
                    for (r, out) in reports.into_iter().zip(outcomes) {
                        let _ = r.reply.send(Ok(out));
                    }
                }
                None => {
                    for r in reports {
                        let out = self.complete_alone(&r).await;
                        let _ = r.reply.send(out);
                    }
                }
            }
            drop(turn);
        }
    }

    /// Every report of a batch in one transaction (group commit): all are stored or none. With
    /// `riding`, the polls waiting by the end are granted in it too ([`RidingPolls`]).
    async fn complete_together(
        &self,
        reports: &[Report],
        riding: Option<&mut RidingPolls>,
    ) -> Result<Vec<Completion>> {
        let mut tx = self
            .writer
            .begin_with("BEGIN IMMEDIATE")
            .await
            .map_err(Error::db("starting a write transaction"))?;
        let mut out = Vec::with_capacity(reports.len());
        for r in reports {
            out.push(self.complete_in(&mut tx, r).await?);
        }
        if let Some(riding) = riding {
            riding.grant(self, &mut tx).await?;
        }
        tx.commit().await.map_err(Error::db("storing results"))?;
        Ok(out)
    }

    /// One report in a transaction of its own (under the batch's writer turn).
    async fn complete_alone(&self, r: &Report) -> Result<Completion> {
        let mut out = self
            .complete_together(std::slice::from_ref(r), None)
            .await?;
        out.pop()
            .ok_or_else(|| Error::Internal("a report stored without an outcome".into()))
    }

    /// A report's statements on `tx` (see [`Store::complete_shard`]), not committed.
    async fn complete_in(&self, tx: &mut SqliteConnection, r: &Report) -> Result<Completion> {
        let r = &r.report;
        self.heartbeat(&mut *tx, &r.worker, r.now).await?;
        if r.span.whole_scene() {
            return report_whole_scene(tx, r).await;
        }
        let (scene, now) = (r.span.scene.0, r.now);
        let inserted = bind_report(sqlx::query(insert_results!()), r)
            .execute(&mut *tx)
            .await
            .map_err(Error::db("inserting results"))?
            .rows_affected();
        let mut out = Completion {
            inserted: if inserted > 0 {
                r.stored.combinations
            } else {
                0
            },
            ..Completion::default()
        };
        let batch: Option<String> = bind_finish(sqlx::query(finish_shard!()), r)
            .fetch_optional(&mut *tx)
            .await
            .map_err(Error::db("finishing a shard"))?
            .map(|row| Columns::of("shards", &row).get("batch_id"))
            .transpose()?;
        let Some(batch) = batch else {
            return unfinished(tx, r, out).await;
        };
        out.completed = true;
        // The scene's stored combinations are recounted.
        let left: Option<i64> = sqlx::query_scalar(
            "UPDATE scenes SET done_combinations =
                 (SELECT COALESCE(SUM(combinations), 0) FROM shard_results WHERE scene_id = ?1),
                 updated_ms = ?2
             WHERE id = ?1 AND status IN ('pending', 'running')
             RETURNING total_combinations - done_combinations",
        )
        .bind(scene)
        .bind(now)
        .fetch_optional(&mut *tx)
        .await
        .map_err(Error::db("counting a scene's results"))?;
        if left.is_some_and(|l| l <= 0) {
            let end = complete_scene(&mut *tx, scene, &batch, r.span.keep_series, now).await?;
            if let Some(end) = end {
                out.scene_completed = Some((SceneId(scene), end.critical));
                if !end.batch_open {
                    finish_batch(&mut *tx, &batch, now).await?;
                    out.batch_finished = Some(BatchId(batch));
                }
            } else if finish_batch_if_done(&mut *tx, &batch, now).await? {
                out.batch_finished = Some(BatchId(batch));
            }
        }
        Ok(out)
    }

    /// A shard's scene and combination range (read once per report, outside the write lock:
    /// neither ever changes).
    pub async fn shard_span(&self, shard: ShardId) -> Result<ShardSpan> {
        let row = sqlx::query(
            "SELECT h.scene_id, h.combination_start, h.combination_end, b.keep_series,
                    (SELECT total_combinations FROM scenes WHERE id = h.scene_id)
                        AS total_combinations
             FROM shards h JOIN batches b ON b.id = h.batch_id WHERE h.id = ?",
        )
        .bind(shard.0)
        .fetch_optional(&self.pool)
        .await
        .map_err(Error::db("reading a shard"))?
        .ok_or_else(|| Error::NotFound {
            kind: "shard",
            id: shard.to_string(),
        })?;
        let row = Columns::of("shards", &row);
        Ok(ShardSpan {
            scene: SceneId(row.get("scene_id")?),
            start: row.int("combination_start")?,
            end: row.int("combination_end")?,
            scene_combinations: row.from("scenes").int("total_combinations")?,
            keep_series: row.from("batches").opt_int("keep_series")?,
        })
    }

    /// A scene's results with index in `start..`, at most `limit`, in index order, as the
    /// wire messages GetSceneResults returns: built from the stored columns of the shards that
    /// hold them (no domain types), and with `omit_series` the series column is not even read.
    pub async fn scene_results(
        &self,
        scene: SceneId,
        start: u64,
        limit: u32,
        omit_series: bool,
    ) -> Result<Vec<pb::CombinationResult>> {
        let sql = if omit_series {
            "SELECT shard_id, combination_start, combinations, columns_pb, NULL AS series_pb,
                 verdicts
             FROM shard_results
             WHERE scene_id = ?1 AND combination_start + combinations > ?2
             ORDER BY combination_start"
        } else {
            "SELECT shard_id, combination_start, combinations, columns_pb, series_pb, verdicts
             FROM shard_results
             WHERE scene_id = ?1 AND combination_start + combinations > ?2
             ORDER BY combination_start"
        };
        let mut rows = sqlx::query(sql)
            .bind(scene.0)
            .bind(start as i64)
            .fetch(&self.pool);
        let mut out = Vec::new();
        let limit = limit as usize;
        while out.len() < limit {
            use futures::TryStreamExt;
            let Some(r) = rows
                .try_next()
                .await
                .map_err(Error::db("reading results"))?
            else {
                break;
            };
            let r = Columns::of("shard_results", &r);
            let shard: i64 = r.get("shard_id")?;
            let first: u64 = r.int("combination_start")?;
            let n: u64 = r.int("combinations")?;
            let c = stored_columns(&r, shard)?;
            let want = Expected {
                range: first..first.saturating_add(n),
                steps: c.steps,
            };
            let at = columns::check(&c, &want)
                .map_err(|v| corrupt("shard_results", "columns_pb", shard, v))?;
            let series: std::collections::HashMap<u64, &pb::Metrics> = c
                .series
                .iter()
                .filter_map(|s| Some((s.index, s.series.as_ref()?)))
                .collect();
            let from = start.saturating_sub(first) as usize;
            for k in from..n as usize {
                if out.len() >= limit {
                    break;
                }
                let index = first + k as u64;
                out.push(columns::combination(
                    &c,
                    &at,
                    first,
                    k,
                    series.get(&index).copied(),
                ));
            }
        }
        Ok(out)
    }
}

/// The columns of a `shard_results` row: `columns_pb` with the per-combination columns of
/// `verdicts` and the series of `series_pb` (see [`super::encoding`]).
fn stored_columns(r: &Columns<'_>, shard: i64) -> Result<pb::ShardColumns> {
    let columns: Option<&[u8]> = r.get("columns_pb")?;
    let series: Option<&[u8]> = r.get("series_pb")?;
    let columns = columns.ok_or_else(|| corrupt("shard_results", "columns_pb", shard, "NULL"))?;
    let mut c = pb::ShardColumns::decode(columns)
        .map_err(|e| corrupt("shard_results", "columns_pb", shard, e))?;
    // A row written while `columns_pb` held every column as well needs nothing from the JSON.
    if c.cost.is_empty() {
        let verdicts: &str = r.get("verdicts")?;
        fill_from_verdicts(&mut c, verdicts)
            .map_err(|e| corrupt("shard_results", "verdicts", shard, e))?;
        let n: u64 = r.int("combinations")?;
        if c.cost.len() as u64 != n {
            let e = format!("{} combinations for a shard of {n}", c.cost.len());
            return Err(corrupt("shard_results", "verdicts", shard, e));
        }
    }
    if let Some(s) = series {
        c.merge(s)
            .map_err(|e| corrupt("shard_results", "series_pb", shard, e))?;
    }
    Ok(c)
}

/// A scene's end sent as one query (one round trip to the connection's thread; see
/// [`scene_end`]), for a scene of several shards once its last one is stored. Every statement
/// sent on its own costs two thread hops (sqlx runs SQLite on its own thread), which in the
/// writer's turn are most of a statement's time (docs/BENCHMARKS.md). Its parameters are
/// plain `?`s, bound in order across the statements: sqlx numbers a multi-statement query's
/// parameters that way, and a numbered one (`?NNN`) past a gap in a later statement would go
/// unbound.
///
/// Several statements with bind parameters in one query is a feature of sqlx's SQLite driver
/// alone, which sqlx means to deprecate (launchbadge/sqlx#3108): should a release drop it,
/// every test that completes a scene fails here and in [`WHOLE_SCENE_REPORT`], and the fix is
/// their statements sent apart.
const SCENE_END: &str = scene_end!("", "?");

/// A report of a scene leased whole (the default sizing), all of it one query: its row
/// ([`insert_results`]), its shard done ([`finish_shard`]) and, when that happened, its
/// scene's end ([`scene_end`], guarded by [`shard_done_by_lease`]), the pick being the
/// shard's own most critical combination and the count the scene's total. The scene end's
/// guard: the shard is done by the reporting lease (parameters: the shard, the worker and the
/// attempt), so a report that did not finish it (stale, discarded) ends nothing, and a second
/// report of the same lease finds its scene ended already. Rows come back in statement order:
/// the shard's batch when this report finished it, then the scene end's.
const WHOLE_SCENE_REPORT: &str = concat!(
    insert_results!(),
    ";",
    finish_shard!(),
    ";",
    scene_end!(
        " AND EXISTS (SELECT 1 FROM shards WHERE id = ? AND status = 'done'
             AND lease_owner = ? AND attempts = ?)",
        "(SELECT batch_id FROM shards WHERE id = ?)"
    )
);

type Query<'q> = sqlx::query::Query<'q, sqlx::Sqlite, sqlx::sqlite::SqliteArguments>;

/// Binds [`insert_results`]'s parameters for `r`.
fn bind_report<'q>(q: Query<'q>, r: &'q ShardReport) -> Query<'q> {
    r.stored
        .bind_row(q, r.shard.0, r.span.scene.0, r.span.start, r.now)
        .bind(r.shard.0)
        .bind(&r.worker.0)
        .bind(i64::from(r.attempt))
}

/// Binds [`finish_shard`]'s parameters for `r`.
fn bind_finish<'q>(q: Query<'q>, r: &'q ShardReport) -> Query<'q> {
    let n = |f: fn(&ShardWork) -> u64| r.work.as_ref().map(|w| f(w).min(i64::MAX as u64) as i64);
    q.bind(r.now)
        .bind(n(|w| w.combination_steps))
        .bind(n(|w| w.worlds_stepped))
        .bind(n(|w| w.policy_calls))
        .bind(n(|w| w.compute_ms))
        .bind(r.shard.0)
        .bind(&r.worker.0)
        .bind(i64::from(r.attempt))
}

/// Binds [`scene_end`]'s parameters but `$batch`'s: scene `scene` ends at `now` with `pick`,
/// each statement guarded by `guard`'s parameters when it has them.
fn bind_scene_end<'q>(
    mut q: Query<'q>,
    scene: i64,
    pick: &Best,
    now: i64,
    guard: Option<&'q ShardReport>,
) -> Query<'q> {
    let guarded = |q: Query<'q>| match guard {
        Some(r) => q
            .bind(r.shard.0)
            .bind(&r.worker.0)
            .bind(i64::from(r.attempt)),
        None => q,
    };
    let combination = pick.combination as i64;
    // The critical pick.
    q = q
        .bind(scene)
        .bind(combination)
        .bind(pick.cost)
        .bind(pick.distance)
        .bind(i64::from(pick.accidents))
        .bind(now)
        .bind(scene);
    q = guarded(q);
    // The augmentation job.
    q = q
        .bind(JobId::random().0)
        .bind(combination)
        .bind(now)
        .bind(now)
        .bind(scene);
    q = guarded(q);
    // The status.
    q = q.bind(SceneStatus::Complete).bind(now).bind(scene);
    guarded(q)
}

/// A report of a scene leased whole, in one round trip ([`WHOLE_SCENE_REPORT`]).
pub(super) async fn report_whole_scene(
    tx: &mut SqliteConnection,
    r: &ShardReport,
) -> Result<Completion> {
    let q = bind_finish(bind_report(sqlx::query(WHOLE_SCENE_REPORT), r), r);
    let rows = bind_scene_end(q, r.span.scene.0, &r.stored.best, r.now, Some(r))
        .bind(r.shard.0)
        .fetch_all(&mut *tx)
        .await
        .map_err(Error::db("storing a scene's results"))?;
    let (finished, end) = match rows.as_slice() {
        [end] => (None, end),
        [finished, end] => (Some(finished), end),
        _ => {
            return Err(Error::Internal(format!(
                "a scene's report returned {} rows",
                rows.len()
            )));
        }
    };
    let Some(finished) = finished else {
        return unfinished(tx, r, Completion::default()).await;
    };
    let batch: String = Columns::of("shards", finished).get("batch_id")?;
    let end = Columns::of("scenes", end);
    let mut out = Completion {
        inserted: r.stored.combinations,
        completed: true,
        ..Completion::default()
    };
    if end.get::<bool>("ended")? {
        out.scene_completed = Some((r.span.scene, r.stored.best.combination));
        if !end.get::<bool>("batch_open")? {
            finish_batch(&mut *tx, &batch, r.now).await?;
            out.batch_finished = Some(BatchId(batch));
        }
    } else if finish_batch_if_done(&mut *tx, &batch, r.now).await? {
        out.batch_finished = Some(BatchId(batch));
    }
    Ok(out)
}

/// What a report that did not finish its shard did: nothing, because the shard is done
/// already (by this very lease: a duplicate report, when `out` inserted nothing), cancelled or
/// failed, or leased to someone else or at another attempt (stale).
async fn unfinished(
    tx: &mut SqliteConnection,
    r: &ShardReport,
    mut out: Completion,
) -> Result<Completion> {
    let row = sqlx::query("SELECT status, lease_owner, attempts FROM shards WHERE id = ?")
        .bind(r.shard.0)
        .fetch_one(&mut *tx)
        .await
        .map_err(Error::db("reading a shard"))?;
    let row = Columns::of("shards", &row);
    let status: ShardStatus = row.get("status")?;
    let owner: Option<String> = row.get("lease_owner")?;
    let same_lease = owner.as_deref() == Some(r.worker.0.as_str())
        && row.get::<i64>("attempts")? == i64::from(r.attempt);
    match status {
        ShardStatus::Done if same_lease => out.duplicate = out.inserted == 0,
        ShardStatus::Cancelled | ShardStatus::Failed => out.discarded = true,
        _ => {
            out.discarded = true;
            out.stale = true;
        }
    }
    Ok(out)
}

/// How a scene ended ([`complete_scene`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct SceneEnd {
    /// Its critical combination.
    pub critical: u64,
    /// Whether its batch still has scenes open.
    pub batch_open: bool,
}

/// Records the critical pick of a scene of `batch` whose results are complete, enqueues its
/// augmentation job (unless its batch queues none, or it is a log replay: without DRF agents
/// there is no critical scenario to augment), drops the per-frame series past the
/// `keep_series` most critical combinations and marks it complete. `None`: no shard of it is
/// stored, or it is not open (failed or cancelled meanwhile): nothing changes. The pick is the
/// minimum of the stored shards' own. (A scene leased whole ends in its report's query
/// instead, [`WHOLE_SCENE_REPORT`].)
pub(super) async fn complete_scene(
    c: &mut SqliteConnection,
    scene: i64,
    batch: &str,
    keep_series: Option<u32>,
    now: i64,
) -> Result<Option<SceneEnd>> {
    let Some(pick) = scene_pick(c, scene).await? else {
        return Ok(None);
    };
    if let Some(k) = keep_series {
        drop_series_past(c, scene, k).await?;
    }
    let row = bind_scene_end(sqlx::query(SCENE_END), scene, &pick, now, None)
        .bind(batch)
        .fetch_one(&mut *c)
        .await
        .map_err(Error::db("completing a scene"))?;
    let row = Columns::of("scenes", &row);
    let (ended, batch_open): (bool, bool) = (row.get("ended")?, row.get("batch_open")?);
    Ok(ended.then_some(SceneEnd {
        critical: pick.combination,
        batch_open,
    }))
}

/// A complete scene's critical pick from its stored shards: the lowest (cost, combination) of
/// their own most critical (`None`: no shard stored).
async fn scene_pick(c: &mut SqliteConnection, scene: i64) -> Result<Option<Best>> {
    let pick = sqlx::query(
        "SELECT best_combination, best_cost, best_distance, best_accidents
         FROM shard_results WHERE scene_id = ? ORDER BY best_cost ASC, best_combination ASC
         LIMIT 1",
    )
    .bind(scene)
    .fetch_optional(&mut *c)
    .await
    .map_err(Error::db("picking the critical combination"))?;
    let Some(pick) = pick else {
        return Ok(None);
    };
    let pick = Columns::of("shard_results", &pick);
    Ok(Some(Best {
        combination: pick.int("best_combination")?,
        cost: pick.get("best_cost")?,
        distance: pick.get("best_distance")?,
        accidents: pick.int("best_accidents")?,
    }))
}

/// Drops the per-frame series of a complete scene's combinations past its `k` most critical:
/// each shard kept its own k most critical, so only a scene of several shards has any to
/// drop, and only the shards holding series are read.
async fn drop_series_past(c: &mut SqliteConnection, scene: i64, k: u32) -> Result<()> {
    let rows = sqlx::query(
        "SELECT shard_id, combination_start, combinations, columns_pb, series_pb, verdicts
         FROM shard_results WHERE scene_id = ? AND series_pb IS NOT NULL",
    )
    .bind(scene)
    .fetch_all(&mut *c)
    .await
    .map_err(Error::db("reading kept per-frame series"))?;
    if rows.len() < 2 {
        return Ok(());
    }
    let mut shards = Vec::with_capacity(rows.len());
    let mut costs = Vec::new();
    for r in &rows {
        let r = Columns::of("shard_results", r);
        let shard: i64 = r.get("shard_id")?;
        let first: u64 = r.int("combination_start")?;
        let cols = stored_columns(&r, shard)?;
        for s in &cols.series {
            let cost = s
                .index
                .checked_sub(first)
                .and_then(|k| cols.cost.get(k as usize))
                .ok_or_else(|| {
                    corrupt(
                        "shard_results",
                        "series_pb",
                        shard,
                        format!("series of combination {} outside the shard", s.index),
                    )
                })?;
            costs.push((*cost, s.index));
        }
        shards.push((shard, cols.series));
    }
    costs.sort_by_key(|c| c.1);
    let order: Vec<f64> = costs.iter().map(|c| c.0).collect();
    let keep: HashSet<u64> = most_critical(&order, k as usize)
        .into_iter()
        .map(|i| costs[i].1)
        .collect();
    for (shard, mut series) in shards {
        let before = series.len();
        series.retain(|s| keep.contains(&s.index));
        if series.len() == before {
            continue;
        }
        let blob = (!series.is_empty()).then(|| {
            pb::ShardColumns {
                series,
                ..Default::default()
            }
            .encode_to_vec()
        });
        sqlx::query("UPDATE shard_results SET series_pb = ? WHERE shard_id = ?")
            .bind(blob)
            .bind(shard)
            .execute(&mut *c)
            .await
            .map_err(Error::db("dropping per-frame series past the kept ones"))?;
    }
    Ok(())
}
