//! The reference a distributed run is checked against (`bench-up`, `chaos`): the results a
//! coordinator's database holds for a batch, and the same scenes searched in process on one
//! thread from the leases that coordinator would send.

use std::time::{Duration, Instant};

use drfsearch_coordinator::ids::ShardId;
use drfsearch_coordinator::store::leases::Lease;
use drfsearch_coordinator::{BatchId, Coordinator};
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use drfsearch_sim::search::{CombinationResult, run_shard};
use drfsearch_worker::service::ShardTask;
use drfsearch_worker::service::policy_cache::PolicyCache;

use crate::cmd::client::MAX_MESSAGE_BYTES;
use crate::cmd::worker::WorkerOptions;

/// Every scene's stored results in submission order, each scene's in index order.
pub async fn stored_results(
    c: &Coordinator,
    batch: &BatchId,
) -> anyhow::Result<Vec<Vec<CombinationResult>>> {
    let mut out = Vec::new();
    for s in c.store.scenes(batch).await? {
        // One more than the scene has: a duplicate would show as an extra row.
        let limit = u32::try_from(s.total_combinations + 1)?;
        let stored = c.store.scene_results(s.id, 0, limit, false).await?;
        let decoded = stored
            .iter()
            .map(|r| {
                CombinationResult::try_from(r).map_err(|e| {
                    anyhow::anyhow!("stored result {} of scene {}: {e}", r.index, s.id)
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        out.push(decoded);
    }
    Ok(out)
}

/// The same scenes searched in process on one thread: each scene's whole range in one
/// `run_shard` call, its inputs decoded from the lease the coordinator would send.
pub async fn in_process(
    c: &Coordinator,
    batch: &BatchId,
    url: &str,
    worker: &WorkerOptions,
) -> anyhow::Result<(f64, Vec<Vec<CombinationResult>>)> {
    let channel = tonic::transport::Endpoint::from_shared(url.to_string())?
        .connect()
        .await?;
    let mut work = WorkServiceClient::new(drfsearch_proto::client::without_token(channel))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let cache_dir = tempfile::tempdir()?;
    let cache = PolicyCache::new(cache_dir.path().to_path_buf(), worker.threads);
    let mut tasks = Vec::new();
    for s in c.store.scenes(batch).await? {
        let lease = Lease {
            shard: ShardId(0),
            scene: s.id,
            batch: batch.clone(),
            start: 0,
            end: s.total_combinations,
            attempt: 1,
            deadline_ms: 0,
        };
        let wire = drfsearch_coordinator::service::lease::lease_to_pb(c, &lease, true).await?;
        tasks.push(ShardTask::from_lease(&wire, worker.batch)?);
    }
    let mut elapsed = Duration::ZERO;
    let mut out = Vec::new();
    for t in tasks {
        let policy = cache.get(&t.policy, &mut work).await?;
        let started = Instant::now();
        let results = tokio::task::block_in_place(|| {
            run_shard(
                &t.scenario,
                &t.agents,
                &t.config,
                policy.as_ref(),
                t.range.clone(),
            )
        })?;
        elapsed += started.elapsed();
        out.push(results);
    }
    Ok((elapsed.as_secs_f64(), out))
}
