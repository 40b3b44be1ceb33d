//! `drfsearch.v1.WorkService`: registration, polls (heartbeat + leases), shard completion and
//! failure, policy download, and the trainer's rounds ([`super::rounds`]) and policy
//! publishing.

use std::collections::HashSet;
use std::sync::Arc;
use std::time::{Duration, Instant};

use drfsearch_proto::convert::Violations;
use drfsearch_proto::convert::columns::{self, Expected, SeriesKept, to_columns};
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::work_service_server::WorkService;
use drfsearch_proto::{MAX_CACHED_SCENES, PROTOCOL_VERSION};
use drfsearch_sim::search::{CombinationResult, CostTerms, CostWeights};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};
use tracing::{Instrument, debug, info, instrument, warn};

use super::lease::{LeaseTemplate, ResponseBudget, lease_to_pb, template};
use crate::auth::Role;
use crate::error::{Error, Result};
use crate::identity::new_secret;
use crate::ids::{BatchId, PolicyVersion, RoundId, SceneId, ShardId, WorkerId};
use crate::state::Coordinator;
use crate::store::encoding::StoredShard;
use crate::store::leases::{ActiveShard, FailureOutcome, Lease, LeaseClock};
use crate::store::policies::{RoundHolder, RoundPublish};
use crate::store::results::{ShardReport, ShardWork};
use crate::store::rounds::Arm;
use crate::store::workers::Role as WorkerRole;

/// Most shards one poll may list as active (and most progress reports): far more than any
/// worker's capacity and prefetch, small enough to bound the poll's statement.
const MAX_ACTIVE_SHARDS: usize = 1024;

/// The worker-facing service.
#[derive(Debug, Clone)]
pub struct WorkApi {
    pub(crate) c: Arc<Coordinator>,
    /// The server's shutdown: ends the polls waiting for work at once.
    pub(crate) shutdown: CancellationToken,
}

impl WorkApi {
    pub fn new(c: Arc<Coordinator>, shutdown: CancellationToken) -> Self {
        Self { c, shutdown }
    }
}

/// How a poll's wait for work ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Waited {
    /// Work arrived and the poll got a lease (or lost one).
    Served,
    /// The wait was over with nothing to lease.
    Out,
    /// The server began shutting down.
    Stopped,
}

impl Waited {
    fn as_str(self) -> &'static str {
        match self {
            Waited::Served => "served",
            Waited::Out => "out",
            Waited::Stopped => "stopped",
        }
    }
}

fn shard_id(field: &str, s: &str) -> Result<ShardId> {
    ShardId::parse(s).map_err(|e| Error::invalid(field, e.to_string()))
}

/// The shards a poll lists, each with the progress it reports (a shard with progress is
/// active even when `active_shard_ids` leaves it out).
pub(crate) fn active_shards(r: &pb::PollWorkRequest) -> Result<Vec<ActiveShard>> {
    let limit = MAX_ACTIVE_SHARDS;
    if r.active_shard_ids.len() > limit || r.progress.len() > limit {
        return Err(Error::invalid(
            "active_shard_ids",
            format!(
                "{} shards and {} progress reports (at most {limit} each)",
                r.active_shard_ids.len(),
                r.progress.len()
            ),
        ));
    }
    let mut active = r
        .active_shard_ids
        .iter()
        .enumerate()
        .map(|(i, s)| {
            Ok(ActiveShard::waiting(shard_id(
                &format!("active_shard_ids[{i}]"),
                s,
            )?))
        })
        .collect::<Result<Vec<_>>>()?;
    for (i, p) in r.progress.iter().enumerate() {
        let shard = shard_id(&format!("progress[{i}].shard_id"), &p.shard_id)?;
        let steps = Some(p.combination_steps);
        match active.iter_mut().find(|a| a.shard == shard) {
            Some(a) => a.progress = a.progress.max(steps),
            None => active.push(ActiveShard {
                shard,
                progress: steps,
            }),
        }
    }
    Ok(active)
}

