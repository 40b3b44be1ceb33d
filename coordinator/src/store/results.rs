//! Per-combination results: idempotent writes (one row per scene and combination, `INSERT OR
//! IGNORE`, a shard in a few short transactions whose rows and counts commit together), and
//! what happens when a scene's last result
//! lands: its critical pick (argmin cost, ties to the lowest index), an augmentation job
//! `pending`, the scene `complete` and possibly the batch finished.
//!
//! Metrics are stored as prost-encoded messages in two parts (see [`super::encoding`]). A batch
//! with `keep_series = k` keeps the per-frame series of only its k most critical combinations
//! per scene (lowest cost first, ties to the lowest index, the critical pick's order): a shard
//! stores the series of its own k most critical rows only (any of the scene's k most critical
//! is among them), and completing the scene drops the rest. Scalar verdicts and cost terms stay
//! for every combination.

use std::cmp::Ordering;

use drfsearch_proto::v1 as pb;
use drfsearch_sim::metrics::{CollisionCategory, Metrics, Validator};
use drfsearch_sim::search::CombinationResult;
use sqlx::{QueryBuilder, Sqlite, SqliteConnection};

use super::batches::lifecycle::finish_batch_if_done;
use super::encoding::{StoredMetrics, decode_metrics};
use super::status::{SceneStatus, ShardStatus};
use super::{Columns, Store, corrupt};
use crate::error::{Error, Result};
use crate::ids::{BatchId, JobId, SceneId, ShardId, WorkerId};

/// Rows per result statement (one guarded multi-row INSERT of 25 columns each: SQLite allows
/// 32766 bound values). A poll waits for the write lock behind at most one such statement
/// (see `complete_shard`): with 8 instant fake workers on 2 cores, 64 rows gave a PollWork p99
/// of 7.6–9.7 ms at 27–34k results/s, 32 rows 6.0–6.3 ms at 28–30k/s, 16 rows 5.8–6.0 ms but
/// only 19–21k/s.
pub const ROWS_PER_STATEMENT: usize = 32;

/// A shard's scene and combination range `[start, end)`, and how many of its scene's most
/// critical combinations keep their per-frame series (`None`: all).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShardSpan {
    pub scene: SceneId,
    pub start: u64,
    pub end: u64,
    pub keep_series: Option<u32>,
}

/// The critical pick's order: lower cost first, ties to the lower index (SQLite compares the
/// finite REAL costs the same way: `ORDER BY cost, combination`).
fn critical_order(a: &CombinationResult, b: &CombinationResult) -> Ordering {
    a.cost
        .partial_cmp(&b.cost)
        .unwrap_or(Ordering::Equal)
        .then(a.index.cmp(&b.index))
}

/// Encodes a shard's results for storage: every row's summary, and the per-frame series of
/// all rows (`keep_series` unset) or of the shard's `k` most critical only.
fn encode_rows(
    results: Vec<CombinationResult>,
    keep_series: Option<u32>,
) -> Vec<(CombinationResult, StoredMetrics)> {
    let keep: Option<std::collections::HashSet<u64>> = keep_series.map(|k| {
        let mut order: Vec<&CombinationResult> = results.iter().collect();
        order.sort_by(|a, b| critical_order(a, b));
        order.iter().take(k as usize).map(|r| r.index).collect()
    });
    results
        .into_iter()
        .map(|r| {
            let series = keep.as_ref().is_none_or(|k| k.contains(&r.index));
            let stored = StoredMetrics::encode(&r.metrics, series);
            (r, stored)
        })
        .collect()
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
    /// Result rows actually inserted.
    pub inserted: u64,
    /// Set when this shard completed its scene: (scene, critical combination).
    pub scene_completed: Option<(SceneId, u64)>,
    /// Set when the batch finished with this shard.
    pub batch_finished: Option<BatchId>,
    /// True when this report completed the shard (its work is counted once, here).
    pub completed: bool,
}

fn b(v: bool) -> i64 {
    i64::from(v)
}

