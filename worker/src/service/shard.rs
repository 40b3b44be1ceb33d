//! One leased shard, from lease to CompleteShard: decode at the edge (the scenario window comes
//! resolved from the poll loop's [`super::scenarios::ScenarioCache`]), get the policy from the
//! cache, unroll with `drfsearch_sim::search::run_shard` on the blocking pool (never on the
//! runtime that sends heartbeats), then report results or a failure, retrying the report while
//! the coordinator is unreachable (its lease stays alive: the poll loop keeps listing the shard).
//! A shard whose policy could not be fetched because the coordinator was unreachable did not
//! fail: its lease is handed back (no attempt spent), so a coordinator restart while workers
//! download a new version costs those shards nothing.

use std::sync::Arc;
use std::time::Instant;

use backon::Retryable;

use drfsearch_proto::v1 as pb;
use drfsearch_sim::rollout::Progress;
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::search::{CombinationResult, SearchProfile, run_shard_watched};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tonic::Code;
use tracing::{Instrument, info, info_span, warn};

use super::context::Context;
use super::error::ShardError;
use super::ids::{ShardId, WorkerId};
use super::retry::{REPORT, unreachable};
use super::task::{ShardKey, ShardTask, results_to_pb};
use crate::lifecycle::WorkerSecret;
use drfsearch_proto::convert::columns::SeriesKept;

/// How a shard task ended (for the poll loop's bookkeeping and tests).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShardEnd {
    /// Results (or a failure) were delivered.
    Reported,
    /// The coordinator revoked the lease; nothing was sent.
    Revoked,
    /// The report was not delivered: the worker stopped first, or registered again (its
    /// old id's leases are gone, so the report could only be stale).
    Abandoned,
}

/// One lease of a shard: the shard and the attempt it was granted at. A shard revoked and
/// granted again (even to the same worker, in the same poll) is another lease.
pub type LeaseId = (ShardId, u32);

/// Runs one lease to the end. `revoked` is cancelled when the coordinator takes the shard back;
/// `stop` when the worker gives up on in-flight work (drain timeout); either also stops the
/// unroll itself between two steps. The unroll counts its steps into `progress`, which the
/// poll loop's heartbeats report. The lease is sent on `computed` once the unroll is over
/// (before the report), so the poll loop can start the next shard while this one's results
/// travel. The report names the worker that held the lease: a worker registered again under a
/// new id holds none of its old leases.
pub async fn run_lease(
    ctx: Arc<Context>,
    lease: pb::ShardLease,
    scenario: Result<Arc<Scenario>, ShardError>,
    revoked: CancellationToken,
    progress: Arc<Progress>,
    stop: CancellationToken,
    computed: mpsc::UnboundedSender<LeaseId>,
) -> (LeaseId, ShardEnd) {
    let key = ShardKey::of(&lease);
    let span = info_span!("shard", batch = %key.batch_id, scene = %key.scene_id,
                          shard = %key.shard_id, attempt = key.attempt);
    let id = (key.shard_id.clone(), key.attempt);
    let holder = ctx.registration();
    let end = async move {
        let work = async { execute(&ctx, &lease, scenario?, progress.clone()).await };
        let outcome = tokio::select! {
            _ = revoked.cancelled() => None,
            _ = stop.cancelled() => Some(Err(ShardError::Shutdown)),
            r = work => Some(r),
        };
        // A revoked or abandoned unroll stops at its next step instead of running on for
        // nothing on the blocking pool.
        progress.cancel();
        // The receiver lives as long as the poll loop; a send error means it is gone.
        let _ = computed.send((key.shard_id.clone(), key.attempt));
        match outcome {
            None => ShardEnd::Revoked,
            Some(outcome) => report(&ctx, &holder, &key, outcome, &stop).await,
        }
    }
    .instrument(span)
    .await;
    (id, end)
}