/// The scenes a poll says the worker holds the window of.
pub(crate) fn cached_scenes(refs: &[pb::SceneRef]) -> Result<HashSet<(BatchId, SceneId)>> {
    if refs.len() > MAX_CACHED_SCENES {
        return Err(Error::invalid(
            "cached_scenes",
            format!("{} scenes (at most {MAX_CACHED_SCENES})", refs.len()),
        ));
    }
    refs.iter()
        .enumerate()
        .map(|(i, r)| {
            let batch = BatchId::parse(&r.batch_id).map_err(|e| {
                Error::invalid(format!("cached_scenes[{i}].batch_id"), e.to_string())
            })?;
            let scene = SceneId::parse(&r.scene_id).map_err(|e| {
                Error::invalid(format!("cached_scenes[{i}].scene_id"), e.to_string())
            })?;
            Ok((batch, scene))
        })
        .collect()
}

impl WorkApi {
    /// PollWork without the transport. A poll that asks for a wait (`wait_ms`), has free
    /// slots and finds nothing to lease and nothing revoked waits for work: it tries the queue
    /// again each time work arrives ([`Coordinator::work_arrived`]) and answers with the first
    /// lease granted, or when its wait (capped at the idle poll interval) is over, or at once
    /// on shutdown. Leases are extended by every try, the first included.
    pub async fn poll(&self, r: pb::PollWorkRequest) -> Result<pb::PollWorkResponse> {
        let started = Instant::now();
        let worker = self
            .c
            .authenticate_worker(&r.worker_id, &r.worker_secret)
            .await?;
        let active = active_shards(&r)?;
        let cached = cached_scenes(&r.cached_scenes)?;
        let n = r.free_slots.min(self.c.config.max_leases_per_poll);
        let prefetch = r.prefetch_slots.min(n);
        // Subscribed before the first try: work arriving between it and the wait wakes it.
        let mut arrivals = self.c.work_arrivals();
        let (mut revoked, mut granted) = self.try_poll(&worker, &active, n, prefetch).await?;
        let mut waited = None;
        // Only a poll with an idle slot waits: one whose free slots would all queue behind
        // running leases is answered at once, so its worker hears of its unrolls' ends.
        if granted.is_empty() && revoked.is_empty() && n > prefetch && r.wait_ms > 0 {
            let wait =
                Duration::from_millis(r.wait_ms.into()).min(self.c.config.idle_poll_interval);
            if let Some(_permit) = self.c.wait_permit(&worker) {
                let from = Instant::now();
                let until = tokio::time::Instant::from_std(from) + wait;
                let end = loop {
                    tokio::select! {
                        _ = self.shutdown.cancelled() => break Waited::Stopped,
                        _ = tokio::time::sleep_until(until) => break Waited::Out,
                        changed = arrivals.changed() => {
                            if changed.is_err() {
                                break Waited::Stopped;
                            }
                            (revoked, granted) =
                                self.try_poll(&worker, &active, n, prefetch).await?;
                            if !granted.is_empty() || !revoked.is_empty() {
                                break Waited::Served;
                            }
                        }
                    }
                };
                metrics::counter!("drfsearch_poll_waits_total", "end" => end.as_str()).increment(1);
                waited = Some((end, from.elapsed()));
            }
        }
        if !revoked.is_empty() {
            // A revoked lease may be back in the queue.
            self.c.work_arrived();
        }
        let mut leases = Vec::with_capacity(granted.len());
        let mut budget = ResponseBudget::new(self.c.config.max_message_bytes, r.windows_once);
        let mut unsent = Vec::new();
        for l in &granted {
            if !unsent.is_empty() {
                unsent.push(l.shard);
                continue;
            }
            let window =
                !cached.contains(&(l.batch.clone(), l.scene)) && budget.needs_window(l.scene);
            let pb = lease_to_pb(&self.c, l, window).await?;
            if budget.take(&pb, l.scene) {
                debug!(worker = %worker, batch = %l.batch, scene = %l.scene, shard = %l.shard,
                       attempt = l.attempt, "shard leased");
                leases.push(pb);
            } else {
                unsent.push(l.shard);
            }
        }
        if !unsent.is_empty() {
            debug!(worker = %worker, unsent = unsent.len(), "the response is full: leases handed back");
            self.c.store.hand_back_unsent(&worker, &unsent).await?;
            self.c.work_arrived();
        }
        if !granted.is_empty() {
            metrics::counter!("drfsearch_leases_granted_total").increment(leases.len() as u64);
            self.c.notify();
        }
        // The poll's own cost: the time it waited for work is not the coordinator's.
        let waited_for = waited.map_or(Duration::ZERO, |(_, d)| d);
        metrics::histogram!("drfsearch_poll_seconds")
            .record(started.elapsed().saturating_sub(waited_for).as_secs_f64());
        // A poll that waited its wait out comes back at once; one that could not wait, or
        // was cut short by shutdown, after the idle interval.
        let poll_after_ms = match waited {
            _ if !leases.is_empty() => 0,
            Some((Waited::Out | Waited::Served, _)) => 0,
            _ => self.c.config.idle_poll_interval.as_millis() as u64,
        };
        Ok(pb::PollWorkResponse {
            leases,
            revoked_shard_ids: revoked.iter().map(|s| s.to_string()).collect(),
            poll_after_ms,
        })
    }

