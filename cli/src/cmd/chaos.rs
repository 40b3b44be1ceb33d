//! `drfsearch chaos`: the service's crash safety checked end to end, bounded and on loopback.
//!
//! A coordinator (with its default `--max-attempts` unless `--chaos-max-attempts` says
//! otherwise) and N search workers run as separate
//! processes of this binary (`drfsearch coordinator`, `drfsearch worker`) on a fresh SQLite
//! file. One batch is submitted; while it runs, every few seconds a random worker is either
//! killed with SIGKILL (and started again at once) or frozen with SIGSTOP for twice the lease
//! duration and then let go on (its lease is granted to another worker meanwhile, so what it
//! reports afterwards is stale and must be ignored); as the batch passes evenly spaced
//! fractions of its combinations, the coordinator is stopped (SIGKILL and SIGTERM in turn)
//! and started again on the same database and port, and then every worker is drained in turn
//! (SIGTERM, as a rolling deploy or a scale-down does, then a new process in its place).
//!
//! When the batch ends, every process is stopped and the database is opened in this process
//! and checked, with checks that can fail: the batch succeeded; every shard is done, never
//! past the coordinator's attempt limit, and its stored rows cover exactly its range and name
//! it; every (scene, combination) of the in-process search of the same scenes is stored, none
//! other, and each result is bit-identical to the in-process one (`drfsearch_harness::same_bits`:
//! 0.0 and -0.0 differ, as neither `==` on floats nor the prost encoding alone would say). Stale
//! reports are read from the
//! coordinators' `drfsearch_stale_reports_total`. The kill schedule comes from `--seed`;
//! every process's log is kept in `--dir`.

use std::net::{Ipv4Addr, SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::Context;
use drfsearch_coordinator::BatchId;
use drfsearch_coordinator::store::leases::LeaseAudit;
use drfsearch_harness::{Comparison, compare, in_process, lease_audit, stored_results};
use drfsearch_proto::v1 as pb;
use nix::sys::signal::Signal;
use nix::unistd::Pid;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::process::{Child, Command};
use tokio_util::sync::CancellationToken;

use crate::cmd::client::{connect, runtime};
use crate::cmd::serve::{CoordinatorConfigArgs, LOOPBACK_IDLE_POLL, open};
use crate::cmd::submit::{BatchArgs, submit};
use crate::cmd::worker::WorkerOptions;

/// `drfsearch chaos`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Search worker processes.
    #[arg(
        long = "worker-processes",
        default_value_t = 4,
        env = "DRFSEARCH_CHAOS_WORKERS"
    )]
    pub workers: u32,
    /// Mean seconds between two blows to a random worker (each gap drawn from half to one and
    /// a half times this): SIGKILL (the worker is started again at once) or, one time in two,
    /// SIGSTOP for twice the lease duration, then SIGCONT.
    #[arg(long, default_value_t = 2.0, env = "DRFSEARCH_CHAOS_KILL_EVERY_S")]
    pub kill_every_s: f64,
    /// Coordinator restarts (SIGKILL and SIGTERM in turn, then a new process on the same
    /// database and port), as the batch passes 1/(N+1), 2/(N+1), ... of its combinations.
    #[arg(long, default_value_t = 3, env = "DRFSEARCH_CHAOS_RESTARTS")]
    pub restarts: u32,
    /// Rolling drains: every worker in turn gets SIGTERM (its drain hands its leases back) and
    /// is replaced by a new process once it has exited, as the batch passes 1/(2N), 3/(2N),
    /// ... of its combinations.
    #[arg(long, default_value_t = 2, env = "DRFSEARCH_CHAOS_ROLLING_DRAINS")]
    pub rolling_drains: u32,
    /// The coordinator's `--max-attempts`: failed attempts (expired or failed leases, not
    /// hand-backs) after which a shard fails its scene. Default: the coordinator's own.
    #[arg(long = "chaos-max-attempts", default_value_t = drfsearch_coordinator::Config::default().max_attempts, env = "DRFSEARCH_CHAOS_MAX_ATTEMPTS")]
    pub max_attempts: u32,
    /// Seed of the kill schedule (which worker, when).
    #[arg(long, default_value_t = 1, env = "DRFSEARCH_CHAOS_SEED")]
    pub seed: u64,
    /// The run fails as stuck if the batch has not ended after this many seconds.
    #[arg(long, default_value_t = 900.0, env = "DRFSEARCH_CHAOS_TIMEOUT_S")]
    pub timeout_s: f64,
    /// Folder for the database and every process's log (default: a new temporary folder,
    /// kept when the run fails).
    #[arg(long, env = "DRFSEARCH_CHAOS_DIR")]
    pub dir: Option<PathBuf>,
    /// The coordinator's lease duration (seconds): a killed worker's shards are leased again
    /// after this.
    #[arg(
        long = "chaos-lease-s",
        default_value_t = 2.0,
        env = "DRFSEARCH_CHAOS_LEASE_S"
    )]
    pub lease_s: f64,
    /// Combinations per shard.
    #[arg(
        long = "chaos-shard-size",
        default_value_t = 16,
        env = "DRFSEARCH_CHAOS_SHARD_SIZE"
    )]
    pub shard_size: u64,
    /// A trained checkpoint folder the coordinator registers (as `il-<manifest version>`),
    /// to search with an IL ego (`--policy il-...`) instead of a scripted one.
    #[arg(long, env = "DRFSEARCH_REGISTER_CHECKPOINT")]
    pub register_checkpoint: Option<PathBuf>,
    #[command(flatten)]
    pub worker: WorkerOptions,
    #[command(flatten)]
    pub batch: BatchArgs,
}

