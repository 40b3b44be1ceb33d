//! The reference a distributed run is checked against (`bench-up`, `chaos`): the results a
//! coordinator's database holds for a batch, and the same scenes searched in process on one
//! thread from the leases that coordinator would send.

use std::time::{Duration, Instant};

use drfsearch_coordinator::ids::ShardId;
use drfsearch_coordinator::store::leases::Lease;
use drfsearch_coordinator::{BatchId, Coordinator};
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use drfsearch_sim::search::{CombinationResult, run_shard_profiled};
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

/// A batch searched in process: its time, results and what its unrolls did.
#[derive(Debug)]
pub struct InProcess {
    /// Seconds in the unrolls alone (the leases' decoding and the policy download excluded).
    pub seconds: f64,
    /// Every scene's results in index order, scenes in submission order.
    pub results: Vec<Vec<CombinationResult>>,
    /// Combination steps and distinct worlds stepped, summed over the scenes.
    pub combination_steps: u64,
    pub worlds_stepped: u64,
}

/// The same scenes searched in process on one thread: each scene's whole range in one
/// `run_shard` call (batches of `worker.batch` combinations, the worker's own), its inputs
/// decoded from the lease the coordinator would send.
pub async fn in_process(
    c: &Coordinator,
    batch: &BatchId,
    url: &str,
    worker: &WorkerOptions,
) -> anyhow::Result<InProcess> {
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
    let mut out = InProcess {
        seconds: 0.0,
        results: Vec::new(),
        combination_steps: 0,
        worlds_stepped: 0,
    };
    for t in tasks {
        let policy = cache.get(&t.policy, &mut work).await?;
        let started = Instant::now();
        let (results, profile) = tokio::task::block_in_place(|| {
            run_shard_profiled(
                &t.scenario,
                &t.agents,
                &t.config,
                policy.as_ref(),
                t.range.clone(),
            )
        })?;
        elapsed += started.elapsed();
        out.results.push(results);
        out.combination_steps += profile.unroll.instance_steps;
        out.worlds_stepped += profile.unroll.worlds_stepped;
    }
    out.seconds = elapsed.as_secs_f64();
    Ok(out)
}