    /// One try of a poll against the store: extends the leases `active` lists, revokes
    /// those the worker lost and grants up to `n` new ones (`prefetch` of them only while the
    /// queue is long enough, [`crate::store::Store::poll`]).
    async fn try_poll(
        &self,
        worker: &WorkerId,
        active: &[ActiveShard],
        n: u32,
        prefetch: u32,
    ) -> Result<(Vec<ShardId>, Vec<Lease>)> {
        let clock = LeaseClock {
            now: self.c.now(),
            lease_ms: self.c.config.lease_ms(),
            stall_ms: self.c.config.stall_ms(),
        };
        self.c.store.poll(worker, active, n, prefetch, clock).await
    }

    /// CompleteShard without the transport.
    pub async fn complete(&self, r: pb::CompleteShardRequest) -> Result<pb::CompleteShardResponse> {
        let worker = self
            .c
            .authenticate_worker(&r.worker_id, &r.worker_secret)
            .await?;
        let shard = shard_id("shard_id", &r.shard_id)?;
        let now = self.c.now();
        // `instrument` rather than a held `span.enter()`: a guard held across an `.await` keeps
        // the span entered on this thread while it polls other requests (their events would
        // carry this shard) and exits it on whichever thread the task resumes on.
        let span = tracing::info_span!("complete_shard", worker = %worker, shard = %shard,
                                       attempt = r.attempt);
        self.apply_outcome(worker, shard, r.attempt, now, r.outcome)
            .instrument(span)
            .await
    }

