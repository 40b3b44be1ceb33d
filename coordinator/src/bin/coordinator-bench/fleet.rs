//! The fleet-sized load check, `coordinator-bench fleet`: hundreds of simulated workers, each
//! its own connection, against a real coordinator on loopback with a temp-file database.
//!
//! `coordinator-bench fleet [workers=256] [scenes=512] [agents=8] [profile=il] [speedup=1]
//! [slow=0.1] [dying=0.02] [keep_series=0] [seed=7] [lease_ms=6000] [idle_poll_ms=500]
//! [cars=agents+2]`
//!
//! A simulated worker polls for one lease at a time (the coordinator's default sizing: a scene
//! is one lease), "computes" it by sleeping for a delay drawn from the measured per-core time of
//! the profile's search, heartbeats meanwhile as a worker does (a poll listing the shard and its
//! progress every third of the lease), then reports the shard's results as `ShardColumns`.
//!
//! - `profile`: `il` draws a scene's time of 256 combinations uniformly from 0.34-0.39 s (the
//!   `il_search` bench, shared, one thread, urban-driver checkpoint, docs/BENCHMARKS.md);
//!   `replay` from 0.04-0.13 s (the exhaustive M = 8 log-replay search, shared, same table):
//!   one window's run-to-run range, so every lease takes about as long and a fleet started
//!   together stays in step. `il-windows` and `replay-windows` draw one of 15 windows of the
//!   sample as measured (0.17-1.26 s and 0.025-0.19 s on a faster core): scenes differ, and
//!   so do their leases. A lease of n combinations takes n / 256 of the draw.
//! - `speedup`: delays are divided by it, so each simulated worker stands for `speedup` cores
//!   (the coordinator cannot tell: it only sees reports arrive faster).
//! - `slow`: the fraction of workers whose every lease takes 3x as long.
//! - `dying`: the probability that a lease's worker dies halfway through it: its task ends
//!   without a word, the lease expires (`lease_ms`, 6 s by default here) and is granted again,
//!   and a fresh worker registers in its place after 0.5 s (a restarted pod).
//! - `idle_poll_ms`: how long the coordinator tells a worker it had no lease for to wait
//!   before its next poll (the coordinator's `idle_poll_interval`).
//! - `cars`: vehicles in each of a window's 54 logged frames, so the size of the window every
//!   lease carries (about 2.9 kB a vehicle): the default, M + 2, makes a 30 kB window at
//!   M = 8, 70 make 204 kB; a window of the real sample is about 250 kB.
//!
//! Reported: results/s persisted, coordinator CPU per result, PollWork p50/p99 (polls that
//! granted a lease, heartbeats, empty polls) as the workers saw them and as the coordinator
//! timed its handling of them (its `drfsearch_poll_seconds`, every sample read from an
//! in-process metrics recorder: the difference is the time a request spends on the wire, in HTTP/2 and waiting
//! for a runtime thread, on either side), the sizes of the writer's batches of reports and
//! polls, leases granted more than once, and the worker cores one coordinator core could feed
//! at the profile's per-core rate.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tonic::transport::Channel;

use super::{BoxError, Cpu, nearest_rank, pct, scene, shard_columns, template};

/// The default lease duration and stall timeout of the check: short, so that a dead worker's
/// lease comes back within the run (the coordinator's default, 60 s, would outlast it).
const LEASE_MS: f64 = 6_000.0;
/// How long a dead worker's replacement takes to register.
const RESTART: Duration = Duration::from_millis(500);
/// The most scenes in one submitted batch (more scenes make several batches).
const SCENES_PER_BATCH: usize = 512;
/// The most bytes of windows in one submitted batch: a batch is one message, and the
/// coordinator's default limit is 64 MiB.
const BATCH_WINDOW_BYTES: usize = 48 << 20;
/// Slow workers take this many times as long per lease.
const SLOW_FACTOR: f64 = 3.0;
/// Steps of every window.
const STEPS: u32 = 40;
/// The run gives up after this long (a bound on a bench that would otherwise wait forever).
const DEADLINE: Duration = Duration::from_secs(600);

