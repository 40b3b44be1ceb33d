//! The service's crash safety checked end to end, bounded and on loopback (`drfsearch chaos`).
//!
//! A coordinator (with its default `max_attempts` unless the config says otherwise) and N
//! search workers run as separate processes of the `drfsearch` binary (its `coordinator` and
//! `worker` subcommands) on a fresh SQLite file. One batch is submitted; while it runs, every
//! few seconds a random worker is either killed with SIGKILL (and started again at once) or
//! frozen with SIGSTOP for twice the lease duration and then let go on (its lease is granted to
//! another worker meanwhile, so what it reports afterwards is stale and must be ignored). As the
//! batch passes evenly spaced fractions of its combinations, a worker is killed and another
//! frozen (so that every run deals both while work is in flight, however fast the batch goes
//! against the clock of the random blows), the coordinator is stopped (SIGKILL and SIGTERM in
//! turn) and started again on the same database and port, and then every worker is drained in
//! turn (SIGTERM, as a rolling deploy or a scale-down does, then a new process in its place).
//!
//! When the batch ends, every process is stopped and the database is opened in this process
//! and checked, with checks that can fail ([`Report::verdict`]): the batch succeeded; every
//! shard is done, never past the coordinator's attempt limit, and its stored rows cover exactly
//! its range and name it; every (scene, combination) of the in-process search of the same scenes
//! is stored, none other, and each result is bit-identical to the in-process one
//! ([`crate::reference::same_bits`]: 0.0 and -0.0 differ, as neither `==` on floats nor the prost encoding
//! alone would say). Stale reports are read from the coordinators'
//! `drfsearch_stale_reports_total`. The schedule of blows comes from the seed; every process's
//! log is kept in the run's folder.

mod cluster;

use std::fmt;
use std::net::Ipv4Addr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use drfsearch_coordinator::store::leases::LeaseAudit;
use drfsearch_coordinator::{BatchId, Config, Coordinator};
use drfsearch_proto::v1 as pb;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio_util::sync::CancellationToken;

use crate::{Comparison, compare, in_process, lease_audit, loopback, stored_results};
use cluster::{Cluster, free_port};