    /// CompleteShard's outcome applied to the store, in the caller's `complete_shard` span.
    async fn apply_outcome(
        &self,
        worker: WorkerId,
        shard: ShardId,
        attempt: u32,
        now: i64,
        outcome: Option<pb::complete_shard_request::Outcome>,
    ) -> Result<pb::CompleteShardResponse> {
        match outcome {
            None => Err(Error::invalid(
                "outcome",
                "set `results`, `failure` or `hand_back`",
            )),
            Some(pb::complete_shard_request::Outcome::HandBack(h)) => {
                self.c.store.touch_worker(&worker, now).await?;
                let reason: String = h.reason.chars().take(2000).collect();
                let outcome = self
                    .c
                    .store
                    .hand_back_shard(&worker, shard, attempt, &reason, now)
                    .await?;
                if outcome == FailureOutcome::Stale {
                    stale_report("shard", "hand_back");
                } else {
                    info!(reason = %reason, outcome = ?outcome, "shard handed back");
                    metrics::counter!("drfsearch_shards_handed_back_total").increment(1);
                }
                self.c.work_arrived();
                Ok(pb::CompleteShardResponse {
                    duplicate: false,
                    discarded: matches!(outcome, FailureOutcome::Ignored | FailureOutcome::Stale),
                    stale: outcome == FailureOutcome::Stale,
                })
            }
            Some(pb::complete_shard_request::Outcome::Failure(f)) => {
                self.c.store.touch_worker(&worker, now).await?;
                let reason = printable(&f.reason, 2000);
                let outcome = self
                    .c
                    .store
                    .fail_shard(
                        &worker,
                        shard,
                        attempt,
                        f.retryable,
                        &reason,
                        self.c.config.max_attempts,
                        now,
                    )
                    .await?;
                if outcome == FailureOutcome::Stale {
                    stale_report("shard", "failure");
                } else {
                    warn!(retryable = f.retryable, reason = %reason, outcome = ?outcome, "shard failed");
                }
                if outcome == FailureOutcome::Failed {
                    metrics::counter!("drfsearch_shards_failed_total").increment(1);
                }
                self.c.work_arrived();
                Ok(pb::CompleteShardResponse {
                    duplicate: false,
                    discarded: matches!(outcome, FailureOutcome::Ignored | FailureOutcome::Stale),
                    stale: outcome == FailureOutcome::Stale,
                })
            }
            Some(pb::complete_shard_request::Outcome::Results(res)) => {
                let span = self.c.store.shard_span(shard).await?;
                let t = template(&self.c, span.scene).await?;
                let checks = ResultChecks::of(&t);
                let most_steps = (span.end - span.start).saturating_mul(u64::from(checks.steps));
                let work = res
                    .stats
                    .as_ref()
                    .map(|s| shard_work(s, most_steps))
                    .transpose()?;
                // Checking and encoding a shard's results is CPU work: off the runtime.
                let (start, end) = (span.start, span.end);
                let kept = SeriesKept::from_keep(span.keep_series);
                let stored = tokio::task::spawn_blocking(move || {
                    encode_results(res, start, end, &checks, kept)
                })
                .await
                .map_err(|e| Error::Internal(format!("encoding results: {e}")))??;
                let done = self
                    .c
                    .store
                    .complete_shard(ShardReport {
                        worker,
                        shard,
                        attempt,
                        span,
                        stored,
                        work,
                        now,
                    })
                    .await?;
                if done.stale {
                    stale_report("shard", "results");
                }
                metrics::counter!("drfsearch_results_persisted_total").increment(done.inserted);
                if let (true, Some(w)) = (done.completed, work) {
                    metrics::counter!("drfsearch_combination_steps_total")
                        .increment(w.combination_steps);
                    metrics::counter!("drfsearch_worlds_stepped_total").increment(w.worlds_stepped);
                }
                if let Some((scene, critical)) = done.scene_completed {
                    info!(scene = %scene, critical, "scene complete");
                    self.c.forget_payload(scene);
                    metrics::counter!("drfsearch_scenes_completed_total").increment(1);
                }
                if let Some(b) = &done.batch_finished {
                    info!(batch = %b, "batch finished");
                    self.c.feeds.ended(b);
                }
                self.c.notify();
                Ok(pb::CompleteShardResponse {
                    duplicate: done.duplicate,
                    discarded: done.discarded,
                    stale: done.stale,
                })
            }
        }
    }
}

/// A report from someone who does not hold the lease (shard or round) at the attempt it names:
/// ignored by the store, counted and logged at warn in the caller's span (which names the
/// worker, the shard or round and the attempt).
pub(crate) fn stale_report(kind: &'static str, report: &'static str) {
    metrics::counter!("drfsearch_stale_reports_total", "kind" => kind, "report" => report)
        .increment(1);
    warn!(
        kind,
        report, "stale report ignored: not the lease holder at this attempt"
    );
}