/// Seconds one core took for each whole scene of 256 combinations (M = 8, 40 steps) among the
/// sample's windows starting at frames 10, 20, ..., 200 with 8 vehicles within 80 m (15 of the
/// 20), one worker, `drfsearch up --workers 1`, the mean of two runs: against the urban-driver
/// checkpoint (40 training iterations) and the log-replay ego. AMD EPYC (Zen 5, AVX-512), 2 cores,
/// docs/BENCHMARKS.md. The window of the `il_search` bench (frame 100) is the cheapest but one.
const IL_WINDOWS: [f64; 15] = [
    0.824, 0.963, 0.358, 0.538, 0.242, 0.168, 0.776, 0.803, 0.900, 0.574, 0.946, 0.522, 0.619,
    0.602, 1.262,
];
const REPLAY_WINDOWS: [f64; 15] = [
    0.110, 0.134, 0.056, 0.058, 0.038, 0.025, 0.116, 0.176, 0.145, 0.071, 0.142, 0.065, 0.066,
    0.073, 0.186,
];

/// A profile's measured seconds per scene: a range, or each window's.
#[derive(Debug, Clone, Copy)]
enum Measured {
    Range(f64, f64),
    Windows(&'static [f64]),
}

/// Whose measured per-core times the delays are drawn from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Profile {
    /// One window's run-to-run range, uniformly.
    Il,
    Replay,
    /// The sample's windows: a scene is one of them, drawn uniformly.
    IlWindows,
    ReplayWindows,
}

impl Profile {
    const ALL: [Profile; 4] = [
        Profile::Il,
        Profile::Replay,
        Profile::IlWindows,
        Profile::ReplayWindows,
    ];

    /// The name the command line gives it.
    fn name(self) -> &'static str {
        match self {
            Profile::Il => "il",
            Profile::Replay => "replay",
            Profile::IlWindows => "il-windows",
            Profile::ReplayWindows => "replay-windows",
        }
    }

    fn parse(s: &str) -> Result<Self, BoxError> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = Self::ALL
                    .iter()
                    .map(|p| format!("`{}`", p.name()))
                    .collect();
                format!("profile `{s}`: expected one of {}", names.join(", ")).into()
            })
    }

    /// What a scene of 256 combinations of 40 steps takes one core, as measured: one window's
    /// run-to-run range (`il`: the `il_search` bench's window, `replay`: the exhaustive-search
    /// row, docs/BENCHMARKS.md), or the sample's windows.
    fn measured(self) -> Measured {
        match self {
            Profile::Il => Measured::Range(0.34, 0.39),
            Profile::Replay => Measured::Range(0.04, 0.13),
            Profile::IlWindows => Measured::Windows(&IL_WINDOWS),
            Profile::ReplayWindows => Measured::Windows(&REPLAY_WINDOWS),
        }
    }

    /// Seconds for a scene of 256 combinations, drawn uniformly from [`Profile::measured`].
    fn draw_seconds_per_256(self, rng: &mut ChaCha8Rng) -> f64 {
        match self.measured() {
            Measured::Range(lo, hi) => rng.random_range(lo..hi),
            Measured::Windows(w) => w[rng.random_range(0..w.len())],
        }
    }

    /// The mean of [`Profile::draw_seconds_per_256`].
    fn mean_seconds_per_256(self) -> f64 {
        match self.measured() {
            Measured::Range(lo, hi) => (lo + hi) / 2.0,
            Measured::Windows(w) => w.iter().sum::<f64>() / w.len() as f64,
        }
    }

    /// Results one worker core produces per second, on average.
    fn per_core_rate(self) -> f64 {
        256.0 / self.mean_seconds_per_256()
    }
}

/// The check's parameters.
#[derive(Debug, Clone, Copy)]
struct Fleet {
    workers: usize,
    scenes: usize,
    agents: u32,
    profile: Profile,
    speedup: f64,
    slow: f64,
    dying: f64,
    keep_series: u32,
    seed: u64,
    lease: Duration,
    idle_poll: Duration,
    /// Vehicles in each logged frame of a window.
    cars: usize,
}

