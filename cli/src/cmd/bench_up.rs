//! `drfsearch bench-up`: the distributed overhead figure in one run. The same batch is
//! searched by `up`'s embedded service (coordinator + N workers on loopback, a fresh SQLite
//! file each time) for every N asked for, then in process on one thread (`run_shard` over each
//! scene's whole range, inputs decoded from the coordinator's own leases), and the results of
//! every run are checked bit for bit against the in-process ones. It prints the times and the
//! ratios: the N-worker speed-up over 1 worker and each run's overhead over in-process.
//!
//! A distributed time runs from SubmitBatch to the WatchBatch event that ends the batch, with
//! the workers started just before the submit (as `up --submit` does): it includes
//! registration, the policy download, every lease round trip and result write.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use drfsearch_coordinator::BatchId;
use drfsearch_proto::v1 as pb;
use drfsearch_sim::search::CombinationResult;

use crate::cmd::client::{connect, runtime, status};
use crate::cmd::reference;
use crate::cmd::serve::{CoordinatorConfigArgs, Embedded};
use crate::cmd::submit::{BatchArgs, IndexList, parse_list};
use crate::cmd::worker::WorkerOptions;

/// `drfsearch bench-up`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Worker counts to time, e.g. `1,2`.
    #[arg(long = "worker-counts", default_value = "1,2", value_parser = parse_list, env = "DRFSEARCH_BENCH_WORKER_COUNTS")]
    pub worker_counts: IndexList,
    /// Combinations per shard.
    #[arg(long, default_value_t = 64, env = "DRFSEARCH_SHARD_SIZE")]
    pub shard_size: u64,
    /// Wait the coordinator suggests to idle workers (milliseconds), as `up --idle-poll-ms`.
    #[arg(long, default_value_t = 50, env = "DRFSEARCH_IDLE_POLL_MS")]
    pub idle_poll_ms: u64,
    /// Times each configuration is run (the best time counts; the machine is noisy).
    #[arg(long, default_value_t = 1, env = "DRFSEARCH_BENCH_REPEAT")]
    pub repeat: u32,
    #[command(flatten)]
    pub worker: WorkerOptions,
    #[command(flatten)]
    pub batch: BatchArgs,
}

/// One embedded run's outcome.
struct Run {
    secs: f64,
    results: Vec<Vec<CombinationResult>>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let dir = tempfile::tempdir().context("creating a temp folder")?;
    runtime()?.block_on(async move {
        let mut times: Vec<(u32, f64)> = Vec::new();
        let mut reference: Option<Vec<Vec<CombinationResult>>> = None;
        let mut inproc = f64::INFINITY;
        for &n in &a.worker_counts.0 {
            let mut best = f64::INFINITY;
            for rep in 0..a.repeat.max(1) {
                let db = dir.path().join(format!("bench-{n}-{rep}.db"));
                let want_inproc = reference.is_none();
                let (r, baseline) = embedded(&a, n, &db, want_inproc).await?;
                eprintln!("{n} worker(s), run {}: {:.3} s", rep + 1, r.secs);
                best = best.min(r.secs);
                if let Some((secs, results)) = baseline {
                    inproc = inproc.min(secs);
                    reference = Some(results);
                }
                let reference = reference.as_ref().context("no in-process reference")?;
                anyhow::ensure!(
                    &r.results == reference,
                    "{n} worker(s): results differ from the in-process search"
                );
            }
            times.push((n, best));
        }
        let combos: usize = reference.iter().flatten().map(Vec::len).sum();
        println!(
            "batch: {} scenes, {combos} combinations, shard size {}, policy {}",
            reference.as_ref().map_or(0, Vec::len),
            a.shard_size,
            a.batch.policy_version
        );
        println!("in process, 1 thread: {inproc:.3} s");
        let one = times.iter().find(|(n, _)| *n == 1).map(|(_, t)| *t);
        for (n, t) in &times {
            let speedup = one.map_or(String::new(), |o| format!(", {:.2}x of 1 worker", o / t));
            println!(
                "up --workers {n}: {t:.3} s ({:.2}x the in-process time{speedup})",
                t / inproc
            );
        }
        println!("results: every run bit-identical to the in-process search");
        Ok(())
    })
}

/// Starts `up`'s embedded service with `n` workers on a fresh database, searches the batch and
/// stops it. With `inproc`, also searches the same scenes in process (after the distributed
/// run, on this thread) and returns that time and its results.
async fn embedded(
    a: &Args,
    n: u32,
    db: &Path,
    inproc: bool,
) -> anyhow::Result<(Run, Option<(f64, Vec<Vec<CombinationResult>>)>)> {
    let cfg = CoordinatorConfigArgs {
        shard_size: a.shard_size,
        idle_poll_ms: Some(a.idle_poll_ms),
        dataset_roots: vec![a.batch.data_path()?],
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
    let results = reference::stored_results(&c, &id).await?;
    let baseline = if inproc {
        Some(reference::in_process(&c, &id, &url, &a.worker).await?)
    } else {
        None
    };
    drop(c);
    embedded.stop().await?;
    Ok((Run { secs, results }, baseline))
}