/// `s` without control characters (a terminal printing a worker's failure text must not run
/// its escape sequences), at most `max` characters.
pub(crate) fn printable(s: &str, max: usize) -> String {
    s.chars()
        .map(|c| if c.is_control() { ' ' } else { c })
        .take(max)
        .collect()
}

/// What every result of a shard must agree with: its batch's steps and cost weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ResultChecks {
    pub steps: u32,
    pub weights: CostWeights,
}

impl ResultChecks {
    pub(crate) fn of(t: &LeaseTemplate) -> ResultChecks {
        ResultChecks {
            steps: t.steps,
            // Stored settings state both weights (`From<&BatchSettings>`).
            weights: CostWeights {
                distance: t
                    .weights
                    .distance
                    .unwrap_or(CostWeights::default().distance),
                accidents: t
                    .weights
                    .accidents
                    .unwrap_or(CostWeights::default().accidents),
            },
        }
    }

    /// The checks of [`ResultChecks::check`] on columns that passed `columns::check` (which
    /// checked the steps, the lengths and that every number is finite): every distance term
    /// is non-negative, every cost is the one its terms give under the batch's weights, bit
    /// for bit, and each series has a value per frame or none.
    fn check_columns(&self, c: &pb::ShardColumns, v: &mut Violations) {
        for (k, (&distance, &accidents)) in c.distance.iter().zip(&c.accidents).enumerate() {
            if distance < 0.0 {
                v.push_with(
                    || format!("distance[{k}]"),
                    || format!("{distance} is negative (a sum of distances)"),
                );
            }
            let expected = CostTerms {
                distance,
                accidents,
            }
            .cost(&self.weights);
            if c.cost[k].to_bits() != expected.to_bits() {
                v.push_with(
                    || format!("cost[{k}]"),
                    || {
                        format!(
                            "{} is not the cost of its terms under the batch's weights ({expected})",
                            c.cost[k]
                        )
                    },
                );
            }
        }
        let n = self.steps as usize + 1;
        for (i, s) in c.series.iter().enumerate() {
            let Some(m) = &s.series else { continue };
            for (name, xs) in [
                ("displacement_error", &m.displacement_error),
                ("speed_difference", &m.speed_difference),
                ("ego_risk", &m.ego_risk),
            ] {
                if !xs.is_empty() && xs.len() != n {
                    v.push_with(
                        || format!("series[{i}].series.{name}"),
                        || {
                            format!(
                                "{} values; a series has one per frame ({n}) or none",
                                xs.len()
                            )
                        },
                    );
                }
            }
        }
    }

    /// The cheap checks of one decoded result: its steps are the batch's, its per-frame series
    /// have a value per frame (or none), its distance term is non-negative and its cost is
    /// the one its terms give under the batch's weights, bit for bit (a worker computes it so).
    fn check(&self, r: &CombinationResult, v: &mut Violations) {
        let m = &r.metrics;
        if m.steps != self.steps as usize {
            v.push_with(
                || "metrics.steps".into(),
                || format!("{} differs from the batch's {} steps", m.steps, self.steps),
            );
            return;
        }
        let n = m.steps + 1;
        for (name, s) in [
            ("displacement_error", &m.displacement_error),
            ("speed_difference", &m.speed_difference),
            ("ego_risk", &m.ego_risk),
        ] {
            if !s.is_empty() && s.len() != n {
                v.push_with(
                    || format!("metrics.{name}"),
                    || {
                        format!(
                            "{} values; a series has one per frame ({n}) or none",
                            s.len()
                        )
                    },
                );
            }
        }
        if r.terms.distance < 0.0 {
            v.push_with(
                || "terms.distance".into(),
                || format!("{} is negative (a sum of distances)", r.terms.distance),
            );
        }
        let expected = r.terms.cost(&self.weights);
        if r.cost.to_bits() != expected.to_bits() {
            v.push_with(
                || "cost".into(),
                || {
                    format!(
                        "{} is not the cost of its terms under the batch's weights ({expected})",
                        r.cost
                    )
                },
            );
        }
    }
}