/// Why a chaos run could not be carried out, or what it found broken.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{what}: {source}")]
    Io {
        what: String,
        source: std::io::Error,
    },
    /// A process of the cluster misbehaved (exited, did not serve, did not drain).
    #[error("{0}")]
    Process(String),
    /// The batch did not end as the run needs (stuck, failed, too short for the blows).
    #[error("{0} (database and logs in {1})")]
    Batch(String, PathBuf),
    /// The checks of the stored outcome failed.
    #[error("{0} (database and logs in {1})")]
    Check(String, PathBuf),
    #[error("{what}: {status}")]
    Rpc {
        what: &'static str,
        status: Box<tonic::Status>,
    },
    #[error(transparent)]
    Reference(#[from] crate::Error),
    #[error(transparent)]
    Coordinator(#[from] drfsearch_coordinator::Error),
    #[error(transparent)]
    Embedded(#[from] crate::embedded::Error),
}

impl Error {
    fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> Error {
        let what = what.into();
        move |source| Error::Io { what, source }
    }
}

/// A chaos run's settings.
#[derive(Debug, Clone)]
pub struct ChaosConfig {
    /// The `drfsearch` executable whose `coordinator` and `worker` subcommands are the cluster.
    pub exe: PathBuf,
    /// Folder for the database and every process's log.
    pub dir: PathBuf,
    /// The batch's dataset, the coordinators' dataset root.
    pub dataset_root: PathBuf,
    /// Search worker processes (1 to 64).
    pub workers: u32,
    /// Mean gap between two blows to a random worker (each gap drawn from half to one and a
    /// half times this).
    pub kill_every: Duration,
    /// Coordinator restarts, as the batch passes 1/(N+1), 2/(N+1), ... of its combinations.
    pub restarts: u32,
    /// Rolling drains of every worker in turn, after the restarts.
    pub rolling_drains: u32,
    /// The coordinator's `max_attempts`.
    pub max_attempts: u32,
    /// Seed of the blows (which worker, when, kill or freeze).
    pub seed: u64,
    /// The run fails as stuck if the batch has not ended after this.
    pub timeout: Duration,
    /// The coordinator's lease duration.
    pub lease: Duration,
    /// Combinations per shard.
    pub shard_size: u64,
    /// A trained checkpoint the coordinator registers, to search with an IL ego.
    pub register_checkpoint: Option<PathBuf>,
    /// `drfsearch worker` flags of every worker process (besides its coordinator, name and
    /// policy cache, which the run chooses).
    pub worker_args: Vec<String>,
    /// The in-process reference's forward-pass threads and unroll batch (the workers').
    pub threads: usize,
    pub unroll_batch: usize,
}

impl ChaosConfig {
    fn validate(&self) -> Result<(), Error> {
        let bad = |m: &str| Err(Error::Process(m.to_string()));
        if self.kill_every.is_zero() {
            return bad("the gap between blows to workers must be positive");
        }
        if !(1..=64).contains(&self.workers) {
            return bad("the worker processes must be 1 to 64");
        }
        if self.lease.is_zero() {
            return bad("the lease duration must be positive");
        }
        Ok(())
    }
}

/// What happened during a run.
#[derive(Debug, Default, Clone, Copy)]
pub struct Tally {
    pub worker_kills: u32,
    pub worker_freezes: u32,
    pub coordinator_restarts: u32,
    pub rolling_drains: u32,
    /// Workers stopped by SIGTERM (drained) over all rolling drains.
    pub drained: u32,
}

/// What the run reports while it goes (the CLI prints each on stderr).
#[derive(Debug, Clone)]
pub enum Event {
    Submitted {
        batch: String,
        combinations: u64,
        url: String,
    },
    CoordinatorStop {
        at: f64,
        done: u64,
        total: u64,
        graceful: bool,
        nth: u32,
        of: u32,
    },
    RollingDrain {
        at: f64,
        done: u64,
        total: u64,
        nth: u32,
        of: u32,
    },
    /// A scheduled worker blow: SIGKILL (and a new process), or SIGSTOP for `freeze`.
    WorkerBlow {
        at: f64,
        done: u64,
        total: u64,
        worker: usize,
        freeze: Option<Duration>,
    },
    Progress {
        at: f64,
        done: u64,
        total: u64,
        tally: Tally,
    },
}

impl fmt::Display for Event {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Event::Submitted {
                batch,
                combinations,
                url,
            } => write!(f, "batch {batch} ({combinations} combinations) on {url}"),
            Event::CoordinatorStop {
                at,
                done,
                total,
                graceful,
                nth,
                of,
            } => write!(
                f,
                "{at:6.1} s  {done}/{total} combinations: {} the coordinator ({nth} of {of})",
                if *graceful { "SIGTERM" } else { "SIGKILL" }
            ),
            Event::RollingDrain {
                at,
                done,
                total,
                nth,
                of,
            } => write!(
                f,
                "{at:6.1} s  {done}/{total} combinations: rolling drain {nth} of {of}"
            ),
            Event::WorkerBlow {
                at,
                done,
                total,
                worker,
                freeze,
            } => match freeze {
                Some(d) => write!(
                    f,
                    "{at:6.1} s  {done}/{total} combinations: SIGSTOP worker {worker} for {:.1} s",
                    d.as_secs_f64()
                ),
                None => write!(
                    f,
                    "{at:6.1} s  {done}/{total} combinations: SIGKILL worker {worker}, a new one \
                     in its place"
                ),
            },
            Event::Progress {
                at,
                done,
                total,
                tally,
            } => write!(
                f,
                "{at:6.1} s  {done}/{total} combinations, {} worker kills, {} freezes, {} \
                 coordinator restarts",
                tally.worker_kills, tally.worker_freezes, tally.coordinator_restarts
            ),
        }
    }
}

