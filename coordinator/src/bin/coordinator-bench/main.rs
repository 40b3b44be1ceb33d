//! Coordinator overhead benchmark: a real server on loopback with a temp-file SQLite database
//! and N fake workers that return precomputed results instantly. Reports the sustained rate of
//! combination results persisted per second and the PollWork latency percentiles.
//!
//! `coordinator-bench [scenes=16] [agents=10] [shard_size=256] [workers=8] [watchers=0]
//! [submitters=0] [keep_series=0]`
//!
//! `coordinator-bench fleet ...` is the fleet-sized load check instead: hundreds of simulated
//! workers with realistic compute delays, some slow, some dying ([`fleet`]).
//!
//! The fake workers send what a worker sends: each shard's results as `ShardColumns`, with the
//! per-frame series of every combination, or of the `keep_series` most critical of each shard
//! when it is set (the batch's `keep_series`; 0: all).
//!
//! The load check: `watchers` WatchBatch streams follow the batch from its submit to its end
//! and `submitters` clients each submit [`BATCHES_PER_SUBMITTER`] small batches while it runs
//! (the fake workers search those too). Reported beside the figures above: the CPU time of the
//! coordinator's threads (its runtime and SQLite's) from `/proc/self/task`, and the events the
//! streams received.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use drfsearch_coordinator::store::policies::sha256_hex;
use drfsearch_coordinator::{Config, Coordinator, PolicyVersion, serve};
use drfsearch_proto::convert::columns::{SeriesKept, pb_to_columns};
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use tokio_util::sync::CancellationToken;
use tonic::transport::Channel;

mod fleet;

type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// Batches each submitter of the load check submits (one scene each, M = 4).
const BATCHES_PER_SUBMITTER: usize = 5;

fn arg(i: usize, default: u64) -> u64 {
    std::env::args()
        .nth(i)
        .and_then(|a| a.parse().ok())
        .unwrap_or(default)
}