/// The work a shard's worker reports with its results: at most `most_steps`, the shard's
/// combinations x the batch's steps.
fn shard_work(s: &pb::UnrollStats, most_steps: u64) -> Result<ShardWork> {
    if s.combination_steps > most_steps {
        return Err(Error::invalid(
            "results.stats.combination_steps",
            format!(
                "{} is more than the shard's combinations x steps ({most_steps})",
                s.combination_steps
            ),
        ));
    }
    if s.worlds_stepped > s.combination_steps {
        return Err(Error::invalid(
            "results.stats.worlds_stepped",
            format!(
                "{} is more than the {} combination steps",
                s.worlds_stepped, s.combination_steps
            ),
        ));
    }
    if !(s.seconds.is_finite() && s.seconds >= 0.0) {
        return Err(Error::invalid(
            "results.stats.seconds",
            "must be finite and non-negative",
        ));
    }
    Ok(ShardWork {
        combination_steps: s.combination_steps,
        worlds_stepped: s.worlds_stepped,
        policy_calls: s.policy_calls,
        compute_ms: (s.seconds * 1e3).round() as u64,
    })
}

/// Checks a shard's results against its range `start..end` and its batch ([`ResultChecks`])
/// and encodes them for storage, keeping the series `kept` asks for. Columns (what workers
/// send) are checked as they are; one message per combination is decoded and put in columns.
pub(crate) fn encode_results(
    res: pb::ShardResults,
    start: u64,
    end: u64,
    checks: &ResultChecks,
    kept: SeriesKept,
) -> Result<StoredShard> {
    let columns = match res.columns {
        Some(_) if !res.results.is_empty() => {
            return Err(Error::invalid(
                "results",
                "set `columns` or `results`, not both",
            ));
        }
        Some(c) => c,
        None => to_columns(&decode_results(&res, start, end, checks)?, kept),
    };
    let want = Expected {
        range: start..end,
        steps: checks.steps,
    };
    let at =
        columns::check(&columns, &want).map_err(|v| Error::from(v.under("results.columns")))?;
    let mut v = Violations::default();
    checks.check_columns(&columns, &mut v);
    if !v.is_empty() {
        return Err(v.under("results.columns").into());
    }
    StoredShard::encode(columns, &at, start, kept).ok_or_else(|| {
        Error::invalid(
            "results",
            format!("the shard {start}..{end} has no combinations"),
        )
    })
}

/// Decodes a shard's results and checks they cover `start..end` exactly, each index once, and
/// agree with the batch ([`ResultChecks`]).
pub(crate) fn decode_results(
    res: &pb::ShardResults,
    start: u64,
    end: u64,
    checks: &ResultChecks,
) -> Result<Vec<CombinationResult>> {
    let mut v = Violations::default();
    let count = |given: usize| {
        Error::invalid(
            "results.results",
            format!("the indices must be exactly {start}..{end}, each once ({given} given)"),
        )
    };
    // Counted before anything is decoded: each result's metrics allocate per step.
    if res.results.len() as u64 != end.saturating_sub(start) {
        return Err(count(res.results.len()));
    }
    // Steps checked before decoding too: a result's metrics allocate per step.
    if let Some((i, m)) = res.results.iter().enumerate().find_map(|(i, x)| {
        x.metrics
            .as_ref()
            .map(|m| (i, m))
            .filter(|(_, m)| m.steps != checks.steps)
    }) {
        return Err(Error::invalid(
            format!("results.results[{i}].metrics.steps"),
            format!(
                "{} differs from the batch's {} steps",
                m.steps, checks.steps
            ),
        ));
    }
    let mut decoded = Vec::with_capacity(res.results.len());
    for (i, x) in res.results.iter().enumerate() {
        match CombinationResult::try_from(x) {
            Ok(d) => {
                let mut e = Violations::default();
                checks.check(&d, &mut e);
                if e.is_empty() {
                    decoded.push(d);
                } else {
                    v.extend_under(&format!("results.results[{i}]"), e);
                }
            }
            Err(e) => v.extend_under(&format!("results.results[{i}]"), e),
        }
    }
    let mut idx: Vec<u64> = decoded.iter().map(|d| d.index).collect();
    idx.sort_unstable();
    if !v.is_empty() {
        return Err(v.into());
    }
    if !idx.iter().copied().eq(start..end) {
        return Err(count(idx.len()));
    }
    Ok(decoded)
}