impl Fleet {
    fn from_args(args: &[String]) -> Result<Self, BoxError> {
        let num = |i: usize, default: f64| -> Result<f64, BoxError> {
            args.get(i).map_or(Ok(default), |a| {
                a.parse()
                    .map_err(|e| format!("argument {} `{a}`: {e}", i + 1).into())
            })
        };
        let agents = num(2, 8.0)? as u32;
        let f = Fleet {
            workers: num(0, 256.0)? as usize,
            scenes: num(1, 512.0)? as usize,
            agents,
            profile: Profile::parse(args.get(3).map_or("il", String::as_str))?,
            speedup: num(4, 1.0)?,
            slow: num(5, 0.1)?,
            dying: num(6, 0.02)?,
            keep_series: num(7, 0.0)? as u32,
            seed: num(8, 7.0)? as u64,
            lease: Duration::from_secs_f64(num(9, LEASE_MS)? / 1e3),
            idle_poll: Duration::from_secs_f64(num(10, 500.0)? / 1e3),
            cars: num(11, f64::from(agents) + 2.0)? as usize,
        };
        if f.workers == 0 || f.scenes == 0 || f.cars == 0 || f.speedup.is_nan() || f.speedup <= 0.0
        {
            return Err("workers, scenes, speedup and cars must be positive".into());
        }
        if !(0.0..=1.0).contains(&f.slow) || !(0.0..1.0).contains(&f.dying) {
            return Err("slow must be in 0..=1 and dying in 0..1".into());
        }
        Ok(f)
    }

    /// The compute delay of a lease of `n` combinations on a worker (`slow` or not).
    fn delay(&self, rng: &mut ChaCha8Rng, n: u64, slow: bool) -> Duration {
        let s = self.profile.draw_seconds_per_256(rng) * n as f64 / 256.0 / self.speedup;
        Duration::from_secs_f64(if slow { s * SLOW_FACTOR } else { s })
    }
}

/// Poll latencies by what the poll did, and the fleet's events.
#[derive(Default)]
struct Polls {
    /// Each incarnation's first poll that granted a lease: a fleet started at once is a herd of
    /// these (every worker registers and polls in the same moment).
    first: Vec<Duration>,
    /// Every later poll that granted a lease.
    leased: Vec<Duration>,
    heartbeat: Vec<Duration>,
    empty: Vec<Duration>,
    deaths: u64,
    /// Reports the coordinator discarded (the lease was lost meanwhile).
    discarded: u64,
}

impl Polls {
    fn extend(&mut self, o: Polls) {
        self.first.extend(o.first);
        self.leased.extend(o.leased);
        self.heartbeat.extend(o.heartbeat);
        self.empty.extend(o.empty);
        self.deaths += o.deaths;
        self.discarded += o.discarded;
    }
}

/// How one incarnation of a simulated worker ended.
enum End {
    /// The batch finished.
    Done,
    /// It died holding a lease.
    Died,
}