fn scene(cars: usize, frames: usize, steps: u32) -> pb::SceneInput {
    let frames = (0..frames)
        .map(|i| pb::LoggedFrame {
            frame_index: i as u64,
            timestamp_ns: i as i64 * 100_000_000,
            ego: Some(pb::Pose2 {
                x: i as f64,
                y: 0.0,
                yaw: 0.0,
            }),
            ego_speed: 10.0,
            agents: (0..cars)
                .map(|k| pb::AgentState {
                    track_id: 100 + k as u64,
                    x: i as f64 + 3.5 * (k + 1) as f64,
                    y: 3.5 * (k % 3) as f64,
                    speed: 10.0,
                    length: 4.5,
                    width: 1.8,
                    class: pb::AgentClass::Car as i32,
                    p_car: 0.9,
                    ..Default::default()
                })
                .collect(),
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

/// A realistic 40-step result: full per-frame series, one collision, one failure.
fn template(steps: u32) -> pb::CombinationResult {
    let n = steps as usize + 1;
    pb::CombinationResult {
        index: 0,
        terms: Some(pb::CostTerms {
            distance: 1234.5,
            accidents: 1,
        }),
        cost: 1233.5,
        metrics: Some(pb::Metrics {
            steps,
            collisions: vec![pb::CollisionEvent {
                kind: pb::CollisionKind::Rear as i32,
                frame: 12,
                track_id: 101,
            }],
            displacement_error: (0..n).map(|i| i as f64 * 0.013).collect(),
            distance_to_reference: (0..n * 4 / 5).map(|i| i as f64 * 0.007).collect(),
            speed_difference: (0..n).map(|i| -(i as f64) * 0.05).collect(),
            failures: vec![pb::Failure {
                validator: pb::Validator::CollisionRear as i32,
                frame: 12,
            }],
            intervention: Some(pb::Failure {
                validator: pb::Validator::CollisionRear as i32,
                frame: 12,
            }),
            driven_distance: 38.2,
            driven_distance_before_intervention: 11.9,
            ego_risk: (0..n).map(|i| 1000.0 + i as f64 * 17.0).collect(),
            aggressive_driving: false,
            contacts: vec![pb::Contact {
                track_id: 101,
                frame: 12,
                category: pb::CollisionCategory::StoppedEgo as i32,
                ego_speed: 0.0,
                track_speed: 8.0,
                off_corridor: false,
            }],
        }),
    }
}

/// A lease's results as a worker sends them: columns, with the series of the lease's
/// `keep_series` only. Every result is the template with a distinct distance (its index's)
/// and the cost its terms give under the batch's default weights (the coordinator checks it).
/// The first shard of each size is encoded in full; later ones patch a copy of it (a real
/// worker's encoding runs on its own cores, not beside the coordinator's).
fn shard_columns(
    tpl: &pb::CombinationResult,
    lease: &pb::ShardLease,
    made: &mut Option<(u64, pb::ShardColumns)>,
) -> Result<pb::ShardColumns, BoxError> {
    let (start, end) = (lease.combination_start, lease.combination_end);
    let terms = tpl.terms.unwrap_or_default();
    let distance = |j: u64| terms.distance + j as f64 * 1e-3;
    if let Some((first, c)) = made
        .as_ref()
        .filter(|(_, c)| c.cost.len() as u64 == end - start)
    {
        let mut c = c.clone();
        for (k, j) in (start..end).enumerate() {
            c.distance[k] = distance(j);
            c.cost[k] = c.distance[k] - f64::from(terms.accidents);
        }
        for s in &mut c.series {
            s.index = s.index - first + start;
        }
        return Ok(c);
    }
    let results: Vec<pb::CombinationResult> = (start..end)
        .map(|j| {
            let mut r = tpl.clone();
            r.index = j;
            r.terms = Some(pb::CostTerms {
                distance: distance(j),
                accidents: terms.accidents,
            });
            r.cost = distance(j) - f64::from(terms.accidents);
            r
        })
        .collect();
    let c = pb_to_columns(&results, SeriesKept::from_keep(lease.keep_series))
        .map_err(|v| v.to_string())?;
    *made = Some((start, c.clone()));
    Ok(c)
}

/// What one fake worker saw.
#[derive(Default)]
struct Seen {
    /// Latency of polls that returned a lease (the measured figure).
    leased: Vec<Duration>,
    /// Latency of polls that returned no lease (the queue was empty: the worker's last poll).
    empty: Vec<Duration>,
    /// The first poll (connection and HTTP/2 set-up).
    first: Option<Duration>,
}

/// A search worker registered as `name` (capacity 1) on its own connection, as a worker
/// process has: its client, id and secret. The connection is set up as the worker's own
/// (`drfsearch_worker::service::run`: `tcp_nodelay`, hyper's default HTTP/2 windows, no adaptive
/// window, which would start every stream at 64 kB and make a first lease of a few hundred kB
/// wait for window updates the worker never would).
async fn register(
    addr: std::net::SocketAddr,
    name: String,
) -> Result<(WorkServiceClient<Channel>, String, String), BoxError> {
    let channel = Channel::from_shared(format!("http://{addr}"))?
        .tcp_nodelay(true)
        .connect()
        .await?;
    let mut work = WorkServiceClient::new(channel)
        .max_encoding_message_size(drfsearch_proto::MAX_MESSAGE_BYTES)
        .max_decoding_message_size(drfsearch_proto::MAX_MESSAGE_BYTES);
    let registered = work
        .register_worker(pb::RegisterWorkerRequest {
            protocol_version: drfsearch_proto::PROTOCOL_VERSION,
            role: pb::WorkerRole::Search as i32,
            capacity: 1,
            name,
        })
        .await?
        .into_inner();
    Ok((work, registered.worker_id, registered.worker_secret))
}

/// One fake worker on its own connection (a worker process has its own): poll one lease,
/// report precomputed results at once, until a poll returns nothing.
async fn fake_worker(
    addr: std::net::SocketAddr,
    i: usize,
    tpl: Arc<pb::CombinationResult>,
    submitting: Arc<AtomicBool>,
) -> Result<Seen, BoxError> {
    let (mut work, id, secret) = register(addr, format!("bench-{i}")).await?;
    let mut seen = Seen::default();
    let mut made = None;
    loop {
        let t = Instant::now();
        let r = work
            .poll_work(pb::PollWorkRequest {
                worker_id: id.clone(),
                worker_secret: secret.clone(),
                free_slots: 1,
                active_shard_ids: vec![],
                ..Default::default()
            })
            .await?
            .into_inner();
        let took = t.elapsed();
        let Some(lease) = r.leases.into_iter().next() else {
            seen.empty.push(took);
            if submitting.load(Ordering::Acquire) {
                // The load check's submitters are still adding batches.
                tokio::time::sleep(Duration::from_millis(5)).await;
                continue;
            }
            break;
        };
        if seen.first.is_none() {
            seen.first = Some(took);
        } else {
            seen.leased.push(took);
        }
        let columns = shard_columns(&tpl, &lease, &mut made)?;
        work.complete_shard(pb::CompleteShardRequest {
            worker_id: id.clone(),
            worker_secret: secret.clone(),
            shard_id: lease.shard_id,
            attempt: lease.attempt,
            outcome: Some(pb::complete_shard_request::Outcome::Results(
                pb::ShardResults {
                    columns: Some(columns),
                    ..Default::default()
                },
            )),
        })
        .await?;
    }
    Ok(seen)
}

/// CPU seconds of this process's threads whose names start with one of `prefixes`
/// (utime + stime of `/proc/self/task/*/stat`, at the kernel's 100 ticks per second).
fn thread_cpu_s(prefixes: &[&str]) -> f64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return f64::NAN;
    };
    let mut ticks = 0u64;
    for t in tasks.flatten() {
        let comm = std::fs::read_to_string(t.path().join("comm")).unwrap_or_default();
        if !prefixes.iter().any(|p| comm.starts_with(p)) {
            continue;
        }
        let stat = std::fs::read_to_string(t.path().join("stat")).unwrap_or_default();
        // Fields after the parenthesised name: state is field 3, utime 14, stime 15.
        let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
        let f: Vec<&str> = rest.split_whitespace().collect();
        let get = |i: usize| {
            f.get(i - 3)
                .and_then(|v| v.parse::<u64>().ok())
                .unwrap_or(0)
        };
        ticks += get(14) + get(15);
    }
    ticks as f64 / 100.0
}

/// A WatchBatch stream followed to its end: the events it received.
async fn watcher(addr: std::net::SocketAddr, batch: String) -> Result<usize, BoxError> {
    let channel = Channel::from_shared(format!("http://{addr}"))?
        .connect()
        .await?;
    let mut search = SearchServiceClient::new(channel);
    let mut events = search
        .watch_batch(pb::WatchBatchRequest { batch_id: batch })
        .await?
        .into_inner();
    let mut n = 0;
    while let Some(e) = events.message().await? {
        n += 1;
        if e.finished {
            break;
        }
    }
    Ok(n)
}

/// One submitter of the load check: [`BATCHES_PER_SUBMITTER`] one-scene batches, one after
/// the other, on its own connection.
async fn submitter(addr: std::net::SocketAddr, steps: u32) -> Result<Vec<Duration>, BoxError> {
    let channel = Channel::from_shared(format!("http://{addr}"))?
        .connect()
        .await?;
    let mut search = SearchServiceClient::new(channel);
    let mut took = Vec::new();
    for _ in 0..BATCHES_PER_SUBMITTER {
        let t = Instant::now();
        search
            .submit_batch(pb::SubmitBatchRequest {
                scenes: vec![scene(6, steps as usize + 14, steps)],
                settings: Some(pb::SearchSettings {
                    agents: 4,
                    steps,
                    ..Default::default()
                }),
                policy_version: "bench".into(),
                ..Default::default()
            })
            .await?;
        took.push(t.elapsed());
    }
    Ok(took)
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// `p`-quantile of sorted durations (nearest rank), in milliseconds.
fn pct(v: &[Duration], p: f64) -> f64 {
    nearest_rank(v, p).map_or(f64::NAN, ms)
}

/// The nearest-rank `p` quantile of sorted `v` (`None` when it is empty).
fn nearest_rank<T: Copy>(v: &[T], p: f64) -> Option<T> {
    let i = ((v.len() as f64 * p).ceil() as usize).clamp(1, v.len().max(1)) - 1;
    v.get(i).copied()
}

/// Thread names of the coordinator's side: its runtime (named below) and sqlx's SQLite
/// workers.
const COORDINATOR_THREADS: &[&str] = &["coordinator", "sqlx-sqlite"];
/// The SQLite side alone: statements run on each connection's own thread, so this is the
/// writer's time (and the checkpointer's and readers'), the part that more cores would not
/// spread (one writer at a time).
const SQLITE_THREADS: &[&str] = &["sqlx-sqlite"];

/// Coordinator CPU seconds, all of it and its SQLite threads' part.
#[derive(Debug, Clone, Copy, Default)]
struct Cpu {
    all: f64,
    sqlite: f64,
}

impl Cpu {
    fn now() -> Cpu {
        Cpu {
            all: thread_cpu_s(COORDINATOR_THREADS),
            sqlite: thread_cpu_s(SQLITE_THREADS),
        }
    }

    fn since(self, start: Cpu) -> Cpu {
        Cpu {
            all: self.all - start.all,
            sqlite: self.sqlite - start.sqlite,
        }
    }

    /// "N us per result, of which M us on SQLite's threads".
    fn per_result(self, results: i64) -> String {
        let n = results.max(1) as f64;
        format!(
            "{:.2} us per result, of which {:.2} us on SQLite's threads",
            self.all * 1e6 / n,
            self.sqlite * 1e6 / n
        )
    }
}

/// A coordinator serving on loopback from a temp-file database, on its own runtime (as its own
/// process would: the fake workers' work must not queue on the threads that answer polls; both
/// still share the machine's cores), with the `bench` policy registered, and a runtime for the
/// clients.
struct Server {
    coordinator_rt: tokio::runtime::Runtime,
    clients: tokio::runtime::Runtime,
    c: Arc<Coordinator>,
    addr: std::net::SocketAddr,
    shutdown: CancellationToken,
    served: tokio::task::JoinHandle<Result<(), drfsearch_coordinator::ServeError>>,
    dir: std::path::PathBuf,
}

impl Server {
    fn start(cfg: Config) -> Result<Server, BoxError> {
        let coordinator_rt = tokio::runtime::Builder::new_multi_thread()
            .thread_name("coordinator")
            .enable_all()
            .build()?;
        let clients = tokio::runtime::Builder::new_multi_thread()
            .thread_name("fake-workers")
            .enable_all()
            .build()?;
        let dir = std::env::temp_dir().join(format!("drfsearch-bench-{}", uuid::Uuid::new_v4()));
        std::fs::create_dir_all(&dir)?;
        let db = dir.join("bench.db");
        let (c, addr, shutdown, served) = coordinator_rt.block_on(async {
            let c = Coordinator::open(&db, cfg).await?;
            let weights = b"bench weights";
            c.store
                .register_policy(
                    &PolicyVersion::parse("bench")?,
                    "{}",
                    weights,
                    &sha256_hex(weights),
                    None,
                    c.now(),
                )
                .await?;
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
            let addr = listener.local_addr()?;
            let shutdown = CancellationToken::new();
            let served = tokio::spawn(serve(listener, c.clone(), shutdown.clone()));
            Ok::<_, BoxError>((c, addr, shutdown, served))
        })?;
        Ok(Server {
            coordinator_rt,
            clients,
            c,
            addr,
            shutdown,
            served,
            dir,
        })
    }

    /// Shuts the server down and removes its database.
    fn stop(self) -> Result<(), BoxError> {
        self.coordinator_rt.block_on(async {
            self.shutdown.cancel();
            self.served.await??;
            self.c.store.close().await;
            Ok::<_, BoxError>(())
        })?;
        std::fs::remove_dir_all(&self.dir)?;
        Ok(())
    }
}

fn main() -> Result<(), BoxError> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("fleet") {
        return fleet::run(&args[1..]);
    }
    let scenes = arg(1, 16) as usize;
    let agents = arg(2, 10) as u32;
    let shard_size = arg(3, 256);
    let workers = arg(4, 8) as usize;
    let watchers = arg(5, 0) as usize;
    let submitters = arg(6, 0) as usize;
    let keep_series = arg(7, 0) as u32;
    let steps = 40;
    let cfg = Config {
        shard_size: Some(shard_size),
        max_leases_per_poll: 1,
        ..Config::default()
    };
    let server = Server::start(cfg)?;
    let addr = server.addr;
    let report = server.clients.block_on(async move {
        let channel = Channel::from_shared(format!("http://{addr}"))?
            .connect()
            .await?;
        let mut search = SearchServiceClient::new(channel);
        let t0 = Instant::now();
        let batch = search
            .submit_batch(pb::SubmitBatchRequest {
                scenes: (0..scenes)
                    .map(|_| scene(agents as usize + 2, steps as usize + 14, steps))
                    .collect(),
                settings: Some(pb::SearchSettings {
                    agents,
                    steps,
                    keep_series: (keep_series > 0).then_some(keep_series),
                    ..Default::default()
                }),
                policy_version: "bench".into(),
                ..Default::default()
            })
            .await?
            .into_inner();
        let submit_s = t0.elapsed().as_secs_f64();
        let tpl = Arc::new(template(steps));
        let watching: Vec<_> = (0..watchers)
            .map(|_| tokio::spawn(watcher(addr, batch.batch_id.clone())))
            .collect();
        let submitting = Arc::new(AtomicBool::new(submitters > 0));
        let submitted: Vec<_> = (0..submitters)
            .map(|_| tokio::spawn(submitter(addr, steps)))
            .collect();
        let start = Instant::now();
        let cpu0 = Cpu::now();
        let tasks: Vec<_> = (0..workers)
            .map(|i| tokio::spawn(fake_worker(addr, i, tpl.clone(), submitting.clone())))
            .collect();
        let mut submits = Vec::new();
        for t in submitted {
            submits.extend(t.await??);
        }
        submitting.store(false, Ordering::Release);
        let mut all = Seen::default();
        let mut firsts = Vec::new();
        for t in tasks {
            let s = t.await??;
            firsts.extend(s.first);
            all.leased.extend(s.leased);
            all.empty.extend(s.empty);
        }
        let wall = start.elapsed().as_secs_f64();
        let cpu = Cpu::now().since(cpu0);
        let mut events = 0;
        for t in watching {
            events += t.await??;
        }
        submits.sort();
        Ok::<_, BoxError>((
            batch.total_combinations,
            submit_s,
            wall,
            all,
            firsts,
            (cpu, events, submits),
        ))
    })?;
    let (total, submit_s, wall, mut all, mut firsts, (cpu, events, submits)) = report;
    let stored: i64 = server.coordinator_rt.block_on(
        sqlx::query_scalar("SELECT COALESCE(SUM(combinations), 0) FROM shard_results")
            .fetch_one(server.c.store.pool()),
    )?;
    all.leased.sort();
    all.empty.sort();
    firsts.sort();
    println!(
        "scenes {scenes}, M {agents} ({total} combinations), shard size {shard_size}, {workers} \
         workers (one connection each; coordinator on its own runtime), series kept: {}",
        if keep_series == 0 {
            "all".to_string()
        } else {
            format!("{keep_series} per scene")
        }
    );
    println!("submit: {submit_s:.3} s");
    if watchers + submitters > 0 {
        println!(
            "load: {watchers} WatchBatch streams on the batch ({events} events received), \
             {submitters} submitters x {BATCHES_PER_SUBMITTER} one-scene batches (SubmitBatch \
             p50 {:.2} ms, p99 {:.2} ms)",
            pct(&submits, 0.5),
            pct(&submits, 0.99)
        );
    }
    println!(
        "coordinator CPU (its runtime and SQLite threads): {:.2} s over {wall:.2} s = {:.0} % \
         of one core",
        cpu.all,
        100.0 * cpu.all / wall
    );
    println!(
        "results persisted: {stored} in {wall:.2} s = {:.0} results/s; coordinator CPU {}",
        stored as f64 / wall,
        cpu.per_result(stored)
    );
    println!(
        "first poll of each worker (connection set-up): max {:.2} ms",
        firsts.last().map_or(0.0, |d| ms(*d))
    );
    println!(
        "PollWork returning a lease, {} polls (each worker's first excluded): p50 {:.2} ms, \
         p90 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        all.leased.len(),
        pct(&all.leased, 0.5),
        pct(&all.leased, 0.9),
        pct(&all.leased, 0.99),
        pct(&all.leased, 1.0)
    );
    println!(
        "PollWork returning nothing (queue empty, no long-poll), {} polls: p50 {:.2} ms, max {:.2} ms",
        all.empty.len(),
        pct(&all.empty, 0.5),
        pct(&all.empty, 1.0)
    );
    server.stop()
}