#[tonic::async_trait]
impl WorkService for WorkApi {
    #[instrument(skip_all, fields(role = request.get_ref().role, capacity = request.get_ref().capacity))]
    async fn register_worker(
        &self,
        request: Request<pb::RegisterWorkerRequest>,
    ) -> Result<Response<pb::RegisterWorkerResponse>, Status> {
        let r = request.into_inner();
        if r.protocol_version != PROTOCOL_VERSION {
            return Err(Error::FailedPrecondition(format!(
                "worker protocol version {} is not supported: this coordinator speaks {PROTOCOL_VERSION}",
                r.protocol_version
            ))
            .into());
        }
        let role = match pb::WorkerRole::try_from(r.role) {
            Ok(pb::WorkerRole::Search) => WorkerRole::Search,
            Ok(pb::WorkerRole::Trainer) => WorkerRole::Trainer,
            _ => return Err(Error::invalid("role", "must be SEARCH or TRAINER").into()),
        };
        if r.capacity == 0 {
            return Err(Error::invalid("capacity", "must be at least 1").into());
        }
        let name = printable(&r.name, 200);
        let (secret, digest) = new_secret();
        let id = self
            .c
            .store
            .register_worker(
                role,
                r.capacity,
                &name,
                r.protocol_version,
                &digest,
                self.c.now(),
            )
            .await?;
        info!(worker = %id, name = %name, "worker registered");
        // The role's own lease: shards for a search worker, training rounds for a trainer.
        let lease_ms = match role {
            WorkerRole::Search => self.c.config.lease_ms(),
            WorkerRole::Trainer => self.c.config.round_lease_ms(),
        } as u64;
        Ok(Response::new(pb::RegisterWorkerResponse {
            worker_id: id.0,
            protocol_version: PROTOCOL_VERSION,
            lease_duration_ms: lease_ms,
            heartbeat_interval_ms: (lease_ms / 3).max(1),
            worker_secret: secret,
        }))
    }

    async fn poll_work(
        &self,
        request: Request<pb::PollWorkRequest>,
    ) -> Result<Response<pb::PollWorkResponse>, Status> {
        Ok(Response::new(self.poll(request.into_inner()).await?))
    }

    async fn complete_shard(
        &self,
        request: Request<pb::CompleteShardRequest>,
    ) -> Result<Response<pb::CompleteShardResponse>, Status> {
        Ok(Response::new(self.complete(request.into_inner()).await?))
    }

    type FetchPolicyStream = ReceiverStream<Result<pb::PolicyChunk, Status>>;

