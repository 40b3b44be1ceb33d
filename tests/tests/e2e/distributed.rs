//! The distributed search end to end: a real coordinator (gRPC on loopback, SQLite file) and
//! real search workers (`drfsearch_worker::service::run`), no mocks.
//!
//! - a batch searched by three workers equals `search::exhaustive` in process, combination by
//!   combination and in its critical picks;
//! - a worker killed mid-batch (its task aborted, no goodbye) loses nothing: its shards are
//!   re-leased after their short leases expire and every combination has exactly one row;
//! - a coordinator stopped and restarted mid-batch on the same database file resumes the batch,
//!   with nothing lost or duplicated.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use drfsearch_coordinator::clock::{SharedClock, SystemClock};
use drfsearch_coordinator::{Config, Coordinator, PolicyVersion, serve};
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use drfsearch_sim::rollout::{EgoPolicy, ScriptedEgo};
use drfsearch_sim::search::{
    CombinationResult, SearchConfig, SearchOutcome, SelectionConfig, exhaustive,
    exhaustive_profiled,
};
use drfsearch_tests::sample_scenario;
use drfsearch_worker::service::{PolicyPackage, WorkerConfig};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
use tonic::transport::Channel;

/// The scripted version every test searches against.
const POLICY: &str = "replay";
/// Simulated steps per window.
const STEPS: usize = 20;

/// A coordinator serving on loopback.
pub(super) struct RunningCoordinator {
    coordinator: Arc<Coordinator>,
    pub(super) addr: SocketAddr,
    shutdown: CancellationToken,
    server: JoinHandle<()>,
}

impl RunningCoordinator {
    /// Opens (creating and migrating) `db` and serves on `addr` (port 0: any free port).
    pub(super) async fn start(db: &Path, cfg: Config, addr: SocketAddr) -> Self {
        Self::start_with_clock(db, cfg, addr, Arc::new(SystemClock)).await
    }

    /// As [`RunningCoordinator::start`], on `clock` (one skewed from the workers', say).
    pub(super) async fn start_with_clock(
        db: &Path,
        cfg: Config,
        addr: SocketAddr,
        clock: SharedClock,
    ) -> Self {
        let coordinator = Coordinator::open_with_clock(db, cfg, clock)
            .await
            .expect("open coordinator");
        let version = PolicyVersion::parse(POLICY).expect("version");
        let known = coordinator.store.policies().await.expect("policies");
        if !known.iter().any(|p| p.version == version) {
            let pkg = PolicyPackage::scripted("replay");
            coordinator
                .store
                .register_policy(
                    &version,
                    &pkg.manifest_json,
                    &pkg.weights,
                    &pkg.sha256(),
                    None,
                    coordinator.now(),
                )
                .await
                .expect("register the scripted policy");
        }
        let listener = tokio::net::TcpListener::bind(addr).await.expect("bind");
        let addr = listener.local_addr().expect("addr");
        let shutdown = CancellationToken::new();
        let server = tokio::spawn({
            let c = coordinator.clone();
            let s = shutdown.clone();
            async move { serve(listener, c, s).await.expect("serve") }
        });
        Self {
            coordinator,
            addr,
            shutdown,
            server,
        }
    }

    /// Graceful stop: in-flight requests finish, the database is closed.
    pub(super) async fn stop(self) {
        self.shutdown.cancel();
        self.server.await.expect("server task");
        self.coordinator.store.close().await;
    }

    pub(super) fn coordinator(&self) -> &Arc<Coordinator> {
        &self.coordinator
    }

    pub(super) async fn client(&self) -> SearchServiceClient<Channel> {
        let ch = Channel::from_shared(format!("http://{}", self.addr))
            .expect("uri")
            .connect()
            .await
            .expect("connect");
        SearchServiceClient::new(ch).max_decoding_message_size(64 << 20)
    }

    pub(super) async fn scalar(&self, sql: &'static str) -> i64 {
        sqlx::query_scalar(sql)
            .fetch_one(self.coordinator.store.pool())
            .await
            .expect(sql)
    }
}

/// Short leases and a fast reaper so a dead worker's shards come back within a second.
pub(super) fn config(shard_size: u64) -> Config {
    Config {
        max_agents: 8,
        default_agents: 4,
        shard_size: Some(shard_size),
        lease_duration: Duration::from_millis(1500),
        reaper_interval: Duration::from_millis(100),
        idle_poll_interval: Duration::from_millis(50),
        watch_interval: Duration::from_millis(100),
        max_attempts: 5,
        dataset_roots: vec![dataset()],
        ..Config::default()
    }
}