/// What an unroll gives the report: every result, what the unroll did and how long it took.
struct Unrolled {
    results: Vec<CombinationResult>,
    /// Whose per-frame series the report carries (the lease's `keep_series`).
    series: SeriesKept,
    profile: SearchProfile,
    seconds: f64,
}

async fn execute(
    ctx: &Context,
    lease: &pb::ShardLease,
    scenario: Arc<Scenario>,
    progress: Arc<Progress>,
) -> Result<Unrolled, ShardError> {
    let task = ShardTask::with_scenario(lease, ctx.config.batch, scenario)?;
    let mut client = ctx.client.clone();
    let policy = ctx.cache.get(&task.policy, &mut client).await?;
    let started = Instant::now();
    let span = tracing::Span::current();
    let n = task.range.end.saturating_sub(task.range.start);
    let series = task.series;
    // The whole unroll on one thread, its policy's products included (`on_one_thread`).
    let (results, profile) = tokio::task::spawn_blocking(move || {
        crate::policy::on_one_thread(|| {
            let _enter = span.enter();
            run_shard_watched(
                &task.scenario,
                &task.agents,
                &task.config,
                policy.as_ref(),
                task.range.clone(),
                &progress,
            )
        })
    })
    .await
    .map_err(|e| ShardError::Crashed(e.to_string()))??;
    let secs = started.elapsed().as_secs_f64();
    metrics::histogram!("drfsearch_worker_shard_seconds").record(secs);
    metrics::counter!("drfsearch_worker_rollouts_total").increment(n);
    metrics::counter!("drfsearch_worker_worlds_stepped_total")
        .increment(profile.unroll.worlds_stepped);
    let u = &profile.unroll;
    info!(
        combinations = n,
        seconds = secs,
        rollouts_per_s = n as f64 / secs.max(1e-9),
        worlds_stepped = u.worlds_stepped,
        combination_steps = u.instance_steps,
        policy_calls = u.policy_calls,
        forward_s = u.forward_s,
        features_s = u.features_s,
        traffic_s = u.traffic_s,
        engine_s = u.engine_s,
        metrics_s = profile.metrics_s,
        "shard unrolled"
    );
    Ok(Unrolled {
        results,
        series,
        profile,
        seconds: secs,
    })
}

/// Codes after which resending the same report can succeed.
fn transient(code: Code) -> bool {
    unreachable(code) || matches!(code, Code::Aborted | Code::Internal)
}

/// Whether the worker still has the registration that held a lease (it registers again when
/// the coordinator forgets it, and the old id's leases are gone).
fn still_holds(ctx: &Context, holder: &(WorkerId, WorkerSecret)) -> bool {
    ctx.worker_id() == holder.0
}

