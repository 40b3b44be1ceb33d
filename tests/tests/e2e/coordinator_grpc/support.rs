//! Shared test harness: a coordinator on a pre-bound loopback listener with a temp-file
//! database, tonic clients, inline scenes and fake shard results.

use std::path::Path;
use std::sync::Arc;

use drfsearch_coordinator::clock::SharedClock;
use drfsearch_coordinator::{Config, Coordinator, PolicyVersion, serve};
use drfsearch_proto::client::{Channel, without_token};
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use prost::Message;
use sha2::{Digest, Sha256};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

pub const POLICY: &str = "il-v1";
pub const WEIGHTS: &[u8] = b"fake safetensors weights for tests";

pub struct Harness {
    pub coordinator: Arc<Coordinator>,
    pub search: SearchServiceClient<Channel>,
    pub work: WorkServiceClient<Channel>,
    pub channel: Channel,
    pub addr: std::net::SocketAddr,
    pub shutdown: CancellationToken,
    pub server: JoinHandle<()>,
}

pub fn test_config() -> Config {
    Config {
        max_agents: 6,
        default_agents: 3,
        shard_size: Some(2),
        max_attempts: 2,
        ..Config::default()
    }
}

/// A coordinator served on a loopback port, without clients (for servers whose clients need
/// tokens or TLS: `security`).
pub struct Server {
    pub coordinator: Arc<Coordinator>,
    pub addr: std::net::SocketAddr,
    pub shutdown: CancellationToken,
    pub server: JoinHandle<()>,
}

impl Server {
    pub async fn stop(self) {
        self.shutdown.cancel();
        self.server.await.expect("server task");
        self.coordinator.store.close().await;
    }
}

/// Opens the coordinator (with the test policy registered) and serves it with `options`.
pub async fn start_server(
    db: &Path,
    cfg: Config,
    clock: Option<SharedClock>,
    options: drfsearch_coordinator::ServeOptions,
) -> Server {
    let coordinator = open(db, cfg, clock).await;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    let shutdown = CancellationToken::new();
    let server = tokio::spawn({
        let c = coordinator.clone();
        let s = shutdown.clone();
        async move {
            drfsearch_coordinator::serve_with(listener, c, options, s)
                .await
                .expect("serve");
        }
    });
    Server {
        coordinator,
        addr,
        shutdown,
        server,
    }
}

/// Opens the coordinator at `db` and registers the test policy when missing.
pub async fn open(db: &Path, cfg: Config, clock: Option<SharedClock>) -> Arc<Coordinator> {
    let coordinator = match clock {
        Some(c) => Coordinator::open_with_clock(db, cfg, c).await,
        None => Coordinator::open(db, cfg).await,
    }
    .expect("open coordinator");
    let version = PolicyVersion::parse(POLICY).expect("version");
    if coordinator
        .store
        .policies()
        .await
        .expect("policies")
        .is_empty()
    {
        coordinator
            .store
            .register_policy(
                &version,
                r#"{"kind":"test"}"#,
                WEIGHTS,
                &hex::encode(Sha256::digest(WEIGHTS)),
                None,
                coordinator.now(),
            )
            .await
            .expect("register policy");
    }
    coordinator
}

pub async fn start(db: &Path, cfg: Config, clock: Option<SharedClock>) -> Harness {
    let coordinator = open(db, cfg, clock).await;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    let shutdown = CancellationToken::new();
    let server = tokio::spawn({
        let c = coordinator.clone();
        let s = shutdown.clone();
        async move {
            serve(listener, c, s).await.expect("serve");
        }
    });
    let channel = connect(addr).await;
    Harness {
        coordinator,
        search: SearchServiceClient::new(channel.clone()).max_decoding_message_size(64 << 20),
        work: WorkServiceClient::new(channel.clone()).max_decoding_message_size(64 << 20),
        channel,
        addr,
        shutdown,
        server,
    }
}

/// A connection of its own to the server at `addr`, through the clients' own channel type,
/// without a token (the harness's server has none).
pub async fn connect(addr: std::net::SocketAddr) -> Channel {
    without_token(
        tonic::transport::Channel::from_shared(format!("http://{addr}"))
            .expect("uri")
            .connect()
            .await
            .expect("connect"),
    )
}

impl Harness {
    pub async fn stop(self) {
        self.shutdown.cancel();
        self.server.await.expect("server task");
        self.coordinator.store.close().await;
    }

    pub async fn register(&mut self) -> Worker {
        Worker::of(
            self.work
                .register_worker(pb::RegisterWorkerRequest {
                    protocol_version: drfsearch_proto::PROTOCOL_VERSION,
                    role: pb::WorkerRole::Search as i32,
                    capacity: 4,
                    name: "test".into(),
                })
                .await
                .expect("register")
                .into_inner(),
        )
    }

    pub async fn count(&self, table: &str) -> i64 {
        sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT COUNT(*) FROM {table}")))
            .fetch_one(self.coordinator.store.pool())
            .await
            .expect("count")
    }
}

