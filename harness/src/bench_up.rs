//! The distributed overhead figure in one run (`drfsearch bench-up`). The same batch is
//! searched by the embedded service ([`crate::Embedded`]: coordinator + N workers on loopback,
//! a fresh SQLite file each time) for every N asked for, then in process on one thread (each
//! scene's whole range, inputs decoded from the coordinator's own leases), and the results of
//! every run are checked bit for bit against the in-process ones. The report holds the times,
//! the ratios (the N-worker speed-up over 1 worker and over the in-process thread) and the
//! worlds each search stepped: with a scene leased whole (the default) the distributed search
//! steps exactly the in-process one's.
//!
//! With `repeat` R the configurations take turns (the first worker count, in process, the
//! other worker counts, then again), so a machine whose load swings affects each alike; the
//! best time of each counts.
//!
//! A distributed time runs from SubmitBatch to the WatchBatch event that ends the batch, with
//! the workers started just before the submit (as `up --submit` does): it includes
//! registration, the policy download, every lease round trip and result write.
//!
//! With `side_by_side`, each turn also runs two in-process searches at once, one thread each
//! (what two workers' unrolls do on one machine): how much slower each is than one alone
//! bounds what N workers can gain on this machine whatever the service does.

use std::fmt;
use std::path::PathBuf;
use std::time::Instant;

use std::sync::Arc;

use drfsearch_coordinator::{BatchId, Coordinator};
use drfsearch_proto::v1 as pb;
use drfsearch_sim::search::CombinationResult;
use drfsearch_worker::service::WorkerConfig;

use crate::embedded::Setup;
use crate::{Embedded, InProcess, compare, in_process, loopback, stored_results};

/// Why a bench run could not be carried out, or found results that differ.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{what}: {status}")]
    Rpc {
        what: &'static str,
        status: Box<tonic::Status>,
    },
    #[error("the batch ended {0}")]
    Batch(String),
    #[error("{workers} worker(s): {what}")]
    Differs { workers: u32, what: String },
    #[error("creating a temp folder: {0}")]
    TempDir(std::io::Error),
    #[error(transparent)]
    Reference(#[from] crate::Error),
    #[error(transparent)]
    Embedded(#[from] crate::embedded::Error),
}

/// A bench run's settings.
#[derive(Debug, Clone)]
pub struct BenchUpConfig {
    /// Worker counts to time, in this order.
    pub worker_counts: Vec<u32>,
    /// Times each configuration is run, in turns (the best time counts).
    pub repeat: u32,
    /// The workers' settings (their coordinator is the embedded one).
    pub worker: WorkerConfig,
    /// Each run's fresh coordinator: its configuration and the policies it registers.
    pub setup: Setup,
    /// Also time two in-process searches running at once, each turn.
    pub side_by_side: bool,
}

/// One configuration's best time and the work of its runs.
#[derive(Debug, Clone)]
pub struct Timed {
    pub workers: u32,
    pub best: f64,
    pub worlds_stepped: u64,
    pub combination_steps: u64,
}

/// One run, as it ends (the CLI prints each on stderr).
#[derive(Debug, Clone)]
pub enum Event {
    Distributed {
        workers: u32,
        run: u32,
        seconds: f64,
        worlds_stepped: u64,
    },
    InProcess {
        run: u32,
        seconds: f64,
        worlds_stepped: u64,
    },
    /// Two in-process searches at once: each one's unroll seconds.
    SideBySide { run: u32, seconds: [f64; 2] },
}

impl fmt::Display for Event {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Event::Distributed {
                workers,
                run,
                seconds,
                worlds_stepped,
            } => write!(
                f,
                "{workers} worker(s), run {run}: {seconds:.3} s, {worlds_stepped} worlds stepped"
            ),
            Event::InProcess {
                run,
                seconds,
                worlds_stepped,
            } => write!(
                f,
                "in process, run {run}: {seconds:.3} s, {worlds_stepped} worlds stepped"
            ),
            Event::SideBySide { run, seconds } => write!(
                f,
                "two in-process searches at once, run {run}: {:.3} s and {:.3} s",
                seconds[0], seconds[1]
            ),
        }
    }
}