/// A finished run: what was dealt and what the database holds.
#[derive(Debug)]
pub struct Report {
    pub batch: String,
    pub seconds: f64,
    pub scenes: usize,
    pub combinations: u64,
    pub workers: u32,
    pub seed: u64,
    pub max_attempts: u32,
    pub tally: Tally,
    /// Stale reports ignored, summed over the coordinator processes.
    pub stale: u64,
    pub shards: LeaseAudit,
    pub check: Comparison,
    dir: PathBuf,
}

impl Report {
    /// Every shard done within the attempt limit and its rows exactly its range, every result
    /// stored once and bit-identical to the in-process search.
    pub fn verdict(&self) -> Result<(), Error> {
        let s = &self.shards;
        if s.done != s.shards
            || s.most_failed_attempts > u64::from(self.max_attempts)
            || s.bad_ranges != 0
            || s.misattributed != 0
        {
            return Err(Error::Check(
                format!("shard check failed: {s:?}"),
                self.dir.clone(),
            ));
        }
        let c = &self.check;
        if !c.is_exact() {
            return Err(Error::Check(
                format!(
                    "{} lost, {} unexpected and {} differing results",
                    c.lost,
                    c.unexpected,
                    c.expected - c.equal
                ),
                self.dir.clone(),
            ));
        }
        Ok(())
    }
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (t, s, c) = (&self.tally, &self.shards, &self.check);
        writeln!(
            f,
            "chaos: batch {} succeeded in {:.1} s: {} scenes, {} combinations, {} worker \
             processes, seed {}",
            self.batch, self.seconds, self.scenes, self.combinations, self.workers, self.seed
        )?;
        writeln!(
            f,
            "  worker kills (SIGKILL): {}, worker freezes (SIGSTOP past the lease): {}, \
             coordinator restarts (SIGKILL, SIGTERM in turn): {}, rolling drains: {} ({} workers \
             drained), stale reports ignored (drfsearch_stale_reports_total): {}",
            t.worker_kills,
            t.worker_freezes,
            t.coordinator_restarts,
            t.rolling_drains,
            t.drained,
            self.stale
        )?;
        writeln!(
            f,
            "  shards: {} done of {}, leases {} ({} shards leased more than once), hand-backs (drains, \
             leases expired before any progress) {}, \
             most failed attempts of one shard {} (limit {}), shards whose rows miss or exceed \
             their range {}, rows naming another shard {}",
            s.done,
            s.shards,
            s.leases,
            s.leased_again,
            s.handed_back,
            s.most_failed_attempts,
            self.max_attempts,
            s.bad_ranges,
            s.misattributed
        )?;
        writeln!(
            f,
            "  results checked: {} of {}, bit-identical to the in-process search: {}; lost {}, \
             unexpected {}",
            c.checked, c.expected, c.equal, c.lost, c.unexpected
        )
    }
}

/// One of the blows dealt at evenly spaced fractions of the batch's combinations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Blow {
    WorkerKill,
    WorkerFreeze,
    Restart,
    Drain,
}

impl Blow {
    /// A worker kill and a freeze first (the earliest fractions, when every worker is busy),
    /// then the coordinator restarts, the rolling drains last: a drain takes seconds while the
    /// other workers go on computing, so a drain placed early can leave the later blows no
    /// work to land in.
    fn schedule(restarts: u32, drains: u32) -> Vec<Blow> {
        [Blow::WorkerKill, Blow::WorkerFreeze]
            .into_iter()
            .chain(std::iter::repeat_n(Blow::Restart, restarts as usize))
            .chain(std::iter::repeat_n(Blow::Drain, drains as usize))
            .collect()
    }
}