async fn report(
    ctx: &Context,
    holder: &(WorkerId, WorkerSecret),
    key: &ShardKey,
    outcome: Result<Unrolled, ShardError>,
    stop: &CancellationToken,
) -> ShardEnd {
    let outcome = match &outcome {
        Ok(u) => pb::complete_shard_request::Outcome::Results(results_to_pb(
            &u.results, u.series, &u.profile, u.seconds,
        )),
        // Not the shard's failure (the coordinator was unreachable for its policy): another
        // lease, here or elsewhere, runs it without spending an attempt.
        Err(e) if e.hands_back() => {
            warn!(cause = %e, "shard handed back");
            metrics::counter!("drfsearch_worker_shards_handed_back_total").increment(1);
            pb::complete_shard_request::Outcome::HandBack(pb::HandBack {
                reason: e.to_string(),
            })
        }
        Err(e) => {
            warn!(cause = %e, retryable = e.retryable(), "shard failed");
            metrics::counter!("drfsearch_worker_shards_failed_total").increment(1);
            pb::complete_shard_request::Outcome::Failure(pb::ShardFailure::from(e))
        }
    };
    let send = || {
        let req = pb::CompleteShardRequest {
            worker_id: holder.0.clone().into(),
            worker_secret: holder.1.clone().into(),
            shard_id: key.shard_id.clone().into(),
            attempt: key.attempt,
            outcome: Some(outcome.clone()),
        };
        let mut client = ctx.client.clone();
        async move { client.complete_shard(req).await }
    };
    let sending = send
        .retry(REPORT.builder())
        // Not NotFound: the coordinator forgot the lease's holder, so the lease is gone with it
        // (the poll loop registers again and gets new leases). Nor once the worker has
        // registered again: the lease went with the old id, and the coordinator could only
        // answer the report stale.
        .when(|s: &tonic::Status| transient(s.code()) && still_holds(ctx, holder))
        .notify(|s, _| {
            warn!(code = ?s.code(), cause = %s.message(), "reporting the shard failed; retrying");
        });
    // A revocation does not stop the report: the results are computed, sending them is
    // cheap, and the coordinator decides (a heartbeat that crosses the report names a shard
    // the report has just completed, and the coordinator answers it revoked; dropping the
    // reply would lose the count of a shard that was stored).
    let sent = tokio::select! {
        _ = stop.cancelled() => return ShardEnd::Abandoned,
        r = sending => r,
    };
    match sent {
        Err(s) if !still_holds(ctx, holder) => {
            warn!(code = ?s.code(), cause = %s.message(),
                  "the report was not delivered before the worker registered again; the lease \
                   went with its old id");
            return ShardEnd::Abandoned;
        }
        Ok(r) => {
            let r = r.into_inner();
            info!(
                duplicate = r.duplicate,
                discarded = r.discarded,
                stale = r.stale,
                "shard reported"
            );
            metrics::counter!("drfsearch_worker_shards_reported_total").increment(1);
        }
        Err(s) => {
            warn!(code = ?s.code(), cause = %s.message(), "the coordinator refused the report");
        }
    }
    ShardEnd::Reported
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;
    use crate::service::config::WorkerConfig;

    /// A report the coordinator cannot take (nothing listens at its address) is retried while
    /// the worker holds the lease's registration, and given up as soon as the worker has
    /// registered again: it could only be stale.
    #[tokio::test]
    async fn a_report_is_not_retried_after_the_worker_registered_again() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let dir = tempfile::tempdir().expect("tempdir");
        let config = WorkerConfig {
            coordinator: format!("http://127.0.0.1:{port}"),
            policy_cache_dir: dir.path().to_path_buf(),
            rpc_timeout: Duration::from_secs(1),
            ..WorkerConfig::default()
        };
        let channel = tonic::transport::Channel::from_shared(config.coordinator.clone())
            .expect("uri")
            .connect_lazy();
        let client = pb::work_service_client::WorkServiceClient::new(
            drfsearch_proto::client::without_token(channel),
        );
        let ctx = Arc::new(Context::new(config, client, CancellationToken::new()));
        ctx.session
            .set_registration(WorkerId::from("w-old"), WorkerSecret::default());
        let holder = ctx.registration();
        let key = ShardKey {
            shard_id: ShardId::from("7"),
            batch_id: Default::default(),
            scene_id: Default::default(),
            attempt: 1,
        };
        let stop = CancellationToken::new();
        let reporting = tokio::spawn({
            let (ctx, stop) = (ctx.clone(), stop.clone());
            async move {
                report(
                    &ctx,
                    &holder,
                    &key,
                    Err(ShardError::Crashed("x".into())),
                    &stop,
                )
                .await
            }
        });
        // Retrying while the registration holds.
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(
            !reporting.is_finished(),
            "the report gave up while it could still land"
        );
        ctx.session
            .set_registration(WorkerId::from("w-new"), WorkerSecret::default());
        let end = tokio::time::timeout(Duration::from_secs(10), reporting)
            .await
            .expect("the report was still retried after the worker registered again")
            .expect("report task");
        assert_eq!(end, ShardEnd::Abandoned);
    }
}