/// One incarnation of a simulated worker: register, then lease, compute, heartbeat and report
/// until the batch is finished or it dies.
async fn incarnation(
    w: &Slot,
    name: String,
    rng: &mut ChaCha8Rng,
    polls: &mut Polls,
) -> Result<End, BoxError> {
    let Slot {
        addr,
        fleet,
        slow,
        ref tpl,
        ref finished,
    } = *w;
    let (mut work, id, secret) = super::register(addr, name).await?;
    let poll = |free_slots: u32, active: Option<(&str, u64)>| pb::PollWorkRequest {
        worker_id: id.clone(),
        worker_secret: secret.clone(),
        free_slots,
        active_shard_ids: active.iter().map(|a| a.0.to_string()).collect(),
        progress: active
            .iter()
            .map(|a| pb::ShardProgress {
                shard_id: a.0.to_string(),
                combination_steps: a.1,
            })
            .collect(),
        ..Default::default()
    };
    let mut made = None;
    let heartbeat_every = fleet.lease / 3;
    let mut first = true;
    while !finished.load(Ordering::Acquire) {
        let t = Instant::now();
        let r = work.poll_work(poll(1, None)).await?.into_inner();
        let took = t.elapsed();
        let Some(lease) = r.leases.into_iter().next() else {
            polls.empty.push(took);
            tokio::time::sleep(Duration::from_millis(r.poll_after_ms.clamp(10, 500))).await;
            continue;
        };
        if first {
            polls.first.push(took);
            first = false;
        } else {
            polls.leased.push(took);
        }
        let n = lease.combination_end - lease.combination_start;
        let steps = n * u64::from(STEPS);
        let delay = fleet.delay(rng, n, slow);
        let dies = rng.random_bool(fleet.dying);
        let until = Instant::now() + if dies { delay / 2 } else { delay };
        let started = Instant::now();
        loop {
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            tokio::time::sleep(left.min(heartbeat_every)).await;
            if Instant::now() < until {
                let done = started.elapsed().as_secs_f64() / delay.as_secs_f64();
                let t = Instant::now();
                work.poll_work(poll(
                    0,
                    Some((&lease.shard_id, (done * steps as f64) as u64)),
                ))
                .await?;
                polls.heartbeat.push(t.elapsed());
            }
        }
        if dies {
            polls.deaths += 1;
            return Ok(End::Died);
        }
        let columns = shard_columns(tpl, &lease, &mut made)?;
        let done = work
            .complete_shard(pb::CompleteShardRequest {
                worker_id: id.clone(),
                worker_secret: secret.clone(),
                shard_id: lease.shard_id,
                attempt: lease.attempt,
                outcome: Some(pb::complete_shard_request::Outcome::Results(
                    pb::ShardResults {
                        columns: Some(columns),
                        stats: Some(pb::UnrollStats {
                            combination_steps: steps,
                            worlds_stepped: steps,
                            policy_calls: 0,
                            seconds: delay.as_secs_f64(),
                        }),
                        ..Default::default()
                    },
                )),
            })
            .await?
            .into_inner();
        polls.discarded += u64::from(done.discarded);
    }
    Ok(End::Done)
}

/// What every incarnation of one worker slot shares.
struct Slot {
    addr: std::net::SocketAddr,
    fleet: Fleet,
    /// Whether this slot's leases take [`SLOW_FACTOR`] times as long.
    slow: bool,
    tpl: Arc<pb::CombinationResult>,
    finished: Arc<AtomicBool>,
}

/// A worker slot: incarnations one after the other (a dead one is replaced after
/// [`RESTART`]) until the batch is finished.
async fn slot(
    addr: std::net::SocketAddr,
    i: usize,
    fleet: Fleet,
    tpl: Arc<pb::CombinationResult>,
    finished: Arc<AtomicBool>,
) -> Result<Polls, BoxError> {
    let mut rng = ChaCha8Rng::seed_from_u64(fleet.seed ^ (i as u64).wrapping_mul(0x9e37_79b9));
    let w = Slot {
        addr,
        fleet,
        slow: rng.random_bool(fleet.slow),
        tpl,
        finished,
    };
    let mut polls = Polls::default();
    for life in 0.. {
        let name = format!("fleet-{i}-{life}");
        match incarnation(&w, name, &mut rng, &mut polls).await? {
            End::Done => break,
            End::Died => tokio::time::sleep(RESTART).await,
        }
    }
    Ok(polls)
}

