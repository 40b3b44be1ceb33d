//! The reaper: a loop that returns expired shard and training-round leases to their queues (or
//! fails them after their last attempt) and refreshes the queue-depth, batches-by-status and
//! worker gauges. It stops when its token is cancelled.

use std::sync::Arc;

use tokio_util::sync::CancellationToken;
use tracing::{error, info, warn};

use crate::error::Result;
use crate::state::Coordinator;

/// One pass (also called directly by tests with a manual clock).
pub async fn reap_once(c: &Coordinator) -> Result<crate::store::leases::Reaped> {
    let now = c.now();
    let reaped = c
        .store
        .reap_expired(now, c.config.max_attempts, c.config.stall_ms())
        .await?;
    let rounds = c.store.reap_rounds(now, c.config.max_attempts).await?;
    for r in &rounds.requeued {
        warn!(round = %r, "round lease expired, round requeued");
    }
    for r in &rounds.failed {
        warn!(round = %r, "round lease expired on the last attempt, round failed");
    }
    if !rounds.failed.is_empty() {
        metrics::counter!("drfsearch_rounds_failed_total").increment(rounds.failed.len() as u64);
    }
    for (status, n) in c.store.job_counts().await? {
        metrics::gauge!("drfsearch_augmentation_jobs", "status" => status).set(n as f64);
    }
    if !reaped.requeued.is_empty() || !reaped.failed.is_empty() {
        for s in &reaped.requeued {
            warn!(shard = %s, "lease expired, shard requeued");
        }
        for s in &reaped.failed {
            warn!(shard = %s, "lease expired on the last attempt, shard failed");
        }
        metrics::counter!("drfsearch_leases_expired_total")
            .increment((reaped.requeued.len() + reaped.failed.len()) as u64);
        c.work_arrived();
    }
    let depth = c.store.queue_depth().await?;
    metrics::gauge!("drfsearch_queue_depth_shards").set(depth as f64);
    for (status, n) in c.store.batch_counts().await? {
        metrics::gauge!("drfsearch_batches", "status" => status.as_str()).set(n as f64);
    }
    let since = now - c.config.worker_timeout.as_millis() as i64;
    metrics::gauge!("drfsearch_workers_live").set(c.store.live_workers(since).await? as f64);
    Ok(reaped)
}

/// Gives every open lease a full lease period from now (see [`Store::renew_leases_on_start`]):
/// called once when a coordinator starts serving, before its first reaper pass.
///
/// [`Store::renew_leases_on_start`]: crate::store::Store::renew_leases_on_start
pub async fn renew_on_start(c: &Coordinator) -> Result<()> {
    let r = c
        .store
        .renew_leases_on_start(c.now(), c.config.lease_ms(), c.config.round_lease_ms())
        .await?;
    if r.shards + r.rounds > 0 {
        info!(
            shards = r.shards,
            shards_run_out = r.shards_run_out,
            rounds = r.rounds,
            "leases held when the coordinator started renewed for one lease period"
        );
    }
    Ok(())
}

/// Renews the leases held at start ([`renew_on_start`]), then runs [`reap_once`] every
/// `reaper_interval` until `shutdown`.
pub async fn run(c: Arc<Coordinator>, shutdown: CancellationToken) {
    if let Err(e) = renew_on_start(&c).await {
        error!(cause = %crate::error::Chain(&e), "renewing the leases held at start failed");
    }
    let mut tick = tokio::time::interval(c.config.reaper_interval);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => return,
            _ = tick.tick() => {
                if let Err(e) = reap_once(&c).await {
                    error!(cause = %crate::error::Chain(&e), "reaper pass failed");
                }
            }
        }
    }
}