/// The multi-row INSERTs of a shard's rows, with every value bound, each inserting only while
/// the shard is still leased to `owner` at `attempt` (a stale worker stores nothing). Built
/// before the writer turn is taken: binding thousands of values is CPU work that need not hold
/// the write lock.
fn insert_queries(
    scene: i64,
    shard: i64,
    owner: &WorkerId,
    attempt: u32,
    rows: &[(CombinationResult, StoredMetrics)],
    now: i64,
) -> Vec<QueryBuilder<Sqlite>> {
    rows.chunks(ROWS_PER_STATEMENT)
        .map(|chunk| {
            let mut q: QueryBuilder<Sqlite> = QueryBuilder::new(
                "INSERT OR IGNORE INTO combination_results (scene_id, combination, distance,
                     accidents, cost, collision_front, collision_rear, collision_side, off_road,
                     displacement_failed, passive_ego, aggressive_ego, aggressive_driving,
                     intervention, intervention_frame, first_collision_frame,
                     first_collision_track, driven_distance, driven_distance_before_intervention,
                     max_displacement, max_distance_to_reference, metrics_pb, series_pb,
                     shard_id, created_ms, at_fault, at_fault_collisions, stopped_ego,
                     stopped_track, active_front, active_rear, active_lateral)
                 SELECT * FROM (",
            );
            q.push_values(chunk, |mut row, (r, stored)| {
                let m: &Metrics = &r.metrics;
                let first = m.first_any_collision();
                row.push_bind(scene)
                    .push_bind(r.index as i64)
                    .push_bind(r.terms.distance)
                    .push_bind(r.terms.accidents as i64)
                    .push_bind(r.cost)
                    .push_bind(b(m.fails(Validator::CollisionFront)))
                    .push_bind(b(m.fails(Validator::CollisionRear)))
                    .push_bind(b(m.fails(Validator::CollisionSide)))
                    .push_bind(b(m.fails(Validator::DistanceToReference)))
                    .push_bind(b(m.fails(Validator::Displacement)))
                    .push_bind(b(m.fails(Validator::PassiveEgo)))
                    .push_bind(b(m.fails(Validator::AggressiveEgo)))
                    .push_bind(b(m.aggressive_driving))
                    .push_bind(m.intervention.map(|f| f.validator.as_str()))
                    .push_bind(m.intervention.map(|f| f.frame as i64))
                    .push_bind(first.map(|c| c.frame as i64))
                    .push_bind(first.map(|c| c.track_id.0 as i64))
                    .push_bind(m.driven_distance)
                    .push_bind(m.driven_distance_before_intervention)
                    .push_bind(m.max_displacement())
                    .push_bind(m.max_distance_to_reference())
                    .push_bind(stored.summary.as_slice())
                    .push_bind(stored.series.as_deref())
                    .push_bind(shard)
                    .push_bind(now)
                    .push_bind(b(m.at_fault()))
                    .push_bind(m.at_fault_collisions() as i64);
                for c in CollisionCategory::ALL {
                    row.push_bind(b(m.has_category(c)));
                }
            });
            q.push(") WHERE EXISTS (SELECT 1 FROM shards WHERE id = ")
                .push_bind(shard)
                .push(" AND status = 'leased' AND lease_owner = ")
                .push_bind(owner.0.clone())
                .push(" AND attempts = ")
                .push_bind(i64::from(attempt))
                .push(")");
            q
        })
        .collect()
}