/// Runs the check with `args` (after `fleet`) and prints its report.
pub fn run(args: &[String]) -> Result<(), BoxError> {
    let fleet = Fleet::from_args(args)?;
    // The coordinator's own metrics, every sample kept, read at the end.
    let recorder = metrics_util::debugging::DebuggingRecorder::new();
    let snapshotter = recorder.snapshotter();
    recorder
        .install()
        .map_err(|e| format!("installing a metrics recorder: {e}"))?;
    let cfg = drfsearch_coordinator::Config {
        max_leases_per_poll: 1,
        lease_duration: fleet.lease,
        stall_timeout: fleet.lease,
        idle_poll_interval: fleet.idle_poll,
        reaper_interval: Duration::from_millis(200),
        ..drfsearch_coordinator::Config::default()
    };
    let server = super::Server::start(cfg)?;
    let addr = server.addr;
    let steps = STEPS;
    let window = move || scene(fleet.cars, steps as usize + 14, steps);
    let window_bytes = window().encoded_len();
    let (total, wall, cpu, polls) = server.clients.block_on(async move {
        let channel = Channel::from_shared(format!("http://{addr}"))?
            .connect()
            .await?;
        let mut search = SearchServiceClient::new(channel);
        // Batches of at most SCENES_PER_BATCH scenes and BATCH_WINDOW_BYTES of windows (a
        // batch of inline windows is one message), submitted before the fleet starts.
        let per_batch = (BATCH_WINDOW_BYTES / window_bytes).clamp(1, SCENES_PER_BATCH);
        let mut batches = Vec::new();
        let mut total = 0;
        for first in (0..fleet.scenes).step_by(per_batch) {
            let n = per_batch.min(fleet.scenes - first);
            let batch = search
                .submit_batch(pb::SubmitBatchRequest {
                    scenes: (0..n).map(|_| window()).collect(),
                    settings: Some(pb::SearchSettings {
                        agents: fleet.agents,
                        steps,
                        keep_series: (fleet.keep_series > 0).then_some(fleet.keep_series),
                        ..Default::default()
                    }),
                    policy_version: "bench".into(),
                    ..Default::default()
                })
                .await?
                .into_inner();
            total += batch.total_combinations;
            batches.push(batch.batch_id);
        }
        let tpl = Arc::new(template(steps));
        let finished = Arc::new(AtomicBool::new(false));
        let start = Instant::now();
        let cpu0 = Cpu::now();
        let slots: Vec<_> = (0..fleet.workers)
            .map(|i| tokio::spawn(slot(addr, i, fleet, tpl.clone(), finished.clone())))
            .collect();
        // The batches' ends, seen by their WatchBatch streams, stop the fleet.
        let watched = tokio::time::timeout(DEADLINE, async {
            for b in batches {
                super::watcher(addr, b).await?;
            }
            Ok::<_, BoxError>(())
        })
        .await;
        let wall = start.elapsed().as_secs_f64();
        let cpu = Cpu::now().since(cpu0);
        finished.store(true, Ordering::Release);
        watched.map_err(|_| format!("the batches did not finish within {DEADLINE:?}"))??;
        let mut polls = Polls::default();
        for s in slots {
            polls.extend(s.await??);
        }
        Ok::<_, BoxError>((total, wall, cpu, polls))
    })?;
    let (stored, regranted, leases, failed) = server.coordinator_rt.block_on(async {
        let pool = server.c.store.pool();
        let stored: i64 =
            sqlx::query_scalar("SELECT COALESCE(SUM(combinations), 0) FROM shard_results")
                .fetch_one(pool)
                .await?;
        let regranted: i64 = sqlx::query_scalar(
            "SELECT COALESCE(SUM(attempts - 1), 0) FROM shards WHERE attempts > 1",
        )
        .fetch_one(pool)
        .await?;
        let shards: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM shards")
            .fetch_one(pool)
            .await?;
        // A shard whose workers died `max_attempts` times fails, as it would in production.
        let failed: i64 = sqlx::query_scalar(
            "SELECT COALESCE(SUM(combination_end - combination_start), 0) FROM shards
             WHERE status = 'failed'",
        )
        .fetch_one(pool)
        .await?;
        Ok::<_, BoxError>((stored, regranted, shards, failed))
    })?;
    let mut polls = polls;
    for v in [
        &mut polls.first,
        &mut polls.leased,
        &mut polls.heartbeat,
        &mut polls.empty,
    ] {
        v.sort();
    }
    let rate = fleet.profile.per_core_rate();
    let per_result = cpu.all / stored.max(1) as f64;
    println!(
        "fleet: {} workers (one connection each, {:.0} % slow x{SLOW_FACTOR}, {:.1} % of leases \
         die halfway), profile {} ({rate:.0} results/s per worker core), speedup {} (each \
         worker stands for that many cores), {} scenes, M {} ({total} combinations, {leases} \
         leases, a {:.0} kB window each), series kept: {}",
        fleet.workers,
        fleet.slow * 100.0,
        fleet.dying * 100.0,
        fleet.profile.name(),
        fleet.speedup,
        fleet.scenes,
        fleet.agents,
        window_bytes as f64 / 1e3,
        if fleet.keep_series == 0 {
            "all".to_string()
        } else {
            format!("{} per scene", fleet.keep_series)
        }
    );
    println!(
        "results persisted: {stored} of {total} in {wall:.2} s = {:.0} results/s (offered: {:.0} \
         results/s at the profile's rate); {} workers died, {regranted} leases granted again, {} reports discarded, \
         {failed} combinations failed (their shard's workers died max_attempts times)",
        stored as f64 / wall,
        fleet.workers as f64 * fleet.speedup * rate,
        polls.deaths,
        polls.discarded
    );
    println!(
        "coordinator CPU: {:.2} s = {:.0} % of one core; {}: one coordinator core feeds {:.0} \
         results/s = {:.0} worker cores at {rate:.0} results/s each",
        cpu.all,
        100.0 * cpu.all / wall,
        cpu.per_result(stored),
        1.0 / per_result,
        1.0 / per_result / rate
    );
    for (what, v) in [
        (
            "granting a worker's first lease (the start-up herd)",
            &polls.first,
        ),
        ("granting a lease, every later one", &polls.leased),
        ("heartbeat", &polls.heartbeat),
        ("empty", &polls.empty),
    ] {
        println!(
            "PollWork {what}: {} polls, p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
            v.len(),
            pct(v, 0.5),
            pct(v, 0.99),
            pct(v, 1.0)
        );
    }
    let mut samples = histograms(&snapshotter);
    let mut q = |name: &str| {
        let v = samples.entry(name.to_string()).or_default();
        v.sort_by(f64::total_cmp);
        let at = |p| nearest_rank(v, p).unwrap_or(f64::NAN);
        (at(0.5), at(0.99), at(1.0))
    };
    let (p50, p99, max) = q("drfsearch_poll_seconds");
    println!(
        "PollWork as the coordinator timed it (every poll, the start-up herd's included, waits \
         for work excluded): p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        p50 * 1e3,
        p99 * 1e3,
        max * 1e3
    );
    let (r50, r99, rmax) = q("drfsearch_report_batch_size");
    let (b50, b99, bmax) = q("drfsearch_poll_batch_size");
    println!(
        "the writer's batches: reports p50 {r50}, p99 {r99}, max {rmax}; polls p50 {b50}, p99 \
         {b99}, max {bmax}"
    );
    server.stop()?;
    if (stored + failed) as u64 != total {
        return Err(format!("{stored} results stored and {failed} failed of {total}").into());
    }
    Ok(())
}

