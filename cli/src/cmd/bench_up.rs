//! `drfsearch bench-up`: the distributed overhead figure in one run. The same batch is
//! searched by `up`'s embedded service (coordinator + N workers on loopback, a fresh SQLite
//! file each time) for every N asked for, then in process on one thread (`run_shard` over each
//! scene's whole range, inputs decoded from the coordinator's own leases), and the results of
//! every run are checked bit for bit against the in-process ones. It prints the times, the
//! ratios (the N-worker speed-up over 1 worker and over the in-process thread) and the worlds
//! each search stepped: with a scene leased whole (the default) the distributed search steps
//! exactly the in-process one's.
//!
//! With `--repeat R` the configurations take turns (the first worker count, in process, the
//! other worker counts, then again), so a machine whose load swings affects each alike; the
//! best time of each counts.
//!
//! A distributed time runs from SubmitBatch to the WatchBatch event that ends the batch, with
//! the workers started just before the submit (as `up --submit` does): it includes
//! registration, the policy download, every lease round trip and result write.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use drfsearch_coordinator::BatchId;
use drfsearch_harness::{InProcess, compare, in_process, stored_results};
use drfsearch_proto::v1 as pb;
use drfsearch_sim::search::CombinationResult;

use crate::cmd::client::{connect, runtime, status};
use crate::cmd::serve::{CoordinatorConfigArgs, Embedded};
use crate::cmd::submit::{BatchArgs, IndexList, parse_list};
use crate::cmd::worker::WorkerOptions;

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
    #[command(flatten)]
    pub worker: WorkerOptions,
    #[command(flatten)]
    pub batch: BatchArgs,
}

/// One embedded run's outcome.
struct Run {
    secs: f64,
    results: Vec<Vec<CombinationResult>>,
    /// The batch's progress when it ended (the worlds its shards stepped).
    progress: pb::BatchProgress,
}

/// The best time of one configuration and the work of its runs.
struct Timed {
    workers: u32,
    best: f64,
    worlds_stepped: u64,
    combination_steps: u64,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let dir = tempfile::tempdir().context("creating a temp folder")?;
    runtime()?.block_on(async move {
        let mut timed: Vec<Timed> = Vec::new();
        let mut inproc: Option<InProcess> = None;
        let mut inproc_best = f64::INFINITY;
        for rep in 0..a.repeat.max(1) {
            for (k, &n) in a.worker_counts.0.iter().enumerate() {
                let db = dir.path().join(format!("bench-{n}-{rep}.db"));
                // The in-process search runs after the first configuration of each turn, on the
                // coordinator that configuration used.
                let (r, baseline) = embedded(&a, n, &db, k == 0).await?;
                eprintln!(
                    "{n} worker(s), run {}: {:.3} s, {} worlds stepped",
                    rep + 1,
                    r.secs,
                    r.progress.worlds_stepped
                );
                if let Some(b) = baseline {
                    eprintln!(
                        "in process, run {}: {:.3} s, {} worlds stepped",
                        rep + 1,
                        b.seconds,
                        b.worlds_stepped
                    );
                    inproc_best = inproc_best.min(b.seconds);
                    inproc = Some(b);
                }
                let reference = inproc.as_ref().context("no in-process reference")?;
                let check = compare(&r.results, &reference.results);
                anyhow::ensure!(
                    check.is_exact(),
                    "{n} worker(s): results differ from the in-process search: {check:?}"
                );
                match timed.iter_mut().find(|t| t.workers == n) {
                    Some(t) => t.best = t.best.min(r.secs),
                    None => timed.push(Timed {
                        workers: n,
                        best: r.secs,
                        worlds_stepped: r.progress.worlds_stepped,
                        combination_steps: r.progress.combination_steps,
                    }),
                }
            }
        }
        let reference = inproc.context("no in-process reference")?;
        let combos: usize = reference.results.iter().map(Vec::len).sum();
        println!(
            "batch: {} scenes, {combos} combinations ({} combination steps), {}, policy {}",
            reference.results.len(),
            reference.combination_steps,
            a.shard_size
                .map_or("a scene per lease".to_string(), |s| format!(
                    "at most {s} combinations per lease"
                )),
            a.batch.policy_version
        );
        println!(
            "in process, 1 thread: {inproc_best:.3} s, {} worlds stepped",
            reference.worlds_stepped
        );
        let one = timed.iter().find(|t| t.workers == 1).map(|t| t.best);
        for t in &timed {
            let speedup = one.map_or(String::new(), |o| {
                format!(", {:.2}x faster than 1 worker", o / t.best)
            });
            let worlds = if t.worlds_stepped == reference.worlds_stepped {
                "the same worlds as in process".to_string()
            } else {
                format!(
                    "{} worlds stepped, {:.2}x the in-process search's",
                    t.worlds_stepped,
                    t.worlds_stepped as f64 / reference.worlds_stepped.max(1) as f64
                )
            };
            println!(
                "up --workers {}: {:.3} s ({:.2}x the in-process time, {:.2}x faster than it{speedup}); {worlds}",
                t.workers,
                t.best,
                t.best / inproc_best,
                inproc_best / t.best,
            );
            anyhow::ensure!(
                t.combination_steps == reference.combination_steps,
                "{} worker(s) reported {} combination steps, the in-process search {}",
                t.workers,
                t.combination_steps,
                reference.combination_steps
            );
        }
        println!("results: every run bit-identical to the in-process search");
        Ok(())
    })
}