    #[instrument(skip_all, fields(version = %request.get_ref().version))]
    async fn fetch_policy(
        &self,
        request: Request<pb::FetchPolicyRequest>,
    ) -> Result<Response<Self::FetchPolicyStream>, Status> {
        let version = PolicyVersion::parse(&request.get_ref().version)
            .map_err(|e| Error::invalid("version", e.to_string()))?;
        let (row, weights) = self.c.policy_weights(&version).await?;
        let chunk = self.c.config.policy_chunk_bytes;
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            let total = weights.len() as u64;
            let mut offset = 0usize;
            loop {
                let end = (offset + chunk).min(weights.len());
                let first = offset == 0;
                let msg = pb::PolicyChunk {
                    version: row.version.0.clone(),
                    manifest_json: if first {
                        row.manifest_json.clone()
                    } else {
                        String::new()
                    },
                    weights_sha256: if first {
                        row.weights_sha256.clone()
                    } else {
                        String::new()
                    },
                    total_bytes: if first { total } else { 0 },
                    offset: offset as u64,
                    data: weights[offset..end].to_vec(),
                };
                if tx.send(Ok(msg)).await.is_err() || end >= weights.len() {
                    break;
                }
                offset = end;
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn poll_training_round(
        &self,
        request: Request<pb::PollTrainingRoundRequest>,
    ) -> Result<Response<pb::PollTrainingRoundResponse>, Status> {
        Ok(Response::new(self.poll_round(request.into_inner()).await?))
    }

    async fn complete_training_round(
        &self,
        request: Request<pb::CompleteTrainingRoundRequest>,
    ) -> Result<Response<pb::CompleteTrainingRoundResponse>, Status> {
        Ok(Response::new(
            self.complete_round(request.into_inner()).await?,
        ))
    }

    #[instrument(skip_all, fields(
        version = %request.get_ref().version,
        round = %request.get_ref().round_id,
        worker = %request.get_ref().worker_id,
        attempt = request.get_ref().attempt,
    ))]
    async fn publish_policy(
        &self,
        request: Request<pb::PublishPolicyRequest>,
    ) -> Result<Response<pb::PublishPolicyResponse>, Status> {
        let role = crate::auth::caller(&request);
        let r = request.into_inner();
        let version = PolicyVersion::parse(&r.version)
            .map_err(|e| Error::invalid("version", e.to_string()))?;
        // Lineage is the registry's record of what was trained from what: a round states it
        // (its parent is the round's), otherwise only an admin may.
        if r.round_id.is_empty() && !r.parent_version.is_empty() && role != Role::Admin {
            return Err(Error::PermissionDenied(
                "parent_version outside a training round needs an admin token".into(),
            )
            .into());
        }
        let parent = if r.parent_version.is_empty() {
            None
        } else {
            Some(
                PolicyVersion::parse(&r.parent_version)
                    .map_err(|e| Error::invalid("parent_version", e.to_string()))?,
            )
        };
        if r.round_id.is_empty() {
            self.c
                .store
                .register_policy(
                    &version,
                    &r.manifest_json,
                    r.weights,
                    &r.weights_sha256,
                    parent.as_ref(),
                    self.c.now(),
                )
                .await?;
            info!("policy published");
            return Ok(Response::new(pb::PublishPolicyResponse {
                version: version.0,
                ..Default::default()
            }));
        }
        let round =
            RoundId::parse(&r.round_id).map_err(|e| Error::invalid("round_id", e.to_string()))?;
        let worker = self
            .c
            .authenticate_worker(&r.worker_id, &r.worker_secret)
            .await?;
        let holder = RoundHolder {
            worker: &worker.0,
            attempt: r.attempt,
        };
        let outcome = self
            .c
            .store
            .register_round_policy(
                &version,
                &r.manifest_json,
                r.weights,
                &r.weights_sha256,
                parent.as_ref(),
                &round,
                if r.control { Arm::Control } else { Arm::Child },
                &holder,
                self.c.now(),
            )
            .await?;
        let (version, already_published, stale) = match outcome {
            RoundPublish::Published(v) => {
                info!(round = %round, "round's policy published");
                (v.0, false, false)
            }
            RoundPublish::AlreadyPublished(v) => {
                info!(round = %round, published = %v, "the round had already published a version");
                (v.0, true, false)
            }
            RoundPublish::Stale => {
                stale_report("round", "publish");
                (String::new(), false, true)
            }
        };
        Ok(Response::new(pb::PublishPolicyResponse {
            version,
            already_published,
            stale,
        }))
    }
}
