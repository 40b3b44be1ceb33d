//! The closed development cycle over real gRPC and SQLite: a batch searched against the
//! shipped IL base policy by two real search workers; its critical picks become one training
//! round; a real trainer (`drfsearch_worker::trainer::run`) replays them with the DRF ego,
//! fine-tunes the base on the sample plus the demonstrations, publishes the child and completes
//! the round; the coordinator's re-validation batches run and the cycle table has the parent's
//! and the child's rows. And a trainer killed mid-round, on a coordinator whose clock is an hour
//! ahead (the leases are kept alive meanwhile all the same): the round is leased again after its
//! deadline, the second trainer completes it, and exactly one child exists. And a round in DAgger
//! mode: its child's manifest says so, and the same round trained twice gives the same weights.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use drfsearch_coordinator::clock::{Clock, SystemClock};
use drfsearch_coordinator::{Config, PolicyVersion};
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use drfsearch_sim::augment::BehaviourSet;
use drfsearch_tests::policies_with_manifests;
use drfsearch_worker::policy::TrainConfig;
use drfsearch_worker::policy::publish::read_checkpoint;
use drfsearch_worker::trainer::{TrainerConfig, TrainerSettings};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
use tonic::transport::Channel;

use super::distributed::{
    RunningCoordinator, config, loopback, request, start_worker, stop_workers, submit,
    wait_finished,
};

/// The base policy shipped for `drfsearch cycle`.
fn base_checkpoint() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/policies/il-small-synth101")
}

/// M: 2^3 = 8 combinations per window.
const AGENTS: u32 = 3;
/// Windows of the sample (at least 10 frames in: demonstrations keep 10 logged frames).
const STARTS: [u32; 3] = [10, 60, 110];

pub(super) fn cycle_config(round_lease: Duration) -> Config {
    Config {
        round_lease_duration: round_lease,
        ..config(8)
    }
}

/// Registers the shipped base with the coordinator's store; returns its version.
async fn register_base(c: &RunningCoordinator) -> String {
    let ck = read_checkpoint(&base_checkpoint()).expect("the shipped base checkpoint loads");
    c.coordinator()
        .store
        .register_policy(
            &PolicyVersion::parse(&ck.version).expect("version"),
            &ck.package.manifest_json,
            &ck.package.weights,
            &ck.package.sha256(),
            None,
            0,
        )
        .await
        .expect("register the base");
    ck.version
}

pub(super) fn trainer(
    c: &RunningCoordinator,
    work: &Path,
    iterations: u64,
) -> (CancellationToken, JoinHandle<()>) {
    let settings = TrainerSettings {
        data: vec![drfsearch_sim::testdata::require_lyft_sample()],
        behaviour: BehaviourSet::builtin()
            .get("assertive-when-followed")
            .expect("behaviour"),
        require_rule: false,
        // The searched windows are 20 steps: train on 6 + 10 of them.
        train: TrainConfig {
            unroll_steps: 6,
            horizon: 10,
            iterations,
            batch_size: 4,
            checkpoint_every: 0,
            augmented_fraction: 0.5,
            seed: 3,
            ..TrainConfig::default()
        },
        stride: 10,
    };
    let cfg = TrainerConfig {
        coordinator: format!("http://{}", c.addr),
        name: "test-trainer".into(),
        max_jobs: 64,
        work_dir: work.to_path_buf(),
        settings,
        rpc_timeout: Duration::from_secs(30),
        security: Default::default(),
    };
    let token = CancellationToken::new();
    let handle = tokio::spawn({
        let t = token.clone();
        async move {
            drfsearch_worker::trainer::run(cfg, t, |_| {})
                .await
                .expect("trainer run")
        }
    });
    (token, handle)
}

async fn rounds(client: &mut SearchServiceClient<Channel>) -> Vec<pb::TrainingRoundInfo> {
    client
        .list_training_rounds(pb::ListTrainingRoundsRequest::default())
        .await
        .expect("list rounds")
        .into_inner()
        .rounds
}