/// Starts `up`'s embedded service with `n` workers on a fresh database, searches the batch and
/// stops it. With `inproc`, also searches the same scenes in process (after the distributed
/// run, on this thread) and returns that search.
async fn embedded(
    a: &Args,
    n: u32,
    db: &Path,
    inproc: bool,
) -> anyhow::Result<(Run, Option<InProcess>)> {
    let cfg = CoordinatorConfigArgs {
        shard_size: a.shard_size,
        idle_poll_ms: Some(a.idle_poll_ms),
        dataset_roots: vec![a.batch.data_path()?],
        register_checkpoint: a.register_checkpoint.clone(),
        ..CoordinatorConfigArgs::defaults(db.to_path_buf())
    };
    let mut embedded = Embedded::start(&cfg, 0, &a.worker, n, "bench-worker").await?;
    let (c, url) = (embedded.coordinator.clone(), embedded.url.clone());
    let mut client = connect(&url).await?;
    let started = Instant::now();
    let batch = client
        .submit_batch(a.batch.request()?)
        .await
        .map_err(|s| status("submitting the batch", s))?
        .into_inner();
    let mut events = client
        .watch_batch(pb::WatchBatchRequest {
            batch_id: batch.batch_id.clone(),
        })
        .await
        .map_err(|s| status("watching the batch", s))?
        .into_inner();
    let mut ended: Option<pb::BatchSummary> = None;
    while let Some(e) = events
        .message()
        .await
        .map_err(|s| status("watching the batch", s))?
    {
        if e.finished {
            ended = e.batch;
            break;
        }
    }
    let secs = started.elapsed().as_secs_f64();
    let summary = ended.context("the batch stream ended early")?;
    anyhow::ensure!(
        summary.status == pb::BatchStatus::Succeeded as i32,
        "the batch ended {:?}",
        pb::BatchStatus::try_from(summary.status)
    );
    embedded.stop_workers().await;
    let id = BatchId(batch.batch_id);
    let results = stored_results(&c, &id).await?;
    let baseline = if inproc {
        Some(in_process(&c, &id, &url, a.worker.threads, a.worker.batch).await?)
    } else {
        None
    };
    drop(c);
    embedded.stop().await?;
    let progress = summary.progress.unwrap_or_default();
    Ok((
        Run {
            secs,
            results,
            progress,
        },
        baseline,
    ))
}