/// What happened, for the summary.
#[derive(Debug, Default)]
struct Tally {
    worker_kills: u32,
    worker_freezes: u32,
    coordinator_restarts: u32,
    rolling_drains: u32,
    /// Workers stopped by SIGTERM (drained) over all rolling drains.
    drained: u32,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.kill_every_s.is_finite() && a.kill_every_s > 0.0,
        "--kill-every-s must be positive"
    );
    anyhow::ensure!(
        (1..=64).contains(&a.workers),
        "--worker-processes must be 1 to 64"
    );
    let (dir, _temp) = match &a.dir {
        Some(d) => {
            std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
            (d.clone(), None)
        }
        None => {
            let t = tempfile::Builder::new()
                .prefix("drfsearch-chaos-")
                .tempdir()
                .context("creating a temp folder")?;
            (t.path().to_path_buf(), Some(t))
        }
    };
    let outcome = runtime()?.block_on(chaos(&a, &dir));
    if outcome.is_err()
        && let Some(t) = _temp
    {
        let kept = t.keep();
        eprintln!("chaos: logs and database kept in {}", kept.display());
    }
    outcome
}

/// One of the blows dealt at evenly spaced fractions of the batch's combinations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Blow {
    Restart,
    Drain,
}

impl Blow {
    /// The coordinator restarts first, the rolling drains last: a drain takes seconds while the
    /// other workers go on computing, so a drain placed early can leave the later blows no
    /// work to land in.
    fn schedule(restarts: u32, drains: u32) -> Vec<Blow> {
        let restarts = std::iter::repeat_n(Blow::Restart, restarts as usize);
        restarts
            .chain(std::iter::repeat_n(Blow::Drain, drains as usize))
            .collect()
    }
}