/// A worker task (`drfsearch_worker::service::run`) with its own policy cache.
pub(super) fn start_worker(
    addr: SocketAddr,
    name: &str,
    capacity: u32,
    cache: &Path,
) -> (CancellationToken, JoinHandle<()>) {
    start_worker_with(addr, name, capacity, cache, |_| {})
}

/// [`start_worker`] with the test's own changes to the configuration.
pub(super) fn start_worker_with(
    addr: SocketAddr,
    name: &str,
    capacity: u32,
    cache: &Path,
    change: impl FnOnce(&mut WorkerConfig),
) -> (CancellationToken, JoinHandle<()>) {
    let mut cfg = WorkerConfig {
        coordinator: format!("http://{addr}"),
        name: name.to_string(),
        capacity,
        poll_interval: Duration::from_millis(200),
        max_poll_wait: Duration::from_millis(50),
        policy_cache_dir: cache.join(name),
        drain_timeout: Duration::from_secs(5),
        rpc_timeout: Duration::from_secs(5),
        ..WorkerConfig::default()
    };
    change(&mut cfg);
    let token = CancellationToken::new();
    let handle = tokio::spawn({
        let t = token.clone();
        async move {
            drfsearch_worker::service::run(cfg, t)
                .await
                .expect("worker run")
        }
    });
    (token, handle)
}

fn dataset() -> PathBuf {
    drfsearch_sim::testdata::require_lyft_sample()
}

/// A batch of windows of the real sample starting at `starts`, with M = `agents`, searched
/// against the registered version `policy`.
pub(super) fn request(
    policy: &str,
    starts: &[u32],
    agents: u32,
    key: &str,
) -> pb::SubmitBatchRequest {
    pb::SubmitBatchRequest {
        scenes: starts
            .iter()
            .map(|s| pb::SceneInput {
                source: Some(pb::scene_input::Source::Dataset(pb::DatasetSceneRef {
                    dataset_path: dataset().to_string_lossy().into_owned(),
                    scene_index: 0,
                    start_frame: *s,
                })),
                ..Default::default()
            })
            .collect(),
        settings: Some(pb::SearchSettings {
            agents,
            steps: STEPS as u32,
            ..Default::default()
        }),
        policy_version: policy.into(),
        idempotency_key: key.into(),
        label: "distributed e2e".into(),
        cycle: None,
    }
}

/// The in-process search of `ego` with the settings the coordinator resolves for `request`.
fn in_process(start: u32, agents: usize, ego: &dyn EgoPolicy) -> SearchOutcome {
    let cfg = search_config(agents);
    exhaustive(&sample_scenario(start as usize, STEPS), ego, &cfg, 1).expect("in-process search")
}

/// The settings the coordinator resolves for [`request`] with M = `agents`.
fn search_config(agents: usize) -> SearchConfig {
    SearchConfig {
        selection: SelectionConfig {
            agents,
            max_agents: 8,
            ..SelectionConfig::default()
        },
        ..SearchConfig::default()
    }
}

