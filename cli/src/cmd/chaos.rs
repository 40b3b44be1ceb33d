//! `drfsearch chaos`: the service's crash safety checked end to end, bounded and on loopback
//! (`drfsearch_harness::chaos`: a coordinator and worker processes of this binary, SIGKILLs,
//! SIGSTOPs past the lease, coordinator restarts and rolling drains while one batch runs, then
//! every shard and result checked against the in-process search). The flags map onto
//! `ChaosConfig`; the run's folder is a temporary one unless `--dir` names one, kept when the
//! run fails.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use drfsearch_harness::chaos::ChaosConfig;

use crate::cmd::client::runtime;
use crate::cmd::submit::BatchArgs;
use crate::cmd::worker::WorkerOptions;

/// `drfsearch chaos`: by default the light run's 30 windows (scene 0 from frames 0 to 29),
/// searched with fewer agents where a window has fewer (the check compares like with like).
#[derive(Debug, clap::Args)]
#[command(mut_arg("start", |a| a.default_value("0-29")))]
#[command(mut_arg("allow_fewer", |a| a.default_value("true")))]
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
    /// database and port). They, the drains, and one worker kill and one freeze before them,
    /// are dealt in that order as the batch passes 1/(k+1), ..., k/(k+1) of its combinations
    /// (k blows in all).
    #[arg(long, default_value_t = 3, env = "DRFSEARCH_CHAOS_RESTARTS")]
    pub restarts: u32,
    /// Rolling drains, after the restarts: every worker in turn gets SIGTERM (its drain hands
    /// its leases back) and is replaced by a new process once it has exited.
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

pub fn run(a: Args) -> anyhow::Result<()> {
    for (flag, seconds) in [
        ("--kill-every-s", a.kill_every_s),
        ("--chaos-lease-s", a.lease_s),
        ("--timeout-s", a.timeout_s),
    ] {
        anyhow::ensure!(
            seconds.is_finite() && seconds > 0.0,
            "{flag} must be positive"
        );
    }
    anyhow::ensure!(
        (1..=64).contains(&a.workers),
        "--worker-processes must be 1 to 64"
    );
    let scenes = a.batch.scenes.0.len() * a.batch.start.0.len();
    // Each restart and drain needs at least a round of shards across the workers while the
    // batch runs; a batch with fewer ends before them, so it is refused before any process
    // starts (a lower bound: a batch longer than this can still end too soon, and says so).
    let most_shards =
        scenes as u64 * (1u64 << a.batch.agents.min(24)).div_ceil(a.shard_size.max(1));
    let needed = (u64::from(a.restarts) + u64::from(a.rolling_drains) + 1) * u64::from(a.workers);
    anyhow::ensure!(
        most_shards >= needed,
        "{scenes} window(s) of at most {most_shards} shards are too few for {} coordinator \
         restarts and {} rolling drains among {} workers (at least {needed} shards): pass more \
         windows, e.g. `--start 0-29 --agents 6 --allow-fewer --steps 30` (the light run of the \
         test suite), or the full run of docs/OPERATIONS.md",
        a.restarts,
        a.rolling_drains,
        a.workers
    );
    let (dir, temp) = match &a.dir {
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
    // The synthetic default in the run's folder: the coordinator process reads it there.
    let data = crate::common::dataset(a.batch.data.as_deref(), Some(&dir.join("synth.zarr")))?;
    let data_path = std::path::absolute(data.path())?;
    let request = a.batch.request_on(&data_path);
    let cfg = ChaosConfig {
        exe: std::env::current_exe().context("finding this executable")?,
        dir,
        dataset_root: data_path,
        workers: a.workers,
        kill_every: Duration::from_secs_f64(a.kill_every_s),
        restarts: a.restarts,
        rolling_drains: a.rolling_drains,
        max_attempts: a.max_attempts,
        seed: a.seed,
        timeout: Duration::from_secs_f64(a.timeout_s),
        lease: Duration::from_secs_f64(a.lease_s),
        shard_size: a.shard_size,
        register_checkpoint: a.register_checkpoint.clone(),
        worker_args: a.worker.to_args(),
        threads: a.worker.threads,
        unroll_batch: a.worker.batch,
    };
    if scenes < 100 {
        eprintln!("chaos: {scenes} scenes (a light run; the full check uses 100 or more)");
    }
    eprintln!(
        "chaos: {scenes} scenes, {} worker processes, seed {}",
        a.workers, a.seed
    );
    let outcome = runtime()?.block_on(drfsearch_harness::chaos::run(&cfg, request, |e| {
        eprintln!("chaos: {e}")
    }));
    let outcome = outcome.map_err(anyhow::Error::from).and_then(|report| {
        print!("{report}");
        Ok(report.verdict()?)
    });
    if outcome.is_err()
        && let Some(t) = temp
    {
        let kept = t.keep();
        eprintln!("chaos: logs and database kept in {}", kept.display());
    }
    outcome
}