/// Runs `request` on a chaos cluster and checks what it stored; `on_event` hears of the submit,
/// every blow at a fraction of the batch, and progress every 5 s. The batch not ending as
/// needed is an error; the stored outcome's checks are [`Report::verdict`]'s.
pub async fn run(
    cfg: &ChaosConfig,
    request: pb::SubmitBatchRequest,
    mut on_event: impl FnMut(&Event),
) -> Result<Report, Error> {
    cfg.validate()?;
    let scenes = request.scenes.len();
    let dir = cfg.dir.clone();
    let db = dir.join("chaos.db");
    let mut cluster = Cluster::new(cfg, db.clone())?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut tally = Tally::default();
    cluster.start_coordinator().await?;
    for i in 0..cfg.workers as usize {
        cluster.start_worker(i)?;
    }
    let url = cluster.url.clone();
    let batch = loopback::search_client(&url)
        .await?
        .submit_batch(request)
        .await
        .map_err(|s| Error::Rpc {
            what: "submitting the batch",
            status: Box::new(s),
        })?
        .into_inner();
    let total = batch.total_combinations.max(1);
    on_event(&Event::Submitted {
        batch: batch.batch_id.clone(),
        combinations: batch.total_combinations,
        url: url.clone(),
    });
    let blows = Blow::schedule(cfg.restarts, cfg.rolling_drains);
    let mut fired = 0;
    let started = Instant::now();
    let deadline = started + cfg.timeout;
    let gap = |rng: &mut ChaCha8Rng| cfg.kill_every.mul_f64(rng.random_range(0.5..1.5));
    let mut next_kill = Instant::now() + gap(&mut rng);
    let mut next_report = Instant::now() + Duration::from_secs(5);
    let mut client = None;
    let ended = loop {
        if Instant::now() >= deadline {
            return Err(Error::Batch(
                format!(
                    "the batch is stuck: not ended after {:.0} s",
                    cfg.timeout.as_secs_f64()
                ),
                dir,
            ));
        }
        cluster.thaw_due()?;
        if Instant::now() >= next_kill {
            let i = rng.random_range(0..cluster.workers());
            if rng.random_bool(0.5) && !cluster.is_frozen(i) {
                cluster.freeze_worker(i, 2 * cfg.lease)?;
                tally.worker_freezes += 1;
            } else {
                kill_worker(&mut cluster, i, &mut tally).await?;
            }
            next_kill = Instant::now() + gap(&mut rng);
        }
        let Some(summary) = poll_batch(&mut client, &url, &batch.batch_id).await else {
            tokio::time::sleep(Duration::from_millis(200)).await;
            continue;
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
                Blow::WorkerKill => {
                    let worker = rng.random_range(0..cluster.workers());
                    on_event(&Event::WorkerBlow {
                        at,
                        done,
                        total,
                        worker,
                        freeze: None,
                    });
                    kill_worker(&mut cluster, worker, &mut tally).await?;
                }
                Blow::WorkerFreeze => {
                    let thawed: Vec<usize> = (0..cluster.workers())
                        .filter(|&i| !cluster.is_frozen(i))
                        .collect();
                    // None left to freeze when the random blows froze them all: this blow
                    // is theirs.
                    if let Some(&worker) = thawed.get(rng.random_range(0..thawed.len().max(1))) {
                        on_event(&Event::WorkerBlow {
                            at,
                            done,
                            total,
                            worker,
                            freeze: Some(2 * cfg.lease),
                        });
                        cluster.freeze_worker(worker, 2 * cfg.lease)?;
                        tally.worker_freezes += 1;
                    }
                }
                Blow::Restart => {
                    let nth = tally.coordinator_restarts + 1;
                    let graceful = nth % 2 == 0;
                    on_event(&Event::CoordinatorStop {
                        at,
                        done,
                        total,
                        graceful,
                        nth,
                        of: cfg.restarts,
                    });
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
                    on_event(&Event::RollingDrain {
                        at,
                        done,
                        total,
                        nth: tally.rolling_drains + 1,
                        of: cfg.rolling_drains,
                    });
                    tally.drained += cluster.rolling_drain().await?;
                    tally.rolling_drains += 1;
                }
            }
            fired += 1;
        }
        if Instant::now() >= next_report {
            on_event(&Event::Progress {
                at: started.elapsed().as_secs_f64(),
                done,
                total,
                tally,
            });
            next_report = Instant::now() + Duration::from_secs(5);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let seconds = started.elapsed().as_secs_f64();
    cluster.stop().await;
    if ended.status != pb::BatchStatus::Succeeded as i32 {
        return Err(Error::Batch(
            format!(
                "the batch ended {:?}: {}",
                pb::BatchStatus::try_from(ended.status).unwrap_or_default(),
                ended.error
            ),
            dir,
        ));
    }
    for (name, dealt, asked) in [
        (
            "coordinator restarts",
            tally.coordinator_restarts,
            cfg.restarts,
        ),
        ("rolling drains", tally.rolling_drains, cfg.rolling_drains),
    ] {
        if dealt < asked {
            return Err(Error::Batch(
                format!("the batch ended after {dealt} of {asked} {name}: submit more scenes"),
                dir,
            ));
        }
    }
    let (shards, check) = verify(cfg, &db, &BatchId(batch.batch_id.clone())).await?;
    Ok(Report {
        batch: batch.batch_id,
        seconds,
        scenes,
        combinations: batch.total_combinations,
        workers: cfg.workers,
        seed: cfg.seed,
        max_attempts: cfg.max_attempts,
        tally,
        stale: cluster.stale(),
        shards,
        check,
        dir,
    })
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
        *client = loopback::search_client(url).await.ok();
    }
    let r = client
        .as_mut()?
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
    cfg: &ChaosConfig,
    db: &Path,
    batch: &BatchId,
) -> Result<(LeaseAudit, Comparison), Error> {
    let config = Config {
        dataset_roots: vec![cfg.dataset_root.clone()],
        ..Config::default()
    };
    let c = Coordinator::open(db, config).await?;
    let listener = tokio::net::TcpListener::bind((Ipv4Addr::LOCALHOST, 0))
        .await
        .map_err(Error::io("binding the checking coordinator"))?;
    let url = format!(
        "http://{}",
        listener
            .local_addr()
            .map_err(Error::io("the checking coordinator's address"))?
    );
    let stop = CancellationToken::new();
    let server = tokio::spawn(drfsearch_coordinator::serve(
        listener,
        c.clone(),
        stop.clone(),
    ));
    let audit = lease_audit(&c, batch).await;
    let stored = stored_results(&c, batch).await;
    let inproc = in_process(&c, batch, &url, cfg.threads, cfg.unroll_batch).await;
    stop.cancel();
    server
        .await
        .map_err(crate::embedded::Error::from)?
        .map_err(crate::embedded::Error::from)?;
    c.close().await;
    Ok((audit?, compare(&stored?, &inproc?.results)))
}

/// SIGKILL to worker `i` and a new process in its place.
async fn kill_worker(cluster: &mut Cluster, i: usize, tally: &mut Tally) -> Result<(), Error> {
    cluster.kill_worker(i).await?;
    cluster.start_worker(i)?;
    tally.worker_kills += 1;
    Ok(())
}

/// A port on loopback for the coordinator's Prometheus endpoint, other than `port`.
pub(crate) fn metrics_port(port: u16) -> Result<u16, Error> {
    loop {
        let p = free_port()?;
        if p != port {
            return Ok(p);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worker_blows_come_first_and_the_restarts_before_the_drains() {
        assert_eq!(
            Blow::schedule(2, 1),
            [
                Blow::WorkerKill,
                Blow::WorkerFreeze,
                Blow::Restart,
                Blow::Restart,
                Blow::Drain
            ]
        );
        assert_eq!(Blow::schedule(0, 0), [Blow::WorkerKill, Blow::WorkerFreeze]);
    }
}