/// Every histogram's samples recorded so far, by metric name (labels merged).
fn histograms(
    snapshotter: &metrics_util::debugging::Snapshotter,
) -> std::collections::HashMap<String, Vec<f64>> {
    let mut out: std::collections::HashMap<String, Vec<f64>> = Default::default();
    for (key, _, _, value) in snapshotter.snapshot().into_vec() {
        if let metrics_util::debugging::DebugValue::Histogram(v) = value {
            out.entry(key.key().name().to_string())
                .or_default()
                .extend(v.into_iter().map(|x| x.into_inner()));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_profile_is_parsed_from_its_name_and_draws_what_it_was_measured_at() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for p in Profile::ALL {
            assert_eq!(Profile::parse(p.name()).expect("a profile's name"), p);
            let (lo, hi) = match p {
                Profile::Il => (0.34, 0.39),
                Profile::Replay => (0.04, 0.13),
                Profile::IlWindows => (0.168, 1.262),
                Profile::ReplayWindows => (0.025, 0.186),
            };
            let draws: Vec<f64> = (0..2000)
                .map(|_| p.draw_seconds_per_256(&mut rng))
                .collect();
            assert!(draws.iter().all(|d| (lo..=hi).contains(d)), "{p:?}");
            let mean = draws.iter().sum::<f64>() / draws.len() as f64;
            let want = 256.0 / p.per_core_rate();
            assert!(
                (mean - want).abs() < 0.05 * want,
                "{p:?}: {mean} against {want}"
            );
        }
        assert!(Profile::parse("IlWindows").is_err());
    }
}