/// Every configuration's best time beside the in-process search's; every run's results were
/// bit-identical to it.
#[derive(Debug)]
pub struct Report {
    pub scenes: usize,
    pub combinations: usize,
    pub combination_steps: u64,
    /// The in-process search's best time and the worlds it stepped.
    pub in_process: f64,
    pub worlds_stepped: u64,
    pub timed: Vec<Timed>,
    /// Two in-process searches at once (`side_by_side`): the best turn's mean of their
    /// seconds.
    pub side_by_side: Option<f64>,
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "in process, 1 thread: {:.3} s, {} worlds stepped",
            self.in_process, self.worlds_stepped
        )?;
        let one = self.timed.iter().find(|t| t.workers == 1).map(|t| t.best);
        for t in &self.timed {
            let speedup = one.map_or(String::new(), |o| {
                format!(", {:.2}x faster than 1 worker", o / t.best)
            });
            let worlds = if t.worlds_stepped == self.worlds_stepped {
                "the same worlds as in process".to_string()
            } else {
                format!(
                    "{} worlds stepped, {:.2}x the in-process search's",
                    t.worlds_stepped,
                    t.worlds_stepped as f64 / self.worlds_stepped.max(1) as f64
                )
            };
            writeln!(
                f,
                "up --workers {}: {:.3} s ({:.2}x the in-process time, {:.2}x faster than \
                 it{speedup}); {worlds}",
                t.workers,
                t.best,
                t.best / self.in_process,
                self.in_process / t.best,
            )?;
        }
        if let Some(pair) = self.side_by_side {
            let slower = pair / self.in_process;
            writeln!(
                f,
                "two in-process searches at once, one thread each: {pair:.3} s each ({slower:.2}x \
                 one alone): 2 workers are at most {:.2}x faster than one thread here",
                2.0 / slower
            )?;
        }
        writeln!(
            f,
            "results: every run bit-identical to the in-process search"
        )
    }
}

/// One embedded run's outcome.
struct Run {
    secs: f64,
    results: Vec<Vec<CombinationResult>>,
    /// The batch's progress when it ended (the worlds its shards stepped).
    progress: pb::BatchProgress,
}

