//! `drfsearch bench-up`: the distributed overhead figure in one run
//! (`drfsearch_harness::bench_up`: the batch searched by `up`'s embedded service for every
//! worker count asked for and in process on one thread, every run checked bit for bit against
//! the in-process one). The flags map onto `BenchUpConfig`; the report is printed as is.

use std::path::PathBuf;

use drfsearch_harness::bench_up::BenchUpConfig;
use drfsearch_worker::service::WorkerConfig;

use crate::cmd::client::runtime;
use crate::cmd::submit::{BatchArgs, IndexList, parse_list};
use crate::cmd::worker::WorkerOptions;
use drfsearch_coordinator::flags::{CoordinatorConfigArgs, LOOPBACK_IDLE_POLL};

/// `drfsearch bench-up`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Worker counts to time, e.g. `1,2`.
    #[arg(long = "worker-counts", default_value = "1,2", value_parser = parse_list, env = "DRFSEARCH_BENCH_WORKER_COUNTS")]
    pub worker_counts: IndexList,
    /// Most combinations per shard (unset: the coordinator's default, a scene per lease).
    #[arg(long, env = "DRFSEARCH_SHARD_SIZE")]
    pub shard_size: Option<u64>,
    /// Wait the coordinator suggests to idle workers (milliseconds), as `up --idle-poll-ms`.
    #[arg(long, default_value_t = 50, env = "DRFSEARCH_IDLE_POLL_MS")]
    pub idle_poll_ms: u64,
    /// Times each configuration is run, in turns (the best time counts; the machine is noisy).
    #[arg(long, default_value_t = 1, env = "DRFSEARCH_BENCH_REPEAT")]
    pub repeat: u32,
    /// Also register this trained checkpoint folder as `il-<manifest version>` (search it
    /// with `--policy il-...`), as `up --register-checkpoint` does.
    #[arg(long, env = "DRFSEARCH_REGISTER_CHECKPOINT")]
    pub register_checkpoint: Option<PathBuf>,
    /// Also time two in-process searches at once, one thread each, every turn: how much two
    /// unrolls side by side slow each other on this machine (the bound on what 2 workers gain).
    #[arg(long, env = "DRFSEARCH_BENCH_SIDE_BY_SIDE")]
    pub side_by_side: bool,
    #[command(flatten)]
    pub worker: WorkerOptions,
    #[command(flatten)]
    pub batch: BatchArgs,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let data = crate::common::dataset(a.batch.data.as_deref(), None)?;
    let data_path = std::path::absolute(data.path())?;
    let coordinator = CoordinatorConfigArgs {
        shard_size: a.shard_size,
        idle_poll_ms: Some(a.idle_poll_ms),
        dataset_roots: vec![data_path.clone()],
        register_checkpoint: a.register_checkpoint.clone(),
        // Each run's database is a fresh file the harness names.
        ..CoordinatorConfigArgs::defaults(PathBuf::new())
    };
    let cfg = BenchUpConfig {
        worker_counts: a.worker_counts.0.clone(),
        repeat: a.repeat,
        worker: a
            .worker
            .config(&WorkerConfig::default().coordinator, None)?,
        setup: drfsearch_harness::serve::setup(&coordinator, LOOPBACK_IDLE_POLL)?,
        side_by_side: a.side_by_side,
    };
    let request = a.batch.request_on(&data_path);
    let report = runtime()?.block_on(drfsearch_harness::bench_up::run(&cfg, &request, |e| {
        eprintln!("{e}")
    }))?;
    println!(
        "batch: {} scenes, {} combinations ({} combination steps), {}, policy {}",
        report.scenes,
        report.combinations,
        report.combination_steps,
        a.shard_size
            .map_or("a scene per lease".to_string(), |s| format!(
                "at most {s} combinations per lease"
            )),
        a.batch.policy_version
    );
    print!("{report}");
    Ok(())
}