/// Polls until a round has `status` (or panics after `limit`).
async fn wait_round(
    client: &mut SearchServiceClient<Channel>,
    status: pb::RoundStatus,
    limit: Duration,
) -> pb::TrainingRoundInfo {
    let t0 = Instant::now();
    loop {
        let rs = rounds(client).await;
        if let Some(r) = rs.iter().find(|r| r.status() == status) {
            return r.clone();
        }
        assert!(
            t0.elapsed() < limit,
            "no round {status:?} after {limit:?}: {rs:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Searches the sample windows against the base with two workers; returns the batch id.
async fn search(c: &RunningCoordinator, base: &str, dir: &Path) -> String {
    let mut client = c.client().await;
    let workers: Vec<_> = (0..2)
        .map(|i| start_worker(c.addr, &format!("s{i}"), 1, dir))
        .collect();
    let batch = submit(&mut client, request(base, &STARTS, AGENTS, "cycle")).await;
    let b = wait_finished(&mut client, &batch, Duration::from_secs(120)).await;
    assert_eq!(
        b.batch.as_ref().map(|s| s.status()),
        Some(pb::BatchStatus::Succeeded)
    );
    stop_workers(workers).await;
    batch
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_batch_is_retrained_and_revalidated() {
    let dir = tempfile::tempdir().expect("tempdir");
    let c = RunningCoordinator::start(
        &dir.path().join("cycle.db"),
        cycle_config(Duration::from_secs(30)),
        loopback(),
    )
    .await;
    let base = register_base(&c).await;
    let mut client = c.client().await;
    search(&c, &base, dir.path()).await;
    assert_eq!(
        c.scalar("SELECT COUNT(*) FROM augmentation_jobs WHERE status = 'pending'")
            .await,
        STARTS.len() as i64,
        "one job per critical pick"
    );

    let (stop, t) = trainer(&c, &dir.path().join("trainer"), 12);
    let round = wait_round(&mut client, pb::RoundStatus::Done, Duration::from_secs(180)).await;
    assert_eq!(round.parent_version, base);
    assert_eq!(
        round.jobs,
        STARTS.len() as u32,
        "the batch's picks are one round"
    );
    assert_eq!(round.accepted + round.rejected, round.jobs);
    assert_eq!(round.generation, 1);
    let policies = policies_with_manifests(&mut client).await;
    let child = policies
        .iter()
        .find(|p| p.version == round.child_version)
        .expect("the child is registered");
    assert_eq!(
        child.parent_version, base,
        "the child's parent is the searched version"
    );
    assert_eq!(child.round_id, round.round_id);
    let manifest: serde_json::Value = serde_json::from_str(&child.manifest_json).expect("manifest");
    assert_eq!(
        manifest["round"],
        round.round_id.as_str(),
        "the manifest names the round"
    );
    // The batch named no fine-tuning mode: the round trains in DAgger mode, the default.
    assert_eq!(manifest["augmentation"]["mode"], "dagger", "{manifest}");
    assert_eq!(manifest["training"]["augmentation_mode"], "dagger");

    // Re-validation: critical and log-replay scenes of the child, log replay of the parent,
    // and the child's fresh search.
    assert_eq!(round.validation_batch_ids.len(), 2);
    assert!(!round.search_batch_id.is_empty());
    let workers: Vec<_> = (0..2)
        .map(|i| start_worker(c.addr, &format!("v{i}"), 1, dir.path()))
        .collect();
    for b in round
        .validation_batch_ids
        .iter()
        .chain(std::iter::once(&round.search_batch_id))
    {
        let done = wait_finished(&mut client, b, Duration::from_secs(120)).await;
        assert_eq!(
            done.batch.as_ref().map(|s| s.status()),
            Some(pb::BatchStatus::Succeeded),
            "{b}"
        );
    }
    stop_workers(workers).await;
    let table = client
        .get_cycle_table(pb::GetCycleTableRequest {
            policy_version: round.child_version.clone(),
        })
        .await
        .expect("cycle table")
        .into_inner();
    assert!(!table.incomplete);
    let rows: Vec<(String, String, u32)> = table
        .rows
        .iter()
        .map(|r| (r.scenario.clone(), r.policy.clone(), r.scenarios))
        .collect();
    let n = STARTS.len() as u32;
    assert_eq!(
        rows,
        [
            ("log-replay".to_string(), "parent".to_string(), n),
            ("log-replay".into(), "child".into(), n),
            ("critical".into(), "parent".into(), n),
            ("critical".into(), "child".into(), n),
        ]
    );
    assert_eq!(
        c.scalar("SELECT COUNT(*) FROM cycle_table").await,
        4,
        "the dashboard view has the same four rows"
    );
    assert_eq!(
        c.scalar("SELECT COUNT(*) FROM policy_lineage WHERE round_id IS NOT NULL")
            .await,
        1
    );
    // max_generations = 1: the child's search queues no further round.
    assert_eq!(
        c.scalar("SELECT COUNT(*) FROM augmentation_jobs WHERE status = 'pending'")
            .await,
        0
    );
    stop.cancel();
    t.await.expect("trainer task");
    c.stop().await;
}

/// On a fresh coordinator in `dir`: the sample windows searched against the base in a batch
/// asking for DAgger fine-tuning, its round trained by a real trainer; returns the child's
/// registry entry.
async fn dagger_child(dir: &Path) -> pb::PolicyInfo {
    let c = RunningCoordinator::start(
        &dir.join("cycle.db"),
        cycle_config(Duration::from_secs(30)),
        loopback(),
    )
    .await;
    let base = register_base(&c).await;
    let mut client = c.client().await;
    let workers: Vec<_> = (0..2)
        .map(|i| start_worker(c.addr, &format!("s{i}"), 1, dir))
        .collect();
    let mut req = request(&base, &STARTS, AGENTS, "dagger");
    req.cycle = Some(pb::CycleSettings {
        fine_tuning: Some(pb::FineTuning {
            mode: pb::FineTuningMode::Dagger.into(),
            critical_fraction: Some(0.5),
            ramp_iterations: Some(4),
        }),
        ..Default::default()
    });
    let batch = submit(&mut client, req).await;
    wait_finished(&mut client, &batch, Duration::from_secs(120)).await;
    stop_workers(workers).await;
    let (stop, t) = trainer(&c, &dir.join("trainer"), 8);
    let round = wait_round(&mut client, pb::RoundStatus::Done, Duration::from_secs(180)).await;
    assert_eq!(round.parent_version, base);
    stop.cancel();
    t.await.expect("trainer task");
    let child = policies_with_manifests(&mut client)
        .await
        .into_iter()
        .find(|p| p.version == round.child_version)
        .expect("the child is registered");
    c.stop().await;
    child
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_dagger_round_records_its_mode_and_trains_the_same_weights_twice() {
    let (a, b) = (
        tempfile::tempdir().expect("tempdir"),
        tempfile::tempdir().expect("tempdir"),
    );
    let first = dagger_child(a.path()).await;
    let manifest: serde_json::Value = serde_json::from_str(&first.manifest_json).expect("manifest");
    let aug = &manifest["augmentation"];
    assert_eq!(aug["mode"], "dagger", "{manifest}");
    assert_eq!(aug["fraction"], 0.5);
    assert_eq!(aug["ramp"], 4);
    assert_eq!(
        aug["critical"]["windows"],
        STARTS.len(),
        "every pick is a critical window"
    );
    assert_eq!(aug["behaviour"], "assertive-when-followed");
    assert_eq!(manifest["training"]["augmentation_mode"], "dagger");
    // The same round on another coordinator, another trainer and folder: the same weights.
    let second = dagger_child(b.path()).await;
    assert_eq!(first.version, second.version);
    assert_eq!(first.weights_sha256, second.weights_sha256);
}

/// The system clock an hour ahead: a coordinator on another host whose clock is off.
#[derive(Debug)]
struct AheadClock;

const SKEW_MS: i64 = 3_600_000;

impl Clock for AheadClock {
    fn now_ms(&self) -> i64 {
        SystemClock.now_ms() + SKEW_MS
    }
}

/// Also the keep-alive under clock skew: the coordinator's clock is an hour ahead of the
/// workers' and the trainer's, so a lease deadline read against their own clocks would seem an
/// hour away. Both roles keep their leases alive at the relative cadence the coordinator
/// gives: the search succeeds at one attempt per shard, and the round's lease is extended
/// over several lease periods without expiring.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_trainer_killed_mid_round_makes_exactly_one_child() {
    let dir = tempfile::tempdir().expect("tempdir");
    let round_lease = Duration::from_secs(2);
    let c = RunningCoordinator::start_with_clock(
        &dir.path().join("killed.db"),
        cycle_config(round_lease),
        loopback(),
        Arc::new(AheadClock),
    )
    .await;
    let base = register_base(&c).await;
    let mut client = c.client().await;
    search(&c, &base, dir.path()).await;
    assert_eq!(
        c.scalar("SELECT MAX(attempts) FROM shards").await,
        1,
        "a shard lease expired under clock skew"
    );

    // The first trainer would fine-tune for a very long time; it dies mid-round, without
    // handing the round back (its task is aborted, as a crash would).
    let (_stop, first) = trainer(&c, &dir.path().join("t1"), 1_000_000);
    let leased = wait_round(
        &mut client,
        pb::RoundStatus::Leased,
        Duration::from_secs(60),
    )
    .await;
    assert_eq!(leased.attempts, 1);
    // Mid-round: the trainer keeps its lease past three lease periods from its first
    // deadline (it is training, not starting, and its keep-alive ignores the skew), then dies.
    let deadline = "SELECT COALESCE(MAX(lease_deadline_ms), 0) FROM training_rounds
                    WHERE status = 'leased' AND attempts = 1";
    let first_deadline = c.scalar(deadline).await;
    assert!(first_deadline > 0, "the round is not leased");
    let kept_until = first_deadline + 3 * round_lease.as_millis() as i64;
    let t0 = Instant::now();
    loop {
        let d = c.scalar(deadline).await;
        assert!(
            d > 0,
            "the round's lease expired under clock skew: {:?}",
            rounds(&mut client).await
        );
        if d >= kept_until {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the lease was not kept for three lease periods"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    first.abort();
    let _ = first.await;

    let (stop, second) = trainer(&c, &dir.path().join("t2"), 8);
    let done = wait_round(&mut client, pb::RoundStatus::Done, Duration::from_secs(180)).await;
    assert_eq!(done.round_id, leased.round_id, "the same round");
    assert_eq!(done.attempts, 2, "leased again after its deadline");
    assert_eq!(
        c.scalar("SELECT COUNT(*) FROM policies WHERE round_id IS NOT NULL")
            .await,
        1,
        "exactly one child version"
    );
    stop.cancel();
    second.await.expect("trainer task");
    c.stop().await;
}

/// A round's hand-back that the coordinator could not hear (it was down when the trainer
/// stopped) is delivered once the coordinator is back: the round goes back to pending, no
/// failed attempt counted, long before its lease would have expired. A report tried once and
/// dropped would leave the round leased to a trainer that is gone until the deadline, then
/// spend an attempt on it.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_round_handed_back_during_an_outage_is_delivered_when_the_coordinator_is_back() {
    let dir = tempfile::tempdir().expect("tempdir");
    let db = dir.path().join("outage.db");
    // A lease far longer than the test: the round cannot come back by expiring.
    let round_lease = Duration::from_secs(120);
    let c = RunningCoordinator::start(&db, cycle_config(round_lease), loopback()).await;
    let addr = c.addr;
    let base = register_base(&c).await;
    let mut client = c.client().await;
    search(&c, &base, dir.path()).await;
    let (stop, t) = trainer(&c, &dir.path().join("t"), 1_000_000);
    let leased = wait_round(
        &mut client,
        pb::RoundStatus::Leased,
        Duration::from_secs(60),
    )
    .await;
    drop(client);
    c.stop().await;
    // The trainer stops while the coordinator is away: its hand-back cannot be heard.
    stop.cancel();
    let t0 = Instant::now();
    while !t.is_finished() && t0.elapsed() < Duration::from_secs(2) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let c = RunningCoordinator::start(&db, cycle_config(round_lease), addr).await;
    let restarted = Instant::now();
    let back = "SELECT COUNT(*) FROM training_rounds
                WHERE status = 'pending' AND handed_back = 1 AND attempts = 1";
    while c.scalar(back).await < 1 {
        assert!(
            restarted.elapsed() < Duration::from_secs(30),
            "the hand-back was lost in the outage: the round waits out its {round_lease:?} \
             lease (trainer finished: {})",
            t.is_finished()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    tokio::time::timeout(Duration::from_secs(10), t)
        .await
        .expect("the trainer stops once its hand-back is delivered")
        .expect("trainer task");
    let mut client = c.client().await;
    let r = rounds(&mut client).await;
    let round = r
        .iter()
        .find(|r| r.round_id == leased.round_id)
        .expect("the round");
    assert_eq!(round.status(), pb::RoundStatus::Pending, "{round:?}");
    c.stop().await;
}