/// Times `request` on every configuration of `cfg`; `on_event` hears of each run as it ends.
pub async fn run(
    cfg: &BenchUpConfig,
    request: &pb::SubmitBatchRequest,
    mut on_event: impl FnMut(&Event),
) -> Result<Report, Error> {
    let dir = tempfile::tempdir().map_err(Error::TempDir)?;
    let mut timed: Vec<Timed> = Vec::new();
    let mut inproc: Option<InProcess> = None;
    let mut inproc_best = f64::INFINITY;
    let mut pair_best: Option<f64> = None;
    for rep in 0..cfg.repeat.max(1) {
        for (k, &n) in cfg.worker_counts.iter().enumerate() {
            let db = dir.path().join(format!("bench-{n}-{rep}.db"));
            // The in-process search runs after the first configuration of each turn, on the
            // coordinator that configuration used.
            let (r, baseline, pair) = embedded(cfg, request, n, db, k == 0).await?;
            on_event(&Event::Distributed {
                workers: n,
                run: rep + 1,
                seconds: r.secs,
                worlds_stepped: r.progress.worlds_stepped,
            });
            if let Some(b) = baseline {
                on_event(&Event::InProcess {
                    run: rep + 1,
                    seconds: b.seconds,
                    worlds_stepped: b.worlds_stepped,
                });
                inproc_best = inproc_best.min(b.seconds);
                inproc = Some(b);
            }
            if let Some(seconds) = pair {
                on_event(&Event::SideBySide {
                    run: rep + 1,
                    seconds,
                });
                let mean = (seconds[0] + seconds[1]) / 2.0;
                pair_best = Some(pair_best.map_or(mean, |b| b.min(mean)));
            }
            let reference = inproc
                .as_ref()
                .expect("the first configuration of every turn searches in process");
            let check = compare(&r.results, &reference.results);
            if !check.is_exact() {
                return Err(Error::Differs {
                    workers: n,
                    what: format!("results differ from the in-process search: {check:?}"),
                });
            }
            if r.progress.combination_steps != reference.combination_steps {
                return Err(Error::Differs {
                    workers: n,
                    what: format!(
                        "{} combination steps reported, the in-process search {}",
                        r.progress.combination_steps, reference.combination_steps
                    ),
                });
            }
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
    let reference =
        inproc.ok_or_else(|| Error::Batch("before any run: no worker counts".into()))?;
    Ok(Report {
        scenes: reference.results.len(),
        combinations: reference.results.iter().map(Vec::len).sum(),
        combination_steps: reference.combination_steps,
        in_process: inproc_best,
        worlds_stepped: reference.worlds_stepped,
        timed,
        side_by_side: pair_best,
    })
}

/// Starts the embedded service with `n` workers on a fresh database, searches the batch and
/// stops it. With `inproc`, also searches the same scenes in process (after the distributed
/// run, on this thread) and returns that search, and with `cfg.side_by_side` then two such
/// searches at once (their seconds).
async fn embedded(
    cfg: &BenchUpConfig,
    request: &pb::SubmitBatchRequest,
    n: u32,
    db: PathBuf,
    inproc: bool,
) -> Result<(Run, Option<InProcess>, Option<[f64; 2]>), Error> {
    let coordinator = crate::embedded::open(&db, &cfg.setup).await?;
    let mut embedded = Embedded::start(coordinator, 0, &cfg.worker, n, "bench-worker").await?;
    let (c, url) = (embedded.coordinator.clone(), embedded.url.clone());
    let mut client = loopback::search_client(&url).await?;
    let rpc = |what| {
        move |s| Error::Rpc {
            what,
            status: Box::new(s),
        }
    };
    let started = Instant::now();
    let batch = client
        .submit_batch(request.clone())
        .await
        .map_err(rpc("submitting the batch"))?
        .into_inner();
    let mut events = client
        .watch_batch(pb::WatchBatchRequest {
            batch_id: batch.batch_id.clone(),
        })
        .await
        .map_err(rpc("watching the batch"))?
        .into_inner();
    let mut ended: Option<pb::BatchSummary> = None;
    while let Some(e) = events.message().await.map_err(rpc("watching the batch"))? {
        if e.finished {
            ended = e.batch;
            break;
        }
    }
    let secs = started.elapsed().as_secs_f64();
    let summary = ended.ok_or_else(|| Error::Batch("without its last event".into()))?;
    if summary.status != pb::BatchStatus::Succeeded as i32 {
        return Err(Error::Batch(format!(
            "{:?}: {}",
            pb::BatchStatus::try_from(summary.status).unwrap_or_default(),
            summary.error
        )));
    }
    embedded.stop_workers().await;
    let id = BatchId(batch.batch_id);
    let results = stored_results(&c, &id).await?;
    let baseline = if inproc {
        Some(in_process(&c, &id, &url, cfg.worker.threads, cfg.worker.batch).await?)
    } else {
        None
    };
    let pair = if inproc && cfg.side_by_side {
        Some(side_by_side(&c, &id, &url, cfg.worker.threads, cfg.worker.batch).await?)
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
        pair,
    ))
}

/// Two in-process searches of the batch at once, each on a thread of its own; their unroll
/// seconds.
async fn side_by_side(
    c: &Arc<Coordinator>,
    id: &BatchId,
    url: &str,
    threads: usize,
    batch: usize,
) -> Result<[f64; 2], Error> {
    let search = || {
        let (c, id, url) = (c.clone(), id.clone(), url.to_owned());
        tokio::spawn(async move { in_process(&c, &id, &url, threads, batch).await })
    };
    let (a, b) = (search(), search());
    let joined = |r: Result<Result<InProcess, crate::Error>, tokio::task::JoinError>| {
        r.map_err(|e| Error::Batch(format!("an in-process search failed: {e}")))?
            .map(|s| s.seconds)
            .map_err(Error::from)
    };
    Ok([joined(a.await)?, joined(b.await)?])
}