impl Store {
    /// Stores every result of a shard reported by `worker` for its lease at `attempt` (its
    /// heartbeat is recorded with the first rows). `span` is the shard's, from
    /// [`Store::shard_span`]; `results` must cover its range exactly (the caller checks).
    /// Only the lease holder at the granted attempt stores anything: any other report is
    /// [`Completion::stale`] and changes nothing, and the shard, once done, keeps its last
    /// owner so that the holder's own second report reads as a duplicate, not as stale.
    ///
    /// The rows go in as single guarded INSERT statements of at most [`ROWS_PER_STATEMENT`] rows, each
    /// atomic on its own and one round trip to SQLite under the writer turn, so a poll waiting
    /// for the write lock waits behind a fraction of a millisecond of inserts. Then one
    /// transaction marks the shard `done`, recounts the scene's stored results and, when they
    /// are all there, completes the scene (critical pick, augmentation job) and maybe the
    /// batch. Nothing is lost or counted twice: rows are unique (`INSERT OR IGNORE`) and the
    /// count is recounted, not incremented, so a shard half-stored before a crash is re-leased
    /// (still open) and its second report fills in exactly the missing rows; a scene
    /// completes exactly once (its status guards it). A shard cancelled or failed between two
    /// statements keeps the rows already stored and counts as discarded.
    #[allow(clippy::too_many_arguments)]
    pub async fn complete_shard(
        &self,
        worker: &WorkerId,
        shard: ShardId,
        attempt: u32,
        span: ShardSpan,
        results: Vec<CombinationResult>,
        work: Option<ShardWork>,
        now: i64,
    ) -> Result<Completion> {
        // Encode on the blocking pool, outside the write lock: it is CPU work that must not
        // stall the runtime that answers polls.
        let keep_series = span.keep_series;
        let encoded = tokio::task::spawn_blocking(move || encode_rows(results, keep_series))
            .await
            .map_err(|e| Error::Internal(format!("encoding results: {e}")))?;
        let scene = span.scene.0;
        let mut out = Completion::default();
        for (i, mut insert) in insert_queries(scene, shard.0, worker, attempt, &encoded, now)
            .into_iter()
            .enumerate()
        {
            let mut c = self.write_statements_bulk().await?;
            if i == 0 {
                self.heartbeat(&mut c, worker, now).await?;
            }
            out.inserted += insert
                .build()
                .execute(&mut *c)
                .await
                .map_err(Error::db("inserting results"))?
                .rows_affected();
        }
        let mut tx = self.write().await?;
        let n = |f: fn(&ShardWork) -> u64| work.as_ref().map(|w| f(w).min(i64::MAX as u64) as i64);
        let batch: Option<String> = sqlx::query_scalar(
            "UPDATE shards SET status = 'done', lease_deadline_ms = NULL, updated_ms = ?2,
                 combination_steps = ?5, worlds_stepped = ?6, policy_calls = ?7, compute_ms = ?8
             WHERE id = ?1 AND status = 'leased' AND lease_owner = ?3 AND attempts = ?4
             RETURNING batch_id",
        )
        .bind(shard.0)
        .bind(now)
        .bind(&worker.0)
        .bind(i64::from(attempt))
        .bind(n(|w| w.combination_steps))
        .bind(n(|w| w.worlds_stepped))
        .bind(n(|w| w.policy_calls))
        .bind(n(|w| w.compute_ms))
        .fetch_optional(&mut *tx)
        .await
        .map_err(Error::db("finishing a shard"))?;
        let Some(batch) = batch else {
            // Not this lease's any more: done already (by this very lease: a duplicate report),
            // cancelled or failed, or leased to someone else or at another attempt.
            let row = sqlx::query("SELECT status, lease_owner, attempts FROM shards WHERE id = ?")
                .bind(shard.0)
                .fetch_one(&mut *tx)
                .await
                .map_err(Error::db("reading a shard"))?;
            tx.commit().await.map_err(Error::db("storing results"))?;
            let row = Columns::of("shards", &row);
            let status: ShardStatus = row.get("status")?;
            let owner: Option<String> = row.get("lease_owner")?;
            let same_lease = owner.as_deref() == Some(worker.0.as_str())
                && row.get::<i64>("attempts")? == i64::from(attempt);
            match status {
                ShardStatus::Done if same_lease => out.duplicate = out.inserted == 0,
                ShardStatus::Cancelled | ShardStatus::Failed => out.discarded = true,
                _ => {
                    out.discarded = true;
                    out.stale = true;
                }
            }
            return Ok(out);
        };
        out.completed = true;
        let left: Option<i64> = sqlx::query_scalar(
            "UPDATE scenes SET done_combinations =
                 (SELECT COUNT(*) FROM combination_results WHERE scene_id = ?1), updated_ms = ?2
             WHERE id = ?1 AND status IN ('pending', 'running')
             RETURNING total_combinations - done_combinations",
        )
        .bind(scene)
        .bind(now)
        .fetch_optional(&mut *tx)
        .await
        .map_err(Error::db("counting a scene's results"))?;
        if left.is_some_and(|l| l <= 0) {
            let critical = complete_scene(&mut tx, scene, span.keep_series, now).await?;
            out.scene_completed = critical.map(|c| (SceneId(scene), c));
            if finish_batch_if_done(&mut tx, &batch, now).await? {
                out.batch_finished = Some(BatchId(batch));
            }
        }
        tx.commit().await.map_err(Error::db("storing results"))?;
        Ok(out)
    }