/// A registered worker: its id and the secret every call naming it carries.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Worker {
    pub id: String,
    pub secret: String,
}

impl Worker {
    pub fn of(r: pb::RegisterWorkerResponse) -> Worker {
        Worker {
            id: r.worker_id,
            secret: r.worker_secret,
        }
    }
}

/// A straight road: the ego at 10 m/s along +x and `cars` cars ahead at 10 m spacing.
pub fn inline_scene(cars: usize, frames: usize, steps: u32) -> pb::SceneInput {
    let frames = (0..frames)
        .map(|i| {
            let x0 = i as f64;
            pb::LoggedFrame {
                frame_index: i as u64,
                timestamp_ns: i as i64 * 100_000_000,
                ego: Some(pb::Pose2 {
                    x: x0,
                    y: 0.0,
                    yaw: 0.0,
                }),
                ego_speed: 10.0,
                agents: (0..cars)
                    .map(|k| pb::AgentState {
                        track_id: 100 + k as u64,
                        x: x0 + 10.0 * (k + 1) as f64,
                        y: 3.5 * (k % 2) as f64,
                        yaw: 0.0,
                        speed: 10.0,
                        length: 4.5,
                        width: 1.8,
                        class: pb::AgentClass::Car as i32,
                        p_car: 0.9,
                    })
                    .collect(),
            }
        })
        .collect();
    pb::SceneInput {
        source: Some(pb::scene_input::Source::Inline(pb::Scenario {
            scene_index: 0,
            origin: 0,
            steps,
            frames,
        })),
        ..Default::default()
    }
}

/// A batch of `scenes` inline scenes with M = `agents` and 10 steps.
pub fn request(scenes: usize, agents: u32, key: &str) -> pb::SubmitBatchRequest {
    pb::SubmitBatchRequest {
        scenes: (0..scenes)
            .map(|_| inline_scene(agents as usize + 1, 14, 10))
            .collect(),
        settings: Some(pb::SearchSettings {
            agents,
            steps: 10,
            ..Default::default()
        }),
        policy_version: POLICY.into(),
        idempotency_key: key.into(),
        label: "test".into(),
        cycle: None,
    }
}

/// The cost a fake worker reports for combination `j`: 100 - j mod 5, so the minimum (96)
/// is reached first at index 4 and again at 9, 14, ...: ties go to the lowest index.
pub fn fake_cost(j: u64) -> f64 {
    100.0 - (j % 5) as f64
}

/// The window a lease carries, decoded (`None`: the worker said it holds it).
pub fn lease_window(lease: &pb::ShardLease) -> Option<pb::Scenario> {
    lease
        .scenario
        .clone()
        .map(|w| pb::Scenario::decode(w).expect("the lease's window decodes"))
}

/// Fake results for a lease: every index of its range.
pub fn fake_results(lease: &pb::ShardLease) -> pb::ShardResults {
    // A lease without its window (the worker holds it) is of a test batch: 10 steps.
    let steps = lease_window(lease).map_or(10, |w| w.steps);
    pb::ShardResults {
        results: (lease.combination_start..lease.combination_end)
            .map(|j| pb::CombinationResult {
                index: j,
                terms: Some(pb::CostTerms {
                    distance: fake_cost(j),
                    accidents: 0,
                }),
                cost: fake_cost(j),
                metrics: Some(pb::Metrics {
                    steps,
                    collisions: if j % 2 == 1 {
                        vec![pb::CollisionEvent {
                            kind: pb::CollisionKind::Rear as i32,
                            frame: 3,
                            track_id: 100,
                        }]
                    } else {
                        vec![]
                    },
                    failures: if j % 2 == 1 {
                        vec![pb::Failure {
                            validator: pb::Validator::CollisionRear as i32,
                            frame: 3,
                        }]
                    } else {
                        vec![]
                    },
                    displacement_error: vec![0.5; steps as usize + 1],
                    driven_distance: 10.0,
                    driven_distance_before_intervention: 10.0,
                    ..Default::default()
                }),
            })
            .collect(),
        ..Default::default()
    }
}

pub async fn complete(
    work: &mut WorkServiceClient<Channel>,
    worker: &Worker,
    lease: &pb::ShardLease,
) -> pb::CompleteShardResponse {
    work.complete_shard(pb::CompleteShardRequest {
        worker_id: worker.id.clone(),
        worker_secret: worker.secret.clone(),
        shard_id: lease.shard_id.clone(),
        attempt: lease.attempt,
        outcome: Some(pb::complete_shard_request::Outcome::Results(fake_results(
            lease,
        ))),
    })
    .await
    .expect("complete shard")
    .into_inner()
}

pub async fn poll(
    work: &mut WorkServiceClient<Channel>,
    worker: &Worker,
    slots: u32,
) -> Vec<pb::ShardLease> {
    work.poll_work(pb::PollWorkRequest {
        worker_id: worker.id.clone(),
        worker_secret: worker.secret.clone(),
        free_slots: slots,
        active_shard_ids: vec![],
        ..Default::default()
    })
    .await
    .expect("poll")
    .into_inner()
    .leases
}