/// Polls GetBatch until the batch ends (or panics after `limit`).
pub(super) async fn wait_finished(
    c: &mut SearchServiceClient<Channel>,
    batch: &str,
    limit: Duration,
) -> pb::GetBatchResponse {
    let t0 = Instant::now();
    loop {
        let b = c
            .get_batch(pb::GetBatchRequest {
                batch_id: batch.into(),
            })
            .await
            .expect("get batch")
            .into_inner();
        let status = b.batch.as_ref().map(|s| s.status()).unwrap_or_default();
        if matches!(
            status,
            pb::BatchStatus::Succeeded | pb::BatchStatus::Failed | pb::BatchStatus::Cancelled
        ) {
            return b;
        }
        assert!(
            t0.elapsed() < limit,
            "batch {batch} still {status:?} after {limit:?}: {:?}",
            b.batch
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Asserts that every scene of the finished batch equals the in-process search of its window
/// with `ego`: the same agents, every combination's result bit for bit, the same critical pick.
pub(super) async fn assert_matches_in_process(
    c: &mut SearchServiceClient<Channel>,
    b: &pb::GetBatchResponse,
    starts: &[u32],
    agents: usize,
    ego: &dyn EgoPolicy,
) {
    assert_eq!(
        b.batch.as_ref().map(|s| s.status()),
        Some(pb::BatchStatus::Succeeded),
        "{:?}",
        b.batch
    );
    assert_eq!(b.scenes.len(), starts.len());
    for (scene, start) in b.scenes.iter().zip(starts) {
        let expected = in_process(*start, agents, ego);
        let tracks: Vec<u64> = expected.agents.iter().map(|t| t.0).collect();
        assert_eq!(scene.agent_track_ids, tracks, "start {start}: agents");
        let results = scene_results(c, &scene.scene_id).await;
        let got: Vec<_> = results
            .iter()
            .enumerate()
            .map(|(i, x)| {
                CombinationResult::try_from(x).unwrap_or_else(|v| panic!("results[{i}]: {v}"))
            })
            .collect();
        assert_eq!(got.len(), expected.results.len(), "start {start}");
        for (g, e) in got.iter().zip(&expected.results) {
            assert_eq!(g, e, "start {start}, combination {}", e.index);
            assert_eq!(g.cost.to_bits(), e.cost.to_bits());
        }
        let critical = scene.critical.as_ref().expect("critical pick");
        assert_eq!(critical.index, expected.critical, "start {start}: critical");
        assert_eq!(
            critical.cost.to_bits(),
            expected.critical_result().cost.to_bits()
        );
    }
}

pub(super) async fn submit(
    c: &mut SearchServiceClient<Channel>,
    req: pb::SubmitBatchRequest,
) -> String {
    c.submit_batch(req)
        .await
        .expect("submit")
        .into_inner()
        .batch_id
}

/// Every combination of the batch has exactly one row, and none is missing.
pub(super) async fn assert_one_row_per_combination(c: &RunningCoordinator, total: i64) {
    let rows = c.scalar("SELECT COUNT(*) FROM combination_results").await;
    let distinct = c
        .scalar(
            "SELECT COUNT(*) FROM (SELECT DISTINCT scene_id, combination FROM combination_results)",
        )
        .await;
    assert_eq!((rows, distinct), (total, total));
    let not_done = c
        .scalar("SELECT COUNT(*) FROM shards WHERE status <> 'done'")
        .await;
    assert_eq!(not_done, 0, "every shard is done");
}

/// Every result of a scene, in combination order, with its series.
pub(super) async fn scene_results(
    c: &mut SearchServiceClient<Channel>,
    scene: &str,
) -> Vec<pb::CombinationResult> {
    let r = c
        .get_scene_results(pb::GetSceneResultsRequest {
            scene_id: scene.into(),
            start_index: 0,
            limit: 4096,
            omit_series: false,
        })
        .await
        .expect("scene results")
        .into_inner();
    assert_eq!(r.next_start_index, None);
    r.results
}

/// Stops workers gracefully (their drain finds nothing in flight) and waits for each to return.
pub(super) async fn stop_workers(workers: Vec<(CancellationToken, JoinHandle<()>)>) {
    for (t, h) in workers {
        t.cancel();
        tokio::time::timeout(Duration::from_secs(5), h)
            .await
            .expect("worker stops")
            .expect("worker task");
    }
}

pub(super) fn loopback() -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], 0))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_workers_match_the_in_process_search() {
    let dir = tempfile::tempdir().expect("tempdir");
    let c = RunningCoordinator::start(&dir.path().join("r.db"), config(4), loopback()).await;
    let workers: Vec<_> = (0..3)
        .map(|i| start_worker(c.addr, &format!("w{i}"), 2, dir.path()))
        .collect();
    let mut client = c.client().await;
    let starts = [10, 60, 110];
    let batch = submit(&mut client, request(POLICY, &starts, 4, "three-workers")).await;
    let b = wait_finished(&mut client, &batch, Duration::from_secs(60)).await;
    assert_matches_in_process(&mut client, &b, &starts, 4, &ScriptedEgo::Replay).await;
    assert_one_row_per_combination(&c, 3 * 16).await;
    let shards = c
        .scalar("SELECT COUNT(DISTINCT shard_id) FROM combination_results")
        .await;
    assert_eq!(shards, 12, "16 combinations / 4 per shard x 3 scenes");
    stop_workers(workers).await;
    c.stop().await;
}

