//! The reaper: a loop that returns expired shard and job leases to their queues (or fails a
//! shard after its last attempt) and refreshes the queue-depth and worker gauges. It stops when
//! its token is cancelled.

use std::sync::Arc;

use tokio_util::sync::CancellationToken;
use tracing::{error, warn};

use crate::error::Result;
use crate::state::Coordinator;

/// One pass (also called directly by tests with a manual clock).
pub async fn reap_once(c: &Coordinator) -> Result<crate::store::leases::Reaped> {
    let now = c.now();
    let reaped = c.store.reap_expired(now, c.config.max_attempts).await?;
    let jobs = c.store.reap_jobs(now).await?;
    if !reaped.requeued.is_empty() || !reaped.failed.is_empty() || jobs > 0 {
        for s in &reaped.requeued {
            warn!(shard = %s, "lease expired, shard requeued");
        }
        for s in &reaped.failed {
            warn!(shard = %s, "lease expired on the last attempt, shard failed");
        }
        metrics::counter!("drfsearch_leases_expired_total")
            .increment((reaped.requeued.len() + reaped.failed.len()) as u64);
        c.notify();
    }
    let depth = c.store.queue_depth().await?;
    metrics::gauge!("drfsearch_queue_depth_shards").set(depth as f64);
    let since = now - c.config.worker_timeout.as_millis() as i64;
    metrics::gauge!("drfsearch_workers_live").set(c.store.live_workers(since).await? as f64);
    Ok(reaped)
}

/// Runs [`reap_once`] every `reaper_interval` until `shutdown`.
pub async fn run(c: Arc<Coordinator>, shutdown: CancellationToken) {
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