    /// A shard's scene and combination range (read once per report, outside the write lock:
    /// neither ever changes).
    pub async fn shard_span(&self, shard: ShardId) -> Result<ShardSpan> {
        let row = sqlx::query(
            "SELECT h.scene_id, h.combination_start, h.combination_end, b.keep_series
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
            keep_series: row.from("batches").opt_int("keep_series")?,
        })
    }

    /// A scene's results with index in `start..`, at most `limit`, in index order, as the
    /// wire messages GetSceneResults returns: the stored metrics are decoded by prost only
    /// (no domain types), and with `omit_series` the series column is not even read.
    pub async fn scene_results(
        &self,
        scene: SceneId,
        start: u64,
        limit: u32,
        omit_series: bool,
    ) -> Result<Vec<pb::CombinationResult>> {
        let sql = if omit_series {
            "SELECT combination, distance, accidents, cost, metrics_pb, NULL AS series_pb
             FROM combination_results
             WHERE scene_id = ? AND combination >= ? ORDER BY combination LIMIT ?"
        } else {
            "SELECT combination, distance, accidents, cost, metrics_pb, series_pb
             FROM combination_results
             WHERE scene_id = ? AND combination >= ? ORDER BY combination LIMIT ?"
        };
        let rows = sqlx::query(sql)
            .bind(scene.0)
            .bind(start as i64)
            .bind(limit as i64)
            .fetch_all(&self.pool)
            .await
            .map_err(Error::db("reading results"))?;
        rows.iter()
            .map(|r| {
                let r = Columns::of("combination_results", r);
                let index: u64 = r.int("combination")?;
                let summary: Option<&[u8]> = r.get("metrics_pb")?;
                let series: Option<&[u8]> = r.get("series_pb")?;
                let at = || format!("{scene}/{index}");
                let summary = summary
                    .ok_or_else(|| corrupt("combination_results", "metrics_pb", at(), "NULL"))?;
                let metrics = decode_metrics(summary, series)
                    .map_err(|e| corrupt("combination_results", "metrics_pb", at(), e))?;
                Ok(pb::CombinationResult {
                    index,
                    terms: Some(pb::CostTerms {
                        distance: r.get("distance")?,
                        accidents: r.int("accidents")?,
                    }),
                    cost: r.get("cost")?,
                    metrics: Some(metrics),
                })
            })
            .collect()
    }
}

/// Records the critical pick of a scene whose results are complete, enqueues its augmentation
/// job (unless its batch queues none, or it is a log replay: without DRF agents there is no
/// critical scenario to augment), drops the per-frame series past the `keep_series` most
/// critical combinations and marks it complete. Returns the critical combination.
async fn complete_scene(
    c: &mut SqliteConnection,
    scene: i64,
    keep_series: Option<u32>,
    now: i64,
) -> Result<Option<u64>> {
    let pick = sqlx::query(
        "SELECT combination, cost, distance, accidents FROM combination_results
         WHERE scene_id = ? ORDER BY cost ASC, combination ASC LIMIT 1",
    )
    .bind(scene)
    .fetch_optional(&mut *c)
    .await
    .map_err(Error::db("picking the critical combination"))?;
    let Some(pick) = pick else {
        return Ok(None);
    };
    let pick = Columns::of("combination_results", &pick);
    let combination: i64 = pick.get("combination")?;
    sqlx::query(
        "INSERT OR IGNORE INTO critical_picks (scene_id, combination, cost, distance, accidents,
             created_ms) VALUES (?, ?, ?, ?, ?, ?)",
    )
    .bind(scene)
    .bind(combination)
    .bind(pick.get::<f64>("cost")?)
    .bind(pick.get::<f64>("distance")?)
    .bind(pick.get::<i64>("accidents")?)
    .bind(now)
    .execute(&mut *c)
    .await
    .map_err(Error::db("recording a critical pick"))?;
    sqlx::query(
        "INSERT OR IGNORE INTO augmentation_jobs (id, scene_id, combination, policy_version,
             status, created_ms, updated_ms)
         SELECT ?1, s.id, ?2, b.policy_version, 'pending', ?3, ?3
         FROM scenes s JOIN batches b ON b.id = s.batch_id
         WHERE s.id = ?4 AND b.augment = 1 AND s.log_replay = 0 AND s.holdout = 0",
    )
    .bind(JobId::random().0)
    .bind(combination)
    .bind(now)
    .bind(scene)
    .execute(&mut *c)
    .await
    .map_err(Error::db("enqueueing an augmentation job"))?;
    if let Some(k) = keep_series {
        sqlx::query(
            "UPDATE combination_results SET series_pb = NULL
             WHERE scene_id = ?1 AND series_pb IS NOT NULL AND combination NOT IN
                 (SELECT combination FROM combination_results WHERE scene_id = ?1
                  ORDER BY cost ASC, combination ASC LIMIT ?2)",
        )
        .bind(scene)
        .bind(i64::from(k))
        .execute(&mut *c)
        .await
        .map_err(Error::db("dropping per-frame series past the kept ones"))?;
    }
    sqlx::query(
        "UPDATE scenes SET status = ?3, updated_ms = ?2
         WHERE id = ?1 AND status IN ('pending', 'running')",
    )
    .bind(scene)
    .bind(now)
    .bind(SceneStatus::Complete)
    .execute(&mut *c)
    .await
    .map_err(Error::db("completing a scene"))?;
    Ok(Some(combination as u64))
}
