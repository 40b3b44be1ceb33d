//! A trained-policy search end to end: an imitation-learning checkpoint published over gRPC
//! (`WorkService.PublishPolicy`, the call `drfsearch publish` makes), listed by
//! `SearchService.ListPolicies`, downloaded by two real search workers (`FetchPolicy`, SHA-256
//! checked, cached) and searched on the real Lyft sample; the distributed results must equal
//! the in-process search with the same checkpoint loaded locally, bit for bit. The distributed
//! helpers (coordinator, workers, comparison) are those of `distributed.rs`.

use std::path::Path;
use std::time::Duration;

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use drfsearch_tests::policies_with_manifests;
use drfsearch_worker::policy::checkpoint::{self, Manifest, SaveInfo};
use drfsearch_worker::policy::{
    HeadKind, IlPolicy, InferenceOptions, ModelConfig, Preset, UrbanDriver, params,
};
use drfsearch_worker::service::PolicyPackage;
use tonic::transport::Channel;

use super::distributed::{
    RunningCoordinator, assert_matches_in_process, assert_one_row_per_combination, config,
    loopback, request, start_worker, stop_workers, submit, wait_finished,
};

/// M: 2^3 = 8 combinations per window.
const AGENTS: u32 = 3;

/// A fresh (untrained) small-preset checkpoint in `dir`, initialised from `seed`.
fn fresh_checkpoint(dir: &Path, seed: u64) -> Manifest {
    let cfg = ModelConfig::preset(Preset::Small, HeadKind::Spline);
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    UrbanDriver::new(&cfg, vb).expect("model");
    params::init_deterministic(&varmap, seed).expect("init");
    let info = SaveInfo {
        model: &cfg,
        training: None,
        iteration: 0,
        datasets: &[],
        parent: None,
        round: None,
    };
    checkpoint::save(dir, &params::named_tensors(&varmap), None, &info).expect("save")
}

async fn work_client(c: &RunningCoordinator) -> WorkServiceClient<Channel> {
    let ch = Channel::from_shared(format!("http://{}", c.addr))
        .expect("uri")
        .connect()
        .await
        .expect("connect");
    WorkServiceClient::new(ch).max_encoding_message_size(64 << 20)
}

/// Publishes a fresh checkpoint, checks ListPolicies, searches the windows at `starts` with two
/// workers and shards of `shard_size` combinations, and compares with the in-process search.
async fn publish_and_search(shard_size: u64, starts: &[u32]) {
    let dir = tempfile::tempdir().expect("tempdir");
    let ck = dir.path().join("checkpoint");
    let manifest = fresh_checkpoint(&ck, 7);
    let version = format!("il-{}", manifest.version);
    let c =
        RunningCoordinator::start(&dir.path().join("il.db"), config(shard_size), loopback()).await;

    // Publish exactly what `drfsearch publish` sends: the folder's manifest text and weights.
    let pkg = PolicyPackage::checkpoint(&ck).expect("package");
    let published = work_client(&c)
        .await
        .publish_policy(pb::PublishPolicyRequest {
            version: version.clone(),
            manifest_json: pkg.manifest_json.clone(),
            weights_sha256: pkg.sha256(),
            weights: pkg.weights.clone(),
            parent_version: String::new(),
            ..Default::default()
        })
        .await
        .expect("publish")
        .into_inner();
    assert_eq!(published.version, version);

    let mut client = c.client().await;
    let listed = policies_with_manifests(&mut client).await;
    let info = listed
        .iter()
        .find(|p| p.version == version)
        .unwrap_or_else(|| panic!("{version} not in {listed:?}"));
    assert_eq!(info.weights_sha256, manifest.weights_sha256);
    assert_eq!(info.weights_bytes, pkg.weights.len() as u64);
    assert_eq!(info.manifest_json, pkg.manifest_json);
    assert_eq!(info.parent_version, "");

    // Both workers are registered before the batch exists, so both lease shards at once
    // (each takes its capacity plus its prefetch of one): neither can finish the batch alone
    // before the other's first poll, 50 ms after its idle one.
    let workers: Vec<_> = (0..2)
        .map(|i| start_worker(c.addr, &format!("il{i}"), 1, dir.path()))
        .collect();
    let t0 = std::time::Instant::now();
    while c.scalar("SELECT COUNT(*) FROM workers").await < 2 {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "workers never registered"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let key = format!("il-{shard_size}");
    let batch = submit(&mut client, request(&version, starts, AGENTS, &key)).await;
    let b = wait_finished(&mut client, &batch, Duration::from_secs(60)).await;

    let local = IlPolicy::load(&ck, &InferenceOptions::default()).expect("load locally");
    assert_matches_in_process(&mut client, &b, starts, AGENTS as usize, &local).await;
    let combinations = 1i64 << AGENTS;
    assert_one_row_per_combination(&c, starts.len() as i64 * combinations).await;

    // Each worker downloaded the version into its own cache, byte for byte.
    let short = &manifest.weights_sha256[..16];
    for i in 0..2 {
        let cached = dir
            .path()
            .join(format!("il{i}"))
            .join(format!("{version}-{short}"));
        let weights = std::fs::read(cached.join(checkpoint::WEIGHTS_FILE))
            .unwrap_or_else(|e| panic!("worker il{i} has no cached copy in {cached:?}: {e}"));
        assert_eq!(weights, pkg.weights, "worker il{i}");
    }

    stop_workers(workers).await;
    c.stop().await;
}

/// One shard per window (2^M = 8 combinations): every worker unrolls a window in one batch of
/// 8, as the in-process search does.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_published_il_policy_searched_by_two_workers_matches_the_in_process_search() {
    publish_and_search(1 << AGENTS, &[10, 60, 110, 160]).await;
}

/// Shards of 2 combinations: a worker unrolls 2 at a time, the in-process search 8 (the tail's
/// products go through `SmallMatmul` on the workers and candle's GEMM in process). Every
/// combination's result must not depend on what it is batched with (DESIGN.md), so the two
/// still agree bit for bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn il_results_do_not_depend_on_the_shard_size() {
    publish_and_search(2, &[10, 60]).await;
}