/// The worlds the in-process search of the replayed ego steps over `starts`, one thread.
fn in_process_worlds(starts: &[u32], agents: usize) -> u64 {
    let cfg = search_config(agents);
    starts
        .iter()
        .map(|&start| {
            let scenario = sample_scenario(start as usize, STEPS);
            let (_, profile) = exhaustive_profiled(&scenario, &ScriptedEgo::Replay, &cfg, 1)
                .expect("in-process search");
            profile.unroll.worlds_stepped
        })
        .sum()
}

/// With the coordinator's default sizing a scene is one lease, so its combinations share
/// worlds exactly as in the in-process search: the batch's progress reports the same worlds
/// and combination steps as `exhaustive` on one thread, and the results are its bits. Cut into
/// shards, the same batch steps more worlds for the same results.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn whole_scene_leases_step_the_worlds_of_the_in_process_search() {
    let starts = [10, 60, 110];
    let agents = 6;
    let worlds = in_process_worlds(&starts, agents);
    let total = (starts.len() << agents) as u64;
    let mut stepped = Vec::new();
    for shard_size in [None, Some(8)] {
        let dir = tempfile::tempdir().expect("tempdir");
        let cfg = Config {
            shard_size,
            ..config(1)
        };
        let c = RunningCoordinator::start(&dir.path().join("w.db"), cfg, loopback()).await;
        let workers: Vec<_> = (0..2)
            .map(|i| start_worker(c.addr, &format!("w{i}"), 1, dir.path()))
            .collect();
        let mut client = c.client().await;
        let key = format!("worlds-{shard_size:?}");
        let batch = submit(&mut client, request(POLICY, &starts, agents as u32, &key)).await;
        let b = wait_finished(&mut client, &batch, Duration::from_secs(60)).await;
        assert_matches_in_process(&mut client, &b, &starts, agents, &ScriptedEgo::Replay).await;
        let progress = b.batch.as_ref().and_then(|s| s.progress).expect("progress");
        assert_eq!(progress.combination_steps, total * STEPS as u64);
        assert!(progress.policy_calls > 0);
        stepped.push((progress.total_shards, progress.worlds_stepped));
        stop_workers(workers).await;
        c.stop().await;
    }
    assert_eq!(
        stepped[0],
        (3, worlds),
        "a scene per lease: the in-process worlds"
    );
    assert_eq!(stepped[1].0, 3 * 64 / 8);
    assert!(
        stepped[1].1 > worlds,
        "8-combination shards step more worlds ({} vs {worlds})",
        stepped[1].1
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_worker_loses_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let c = RunningCoordinator::start(&dir.path().join("r.db"), config(8), loopback()).await;
    let mut client = c.client().await;
    let starts = [10, 80];
    let batch = submit(&mut client, request(POLICY, &starts, 5, "killed-worker")).await;
    // The victim starts alone and is killed as soon as it holds leases.
    let (_token, victim) = start_worker(c.addr, "victim", 2, dir.path());
    let t0 = Instant::now();
    loop {
        let held = c
            .scalar(
                "SELECT COUNT(*) FROM shards s JOIN workers w ON w.id = s.lease_owner
                 WHERE w.name = 'victim' AND s.status = 'leased'",
            )
            .await;
        if held > 0 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "victim never leased"
        );
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    victim.abort();
    let _ = victim.await;
    let orphans: Vec<i64> = sqlx::query_scalar(
        "SELECT s.id FROM shards s JOIN workers w ON w.id = s.lease_owner
         WHERE w.name = 'victim' AND s.status = 'leased'",
    )
    .fetch_all(c.coordinator.store.pool())
    .await
    .expect("orphans");
    assert!(!orphans.is_empty(), "the victim died holding leases");
    let survivors: Vec<_> = (0..2)
        .map(|i| start_worker(c.addr, &format!("survivor{i}"), 2, dir.path()))
        .collect();
    let b = wait_finished(&mut client, &batch, Duration::from_secs(60)).await;
    assert_matches_in_process(&mut client, &b, &starts, 5, &ScriptedEgo::Replay).await;
    assert_one_row_per_combination(&c, 2 * 32).await;
    for id in &orphans {
        let attempts: i64 = sqlx::query_scalar("SELECT attempts FROM shards WHERE id = ?")
            .bind(id)
            .fetch_one(c.coordinator.store.pool())
            .await
            .expect("attempts");
        assert!(
            attempts >= 2,
            "shard {id} was re-leased ({attempts} attempts)"
        );
    }
    for (t, h) in survivors {
        t.cancel();
        let _ = tokio::time::timeout(Duration::from_secs(5), h).await;
    }
    c.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_coordinator_resumes_the_batch() {
    let dir = tempfile::tempdir().expect("tempdir");
    let db = dir.path().join("r.db");
    let c = RunningCoordinator::start(&db, config(4), loopback()).await;
    let addr = c.addr;
    let workers: Vec<_> = (0..3)
        .map(|i| start_worker(addr, &format!("w{i}"), 1, dir.path()))
        .collect();
    let mut client = c.client().await;
    let starts = [10, 60, 110];
    let batch = submit(&mut client, request(POLICY, &starts, 5, "restart")).await;
    // Stop once some but not all results are stored.
    let t0 = Instant::now();
    loop {
        let done = c.scalar("SELECT COUNT(*) FROM combination_results").await;
        if done > 0 {
            assert!(done < 96, "the batch finished before the restart");
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "no progress");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    drop(client);
    c.stop().await;
    // Down for a moment: workers keep retrying their polls and reports.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let c = RunningCoordinator::start(&db, config(4), addr).await;
    let mut client = c.client().await;
    let b = wait_finished(&mut client, &batch, Duration::from_secs(60)).await;
    assert_matches_in_process(&mut client, &b, &starts, 5, &ScriptedEgo::Replay).await;
    assert_one_row_per_combination(&c, 3 * 32).await;
    let batches = c.scalar("SELECT COUNT(*) FROM batches").await;
    assert_eq!(batches, 1);
    for (t, h) in workers {
        t.cancel();
        let _ = tokio::time::timeout(Duration::from_secs(5), h).await;
    }
    c.stop().await;
}

/// A scene per lease (the default sizing) makes leases long: a coordinator restarted while
/// workers hold whole scenes still ends with every combination stored once, the in-process
/// bits, and the in-process worlds (each scene's one lease counted once).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_with_whole_scene_leases_in_flight_loses_and_duplicates_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let db = dir.path().join("long.db");
    let cfg = || Config {
        shard_size: None,
        ..config(1)
    };
    let c = RunningCoordinator::start(&db, cfg(), loopback()).await;
    let addr = c.addr;
    let workers: Vec<_> = (0..2)
        .map(|i| start_worker(addr, &format!("w{i}"), 1, dir.path()))
        .collect();
    let mut client = c.client().await;
    let starts = [10, 60, 110];
    let agents = 6;
    let batch = submit(
        &mut client,
        request(POLICY, &starts, agents, "long-restart"),
    )
    .await;
    let t0 = Instant::now();
    while c
        .scalar("SELECT COUNT(*) FROM shards WHERE status = 'leased'")
        .await
        == 0
    {
        assert!(t0.elapsed() < Duration::from_secs(20), "nothing leased");
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    drop(client);
    c.stop().await;
    let (shards, in_flight) = {
        let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", db.display()))
            .await
            .expect("db");
        let count = |sql: &'static str| {
            let pool = pool.clone();
            async move {
                sqlx::query_scalar::<_, i64>(sql)
                    .fetch_one(&pool)
                    .await
                    .expect(sql)
            }
        };
        let out = (
            count("SELECT COUNT(*) FROM shards").await,
            count("SELECT COUNT(*) FROM shards WHERE status = 'leased'").await,
        );
        pool.close().await;
        out
    };
    assert_eq!(shards, starts.len() as i64, "a scene per shard");
    assert!(in_flight > 0, "the restart found no lease in flight");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let c = RunningCoordinator::start(&db, cfg(), addr).await;
    let mut client = c.client().await;
    let b = wait_finished(&mut client, &batch, Duration::from_secs(60)).await;
    assert_matches_in_process(
        &mut client,
        &b,
        &starts,
        agents as usize,
        &ScriptedEgo::Replay,
    )
    .await;
    assert_one_row_per_combination(&c, (starts.len() << agents) as i64).await;
    let progress = b.batch.and_then(|s| s.progress).expect("progress");
    assert_eq!(
        progress.worlds_stepped,
        in_process_worlds(&starts, agents as usize)
    );
    for (t, h) in workers {
        t.cancel();
        let _ = tokio::time::timeout(Duration::from_secs(5), h).await;
    }
    c.stop().await;
}