async fn chaos(a: &Args, dir: &Path) -> anyhow::Result<()> {
    let request = a.batch.request()?;
    let scenes = request.scenes.len();
    if scenes < 100 {
        eprintln!("chaos: {scenes} scenes (a light run; the full check uses 100 or more)");
    }
    let data = a.batch.data_path()?;
    let db = dir.join("chaos.db");
    let port = free_port()?;
    let mut metrics_port = free_port()?;
    while metrics_port == port {
        metrics_port = free_port()?;
    }
    let url = format!("http://127.0.0.1:{port}");
    let mut cluster = Cluster {
        exe: std::env::current_exe().context("finding this executable")?,
        dir: dir.to_path_buf(),
        db: db.clone(),
        data: data.clone(),
        port,
        metrics_port,
        stale: Vec::new(),
        url: url.clone(),
        lease_s: a.lease_s,
        max_attempts: a.max_attempts,
        shard_size: a.shard_size,
        checkpoint: a.register_checkpoint.clone(),
        worker: a.worker.clone(),
        coordinator: None,
        coordinator_gen: 0,
        workers: Vec::new(),
        frozen: Vec::new(),
        spawned: 0,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed);
    let mut tally = Tally::default();
    cluster.start_coordinator().await?;
    for i in 0..a.workers as usize {
        cluster.start_worker(i)?;
    }
    let batch = submit(&mut connect(&url).await?, request).await?;
    let total = batch.total_combinations.max(1);
    eprintln!(
        "chaos: batch {} ({scenes} scenes, {} combinations) on {url}, {} workers, seed {}",
        batch.batch_id, batch.total_combinations, a.workers, a.seed
    );
    let blows = Blow::schedule(a.restarts, a.rolling_drains);
    let mut fired = 0;
    let started = Instant::now();
    let deadline = started + Duration::from_secs_f64(a.timeout_s);
    let gap =
        |rng: &mut ChaCha8Rng| Duration::from_secs_f64(a.kill_every_s * rng.random_range(0.5..1.5));
    let mut next_kill = Instant::now() + gap(&mut rng);
    let mut next_report = Instant::now() + Duration::from_secs(5);
    let mut client = None;
    let ended = loop {
        anyhow::ensure!(
            Instant::now() < deadline,
            "the batch is stuck: not ended after {:.0} s (logs in {})",
            a.timeout_s,
            dir.display()
        );
        cluster.thaw_due()?;
        if Instant::now() >= next_kill {
            let i = rng.random_range(0..cluster.workers.len());
            if rng.random_bool(0.5) && cluster.frozen.iter().all(|(w, _)| *w != i) {
                cluster.freeze_worker(i, Duration::from_secs_f64(2.0 * a.lease_s))?;
                tally.worker_freezes += 1;
            } else {
                cluster.kill_worker(i).await?;
                cluster.start_worker(i)?;
                tally.worker_kills += 1;
            }
            next_kill = Instant::now() + gap(&mut rng);
        }
        let summary = match poll_batch(&mut client, &url, &batch.batch_id).await {
            Some(s) => s,
            None => {
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
        };
        let done = summary.progress.as_ref().map_or(0, |p| p.done_combinations);
        let status = pb::BatchStatus::try_from(summary.status).unwrap_or_default();
        if matches!(
            status,
            pb::BatchStatus::Succeeded | pb::BatchStatus::Failed | pb::BatchStatus::Cancelled
        ) {
            break summary;
        }
        cluster.scrape_stale().await;
        if let Some(blow) = blows.get(fired)
            && done * (blows.len() as u64 + 1) >= total * (fired as u64 + 1)
        {
            let at = started.elapsed().as_secs_f64();
            match blow {
                Blow::Restart => {
                    let next = tally.coordinator_restarts + 1;
                    let graceful = next % 2 == 0;
                    eprintln!(
                        "chaos: {at:6.1} s  {done}/{total} combinations: {} the coordinator \
                         ({next} of {})",
                        if graceful { "SIGTERM" } else { "SIGKILL" },
                        a.restarts
                    );
                    if graceful {
                        cluster.stop_coordinator().await?;
                    } else {
                        cluster.kill_coordinator().await?;
                    }
                    client = None;
                    cluster.start_coordinator().await?;
                    tally.coordinator_restarts += 1;
                }
                Blow::Drain => {
                    eprintln!(
                        "chaos: {at:6.1} s  {done}/{total} combinations: rolling drain {} of {}",
                        tally.rolling_drains + 1,
                        a.rolling_drains
                    );
                    tally.drained += cluster.rolling_drain().await?;
                    tally.rolling_drains += 1;
                }
            }
            fired += 1;
        }
        if Instant::now() >= next_report {
            eprintln!(
                "chaos: {:6.1} s  {done}/{total} combinations, {} worker kills, {} freezes, {} \
                 coordinator restarts",
                started.elapsed().as_secs_f64(),
                tally.worker_kills,
                tally.worker_freezes,
                tally.coordinator_restarts
            );
            next_report = Instant::now() + Duration::from_secs(5);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let secs = started.elapsed().as_secs_f64();
    cluster.stop().await;
    anyhow::ensure!(
        ended.status == pb::BatchStatus::Succeeded as i32,
        "the batch ended {:?}: {}",
        pb::BatchStatus::try_from(ended.status).unwrap_or_default(),
        ended.error
    );
    anyhow::ensure!(
        tally.coordinator_restarts >= a.restarts,
        "the batch ended after {} of {} coordinator restarts: submit more scenes",
        tally.coordinator_restarts,
        a.restarts
    );
    anyhow::ensure!(
        tally.rolling_drains >= a.rolling_drains,
        "the batch ended after {} of {} rolling drains: submit more scenes",
        tally.rolling_drains,
        a.rolling_drains
    );
    let stale: u64 = cluster.stale.iter().sum();
    let max_attempts = a.max_attempts;
    let (shards, check) = verify(&db, &data, &BatchId(batch.batch_id.clone()), &a.worker).await?;
    println!(
        "chaos: batch {} succeeded in {secs:.1} s: {scenes} scenes, {} combinations, {} worker \
         processes, seed {}",
        batch.batch_id, batch.total_combinations, a.workers, a.seed
    );
    println!(
        "  worker kills (SIGKILL): {}, worker freezes (SIGSTOP past the lease): {}, coordinator \
         restarts (SIGKILL, SIGTERM in turn): {}, rolling drains: {} ({} workers drained), \
         stale reports ignored (drfsearch_stale_reports_total): {stale}",
        tally.worker_kills,
        tally.worker_freezes,
        tally.coordinator_restarts,
        tally.rolling_drains,
        tally.drained
    );
    println!(
        "  shards: {} done of {}, leases {} ({} shards leased more than once), hand-backs {}, \
         most failed attempts of one shard {} (limit {}), shards whose rows miss or exceed \
         their range {}, rows naming another shard {}",
        shards.done,
        shards.shards,
        shards.leases,
        shards.leased_again,
        shards.handed_back,
        shards.most_failed_attempts,
        max_attempts,
        shards.bad_ranges,
        shards.misattributed
    );
    println!(
        "  results checked: {} of {}, bit-identical to the in-process search: {}; lost {}, \
         unexpected {}",
        check.checked, check.expected, check.equal, check.lost, check.unexpected
    );
    anyhow::ensure!(
        shards.done == shards.shards
            && shards.most_failed_attempts <= u64::from(max_attempts)
            && shards.bad_ranges == 0
            && shards.misattributed == 0,
        "shard check failed: {shards:?} (database and logs in {})",
        dir.display()
    );
    anyhow::ensure!(
        check.is_exact(),
        "{} lost, {} unexpected and {} differing results (database and logs in {})",
        check.lost,
        check.unexpected,
        check.expected - check.equal,
        dir.display()
    );
    Ok(())
}

/// The coordinator and worker processes, and how to start them again.
struct Cluster {
    exe: PathBuf,
    dir: PathBuf,
    db: PathBuf,
    data: PathBuf,
    port: u16,
    /// The coordinator's Prometheus port.
    metrics_port: u16,
    /// `drfsearch_stale_reports_total` as last scraped, per coordinator process.
    stale: Vec<u64>,
    url: String,
    lease_s: f64,
    max_attempts: u32,
    shard_size: u64,
    checkpoint: Option<PathBuf>,
    worker: WorkerOptions,
    coordinator: Option<Child>,
    coordinator_gen: u32,
    workers: Vec<Option<Child>>,
    /// Frozen workers and when to let each go on.
    frozen: Vec<(usize, Instant)>,
    /// Worker processes started so far (names and log files).
    spawned: u32,
}

impl Cluster {
    fn log(&self, name: &str) -> anyhow::Result<(Stdio, Stdio)> {
        let path = self.dir.join(format!("{name}.log"));
        let f =
            std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        Ok((Stdio::from(f.try_clone()?), Stdio::from(f)))
    }

    /// Starts a coordinator process and waits until it answers a health check.
    async fn start_coordinator(&mut self) -> anyhow::Result<()> {
        self.coordinator_gen += 1;
        let (out, err) = self.log(&format!("coordinator-{}", self.coordinator_gen))?;
        let mut cmd = Command::new(&self.exe);
        cmd.arg("coordinator");
        if let Some(ck) = &self.checkpoint {
            cmd.arg("--register-checkpoint").arg(ck);
        }
        let child = cmd
            .args(["--listen", &format!("127.0.0.1:{}", self.port)])
            .arg("--db")
            .arg(&self.db)
            .arg("--dataset-root")
            .arg(&self.data)
            .args(["--lease-s", &self.lease_s.to_string()])
            .args(["--shard-size", &self.shard_size.to_string()])
            .args(["--max-attempts", &self.max_attempts.to_string()])
            .args(["--reaper-ms", "200", "--idle-poll-ms", "50"])
            .args([
                "--metrics-listen",
                &format!("127.0.0.1:{}", self.metrics_port),
            ])
            .env("DRFSEARCH_LOG", "info")
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .kill_on_drop(true)
            .spawn()
            .context("starting the coordinator process")?;
        self.coordinator = Some(child);
        self.stale.push(0);
        let give_up = Instant::now() + Duration::from_secs(60);
        loop {
            let up = drfsearch_proto::health::check(&self.url, "", Duration::from_secs(2)).await;
            if up.is_ok() {
                return Ok(());
            }
            if let Some(c) = self.coordinator.as_mut()
                && let Some(exit) = c.try_wait()?
            {
                anyhow::bail!(
                    "the coordinator exited ({exit}); see {}",
                    self.dir
                        .join(format!("coordinator-{}.log", self.coordinator_gen))
                        .display()
                );
            }
            anyhow::ensure!(
                Instant::now() < give_up,
                "the coordinator did not serve within 60 s"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Reads the running coordinator's `drfsearch_stale_reports_total` (summed over its
    /// labels) into this process's entry; nothing when it does not answer.
    async fn scrape_stale(&mut self) {
        if let Some(n) = scrape_counter(self.metrics_port, "drfsearch_stale_reports_total").await
            && let Some(last) = self.stale.last_mut()
        {
            *last = n;
        }
    }

    async fn kill_coordinator(&mut self) -> anyhow::Result<()> {
        self.scrape_stale().await;
        if let Some(mut c) = self.coordinator.take() {
            c.kill().await.context("killing the coordinator")?;
        }
        Ok(())
    }

    /// Starts worker `i` (a new process with a new name, its own policy cache).
    fn start_worker(&mut self, i: usize) -> anyhow::Result<()> {
        self.spawned += 1;
        let name = format!("worker-{i}-{}", self.spawned);
        let (out, err) = self.log(&name)?;
        let child = Command::new(&self.exe)
            .arg("worker")
            .args(["--coordinator", &self.url, "--name", &name])
            .arg("--policy-cache")
            .arg(self.dir.join(format!("policy-cache-{i}")))
            .args(self.worker.to_args())
            .env("DRFSEARCH_LOG", "info")
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .kill_on_drop(true)
            .spawn()
            .context("starting a worker process")?;
        if self.workers.len() <= i {
            self.workers.resize_with(i + 1, || None);
        }
        self.workers[i] = Some(child);
        Ok(())
    }

    /// SIGSTOP to worker `i`; [`Self::thaw_due`] sends SIGCONT after `for_`.
    fn freeze_worker(&mut self, i: usize, for_: Duration) -> anyhow::Result<()> {
        if let Some(pid) = self.workers.get(i).and_then(|w| w.as_ref()?.id()) {
            signal(pid, Signal::SIGSTOP)?;
            self.frozen.push((i, Instant::now() + for_));
        }
        Ok(())
    }

    /// SIGCONT to every frozen worker whose time is up.
    fn thaw_due(&mut self) -> anyhow::Result<()> {
        let now = Instant::now();
        let (due, later): (Vec<_>, Vec<_>) = self.frozen.drain(..).partition(|(_, t)| *t <= now);
        self.frozen = later;
        for (i, _) in due {
            if let Some(pid) = self.workers.get(i).and_then(|w| w.as_ref()?.id()) {
                signal(pid, Signal::SIGCONT)?;
            }
        }
        Ok(())
    }

    /// SIGTERM to every worker in turn (a frozen one is let go on first, or it could not
    /// drain), waiting for each to exit before a new process takes its place. Returns how many
    /// were drained.
    async fn rolling_drain(&mut self) -> anyhow::Result<u32> {
        let mut drained = 0;
        for i in 0..self.workers.len() {
            if self.frozen.iter().any(|(w, _)| *w == i) {
                self.frozen.retain(|(w, _)| *w != i);
                if let Some(pid) = self.workers[i].as_ref().and_then(Child::id) {
                    signal(pid, Signal::SIGCONT)?;
                }
            }
            if let Some(mut w) = self.workers[i].take() {
                if let Some(pid) = w.id() {
                    signal(pid, Signal::SIGTERM)?;
                }
                let give_up = Instant::now() + Duration::from_secs(120);
                loop {
                    self.thaw_due()?;
                    self.scrape_stale().await;
                    if w.try_wait().context("waiting for a worker")?.is_some() {
                        break;
                    }
                    anyhow::ensure!(
                        Instant::now() < give_up,
                        "worker {i} did not drain within 120 s of SIGTERM"
                    );
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                drained += 1;
            }
            self.start_worker(i)?;
        }
        Ok(drained)
    }

    /// SIGTERM to the coordinator, and waits for it to drain and exit.
    async fn stop_coordinator(&mut self) -> anyhow::Result<()> {
        self.scrape_stale().await;
        if let Some(mut c) = self.coordinator.take() {
            if let Some(pid) = c.id() {
                signal(pid, Signal::SIGTERM)?;
            }
            // Frozen workers are let go on at their time meanwhile: the wait is part of the run.
            let give_up = Instant::now() + Duration::from_secs(30);
            loop {
                self.thaw_due()?;
                if c.try_wait()
                    .context("waiting for the coordinator")?
                    .is_some()
                {
                    break;
                }
                if Instant::now() >= give_up {
                    anyhow::bail!("the coordinator did not stop within 30 s of SIGTERM");
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
        Ok(())
    }

    async fn kill_worker(&mut self, i: usize) -> anyhow::Result<()> {
        self.frozen.retain(|(w, _)| *w != i);
        if let Some(mut w) = self.workers.get_mut(i).and_then(Option::take) {
            w.kill().await.context("killing a worker")?;
        }
        Ok(())
    }

    /// Kills every process and waits for each.
    async fn stop(&mut self) {
        for mut w in self.workers.iter_mut().filter_map(Option::take) {
            let _ = w.kill().await;
        }
        let _ = self.kill_coordinator().await;
    }
}

fn signal(pid: u32, sig: Signal) -> anyhow::Result<()> {
    let pid = Pid::from_raw(i32::try_from(pid).context("process id")?);
    nix::sys::signal::kill(pid, sig).with_context(|| format!("sending {sig} to process {pid}"))
}

/// A port on loopback that was free a moment ago (the coordinator is restarted on it).
fn free_port() -> anyhow::Result<u16> {
    let l = TcpListener::bind(SocketAddr::from((Ipv4Addr::LOCALHOST, 0)))
        .context("finding a free port on 127.0.0.1")?;
    Ok(l.local_addr()?.port())
}

/// The batch's summary, or None while the coordinator does not answer (it is restarting).
async fn poll_batch(
    client: &mut Option<
        pb::search_service_client::SearchServiceClient<drfsearch_proto::client::Channel>,
    >,
    url: &str,
    batch: &str,
) -> Option<pb::BatchSummary> {
    if client.is_none() {
        *client = connect(url).await.ok();
    }
    let c = client.as_mut()?;
    let r = c
        .get_batch(pb::GetBatchRequest {
            batch_id: batch.to_string(),
        })
        .await;
    match r {
        Ok(r) => r.into_inner().batch,
        Err(_) => {
            *client = None;
            None
        }
    }
}

/// Opens the database in this process (every chaos process is stopped), reads every shard's
/// leases and outcome, and compares each scene's stored results with the same scene searched
/// in process.
async fn verify(
    db: &Path,
    data: &Path,
    batch: &BatchId,
    worker: &WorkerOptions,
) -> anyhow::Result<(LeaseAudit, Comparison)> {
    let cfg = CoordinatorConfigArgs {
        dataset_roots: vec![data.to_path_buf()],
        ..CoordinatorConfigArgs::defaults(db.to_path_buf())
    };
    let c = open(&cfg, LOOPBACK_IDLE_POLL).await?;
    let listener = tokio::net::TcpListener::bind((Ipv4Addr::LOCALHOST, 0)).await?;
    let url = format!("http://{}", listener.local_addr()?);
    let stop = CancellationToken::new();
    let server = tokio::spawn(drfsearch_coordinator::serve(
        listener,
        c.clone(),
        stop.clone(),
    ));
    let audit = lease_audit(&c, batch).await;
    let stored = stored_results(&c, batch).await;
    let inproc = in_process(&c, batch, &url, worker.threads, worker.batch)
        .await?
        .results;
    stop.cancel();
    server.await.context("coordinator task")??;
    c.close().await;
    Ok((audit?, compare(&stored?, &inproc)))
}

/// Sums the samples of `counter` (all its label sets) on the Prometheus endpoint at
/// `127.0.0.1:port`; None when it does not answer.
async fn scrape_counter(port: u16, counter: &str) -> Option<u64> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let read = async {
        let mut s = tokio::net::TcpStream::connect((Ipv4Addr::LOCALHOST, port)).await?;
        s.write_all(b"GET /metrics HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
            .await?;
        let mut body = String::new();
        s.read_to_string(&mut body).await?;
        std::io::Result::Ok(body)
    };
    let body = tokio::time::timeout(Duration::from_secs(2), read)
        .await
        .ok()?
        .ok()?;
    let sum = body
        .lines()
        .filter(|l| l.starts_with(counter) && !l.starts_with('#'))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum::<f64>();
    Some(sum as u64)
}
