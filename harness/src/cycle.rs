//! The development cycle in one process on loopback (`drfsearch cycle`): the embedded service
//! ([`crate::Embedded`]) plus a trainer, one search batch against the base policy, then per
//! generation the training round retraining the current parent (the trainer's critical data,
//! fine-tuning of child and control), its re-validation batches and, for the next generation,
//! the child's search of its training windows; at the end every generation's Table 2 and the
//! first round's most telling critical scenario unrolled before (parent) and after (child).
//!
//! What it is asked to search and how the coordinator holds out, trains and re-validates is
//! the caller's [`CycleConfig::request`] (its `cycle` settings): this module follows the batches
//! and rounds the coordinator creates from it and reports them; it decides nothing itself.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use drfsearch_coordinator::cycle::round_case_leases;
use drfsearch_coordinator::ids::RoundId;
use drfsearch_coordinator::{Coordinator, PolicyVersion};
use drfsearch_proto::client::Channel;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use drfsearch_sim::files::write_atomic;
use drfsearch_sim::search::compare::BeforeAfter;
use drfsearch_worker::policy::{IlPolicy, InferenceOptions};
use drfsearch_worker::service::{ShardTask, WorkerConfig};
use drfsearch_worker::trainer::{TrainerConfig, TrainerEvent};
use tokio_util::sync::CancellationToken;

use crate::embedded::Setup;
use crate::{Embedded, loopback};

/// Why the cycle did not complete.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{what}: {status}")]
    Rpc {
        what: String,
        status: Box<tonic::Status>,
    },
    #[error("batch {batch} ended {status}: {error}")]
    Batch {
        batch: String,
        status: String,
        error: String,
    },
    #[error("training round {round} failed: {error}")]
    Round { round: String, error: String },
    #[error("the watch stream of batch {0} ended without its last event")]
    WatchEnded(String),
    #[error("interrupted")]
    Interrupted,
    #[error("the round has no critical scenario to render")]
    NothingToRender,
    #[error("writing {}: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("loading a policy for the before/after unroll: {0}")]
    Policy(#[from] drfsearch_worker::policy::Error),
    #[error("the before/after unroll: {0}")]
    Unroll(#[from] drfsearch_sim::search::SearchError),
    #[error("the before/after task: {0}")]
    Task(#[from] tokio::task::JoinError),
    #[error(transparent)]
    Reference(#[from] crate::Error),
    #[error(transparent)]
    Embedded(#[from] crate::embedded::Error),
    #[error(transparent)]
    Coordinator(#[from] drfsearch_coordinator::Error),
    #[error(transparent)]
    Id(#[from] drfsearch_coordinator::ids::BadId),
}

fn rpc(what: impl Into<String>) -> impl FnOnce(tonic::Status) -> Error {
    let what = what.into();
    move |s| Error::Rpc {
        what,
        status: Box::new(s),
    }
}

/// A cycle's settings.
#[derive(Debug, Clone)]
pub struct CycleConfig {
    /// The coordinator (its database is created fresh by the caller's choice of path).
    pub db: PathBuf,
    pub setup: Setup,
    /// Search workers in this process and their settings.
    pub workers: u32,
    pub worker: WorkerConfig,
    /// The trainer's settings (its coordinator is the embedded one).
    pub trainer: TrainerConfig,
    /// The base policy's checkpoint folder (rendered as the "before" policy).
    pub base: PathBuf,
    /// The search batch: its scenes, settings, policy (the base) and `cycle` settings.
    pub request: pb::SubmitBatchRequest,
    /// Generations in the lineage (the request's `cycle.generations`).
    pub generations: u32,
    /// Where the child's checkpoint is written for the before/after unroll.
    pub out: PathBuf,
}

/// Where a phase's time went.
#[derive(Debug, Default, Clone)]
pub struct Phases(pub Vec<(&'static str, Duration)>);

impl Phases {
    fn push(&mut self, what: &'static str, since: Instant) -> Duration {
        let d = since.elapsed();
        self.0.push((what, d));
        d
    }

    /// `what 1.2 s, ...`.
    pub fn line(&self) -> String {
        self.0
            .iter()
            .map(|(w, d)| format!("{w} {:.1} s", d.as_secs_f64()))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// What the cycle reports while it goes.
#[derive(Debug)]
pub enum Event<'a> {
    /// The service is up.
    Started { url: &'a str },
    /// A phase begins (`generation` 0: the first search).
    Phase { generation: u32, what: String },
    /// A phase ended after `seconds`.
    PhaseDone {
        generation: u32,
        what: &'static str,
        seconds: f64,
    },
    /// An event of a batch being followed.
    Batch(&'a pb::BatchEvent),
}

/// The finished cycle.
#[derive(Debug)]
pub struct Outcome {
    /// Every generation's Table 2, first to last.
    pub tables: Vec<pb::GetCycleTableResponse>,
    /// Every generation's round.
    pub rounds: Vec<pb::TrainingRoundInfo>,
    /// Every generation's time in search, fine-tuning and re-validation.
    pub generations: Vec<Phases>,
    /// The first round's most telling critical scenario, unrolled by parent and child.
    pub before_after: BeforeAfterCase,
}

/// A critical scenario unrolled by the parent and by the child ([`BeforeAfter::telling`]).
#[derive(Debug)]
pub struct BeforeAfterCase {
    pub task: ShardTask,
    pub unrolls: BeforeAfter,
    pub parent: String,
    pub child: String,
}

/// Runs the cycle until every generation is re-validated (or `signal` is cancelled: an
/// error). `on_event` hears of the phases and every event of the batches followed;
/// `on_trainer` of the trainer's progress.
pub async fn run(
    cfg: &CycleConfig,
    signal: &CancellationToken,
    mut on_event: impl FnMut(Event<'_>),
    on_trainer: impl Fn(TrainerEvent) + Send + Sync + 'static,
) -> Result<Outcome, Error> {
    let coordinator = crate::embedded::open(&cfg.db, &cfg.setup).await?;
    let embedded =
        Embedded::start(coordinator, 0, &cfg.worker, cfg.workers, "cycle-worker").await?;
    let url = embedded.url.clone();
    let trainer_stop = signal.child_token();
    let trainer = tokio::spawn(drfsearch_worker::trainer::run(
        TrainerConfig {
            coordinator: url.clone(),
            ..cfg.trainer.clone()
        },
        trainer_stop.clone(),
        on_trainer,
    ));
    on_event(Event::Started { url: &url });
    let outcome = tokio::select! {
        r = generations(cfg, &embedded.coordinator, &url, signal, &mut on_event) => r,
        _ = signal.cancelled() => Err(Error::Interrupted),
    };
    trainer_stop.cancel();
    match trainer.await {
        Ok(Err(e)) => tracing::warn!(cause = %e, "trainer stopped with an error"),
        Err(e) => tracing::warn!(cause = %e, "trainer task failed"),
        Ok(Ok(())) => {}
    }
    embedded.stop().await?;
    outcome
}

/// The search, every generation's round and re-validation, the tables and the before/after.
async fn generations(
    cfg: &CycleConfig,
    coordinator: &Coordinator,
    url: &str,
    signal: &CancellationToken,
    on_event: &mut impl FnMut(Event<'_>),
) -> Result<Outcome, Error> {
    let mut client = loopback::search_client(url).await?;
    let t = Instant::now();
    let r = client
        .submit_batch(cfg.request.clone())
        .await
        .map_err(rpc("submitting the search batch"))?
        .into_inner();
    on_event(Event::Phase {
        generation: 0,
        what: format!(
            "search: {} windows against {}",
            cfg.request.scenes.len(),
            cfg.request.policy_version
        ),
    });
    follow(&mut client, &r.batch_id, on_event).await?;
    let search = t.elapsed();
    on_event(Event::PhaseDone {
        generation: 0,
        what: "search",
        seconds: search.as_secs_f64(),
    });
    let mut parent = cfg.request.policy_version.clone();
    let mut rounds: Vec<pb::TrainingRoundInfo> = Vec::new();
    let mut generations: Vec<Phases> = Vec::new();
    for g in 1..=cfg.generations {
        let mut split = Phases::default();
        let done = |split: &mut Phases, what, t, on_event: &mut dyn FnMut(Event<'_>)| {
            let d = split.push(what, t);
            on_event(Event::PhaseDone {
                generation: g,
                what,
                seconds: d.as_secs_f64(),
            });
        };
        match rounds.last() {
            None => split.0.push(("search", search)),
            Some(previous) => {
                let t = Instant::now();
                on_event(Event::Phase {
                    generation: g,
                    what: format!("the search of {parent}'s training windows"),
                });
                follow(&mut client, &previous.search_batch_id, on_event).await?;
                done(&mut split, "search", t, on_event);
            }
        }
        let t = Instant::now();
        on_event(Event::Phase {
            generation: g,
            what: format!(
                "waiting for the training round retraining {parent} ({})",
                fine_tuning_label(&cfg.request)
            ),
        });
        let round = wait_round(&mut client, &parent, signal).await?;
        done(&mut split, "fine-tuning", t, on_event);
        let t = Instant::now();
        let mut batches: Vec<&String> = round.validation_batch_ids.iter().collect();
        if !round.control_search_batch_id.is_empty() {
            batches.push(&round.control_search_batch_id);
        }
        if g == cfg.generations {
            // The child's search holds its own-critical rows of the held-out windows.
            batches.push(&round.search_batch_id);
        }
        on_event(Event::Phase {
            generation: g,
            what: format!(
                "re-validation of {}{}: {} batches",
                round.child_version,
                if round.control_version.is_empty() {
                    String::new()
                } else {
                    format!(" and its control {}", round.control_version)
                },
                batches.len()
            ),
        });
        for b in batches {
            follow(&mut client, b, on_event).await?;
        }
        done(&mut split, "re-validation", t, on_event);
        parent = round.child_version.clone();
        rounds.push(round);
        generations.push(split);
    }
    let mut tables = Vec::with_capacity(rounds.len());
    for r in &rounds {
        tables.push(cycle_table(&mut client, &r.child_version).await?);
    }
    let first = rounds.first().ok_or(Error::NothingToRender)?;
    let before_after = before_after(coordinator, first, &cfg.base, &cfg.out).await?;
    Ok(Outcome {
        tables,
        rounds,
        generations,
        before_after,
    })
}

/// How the progress lines name the request's fine-tuning mode.
fn fine_tuning_label(request: &pb::SubmitBatchRequest) -> &'static str {
    let mode = request
        .cycle
        .as_ref()
        .and_then(|c| c.fine_tuning.as_ref())
        .map(|f| f.mode());
    match mode {
        Some(pb::FineTuningMode::Demonstrations) => "fine-tuning on replayed DRF demonstrations",
        _ => "DAgger fine-tuning in the critical traffic, the DRF ego as the expert",
    }
}

/// Follows batch `batch` until it ends; an error unless it succeeded.
pub async fn follow(
    client: &mut SearchServiceClient<Channel>,
    batch: &str,
    on_event: &mut impl FnMut(Event<'_>),
) -> Result<pb::BatchSummary, Error> {
    let mut stream = client
        .watch_batch(pb::WatchBatchRequest {
            batch_id: batch.to_string(),
        })
        .await
        .map_err(rpc("watching the batch"))?
        .into_inner();
    let mut last = None;
    while let Some(ev) = stream.message().await.map_err(rpc("watching the batch"))? {
        on_event(Event::Batch(&ev));
        if ev.finished {
            last = ev.batch;
            break;
        }
    }
    let b = last.ok_or_else(|| Error::WatchEnded(batch.to_string()))?;
    if b.status() != pb::BatchStatus::Succeeded {
        return Err(Error::Batch {
            batch: b.batch_id.clone(),
            status: format!("{:?}", b.status()),
            error: b.error.clone(),
        });
    }
    Ok(b)
}

/// Table 2 of `child`.
pub async fn cycle_table(
    c: &mut SearchServiceClient<Channel>,
    child: &str,
) -> Result<pb::GetCycleTableResponse, Error> {
    Ok(c.get_cycle_table(pb::GetCycleTableRequest {
        policy_version: child.to_string(),
    })
    .await
    .map_err(rpc(format!("reading the cycle table of {child}")))?
    .into_inner())
}

/// Waits until the round retraining `parent` is done (or failed: an error).
async fn wait_round(
    client: &mut SearchServiceClient<Channel>,
    parent: &str,
    signal: &CancellationToken,
) -> Result<pb::TrainingRoundInfo, Error> {
    loop {
        let rounds = client
            .list_training_rounds(pb::ListTrainingRoundsRequest {
                parent_version: parent.to_string(),
            })
            .await
            .map_err(rpc("listing training rounds"))?
            .into_inner()
            .rounds;
        if let Some(r) = rounds.first() {
            match pb::RoundStatus::try_from(r.status) {
                Ok(pb::RoundStatus::Done) => return Ok(r.clone()),
                Ok(pb::RoundStatus::Failed) => {
                    return Err(Error::Round {
                        round: r.round_id.clone(),
                        error: r.last_error.clone(),
                    });
                }
                _ => {}
            }
        }
        tokio::select! {
            _ = signal.cancelled() => return Err(Error::Interrupted),
            _ = tokio::time::sleep(Duration::from_millis(250)) => {}
        }
    }
}

/// Writes `version`'s weights from the registry into a checkpoint folder under `out`.
async fn checkpoint(c: &Coordinator, version: &str, out: &Path) -> Result<PathBuf, Error> {
    let (row, weights) = c.policy_weights(&PolicyVersion::parse(version)?).await?;
    let dir = out.join("policies").join(version);
    let write = |path: PathBuf, bytes: &[u8]| {
        write_atomic(&path, bytes).map_err(|source| Error::Write { path, source })
    };
    std::fs::create_dir_all(&dir).map_err(|source| Error::Write {
        path: dir.clone(),
        source,
    })?;
    write(dir.join("weights.safetensors"), &weights)?;
    write(dir.join("manifest.json"), row.manifest_json.as_bytes())?;
    Ok(dir)
}

/// Unrolls each of the round's critical scenarios (the stored windows and settings, decoded as
/// a worker decodes a lease) with the parent and with the child and keeps the most telling pair
/// ([`BeforeAfter::telling`]; ties keep the first job).
pub async fn before_after(
    c: &Coordinator,
    round: &pb::TrainingRoundInfo,
    base: &Path,
    out: &Path,
) -> Result<BeforeAfterCase, Error> {
    let leases = round_case_leases(c, &RoundId::parse(&round.round_id)?).await?;
    let cases = leases
        .iter()
        .map(|l| ShardTask::from_lease(l, 1))
        .collect::<Result<Vec<_>, _>>()
        .map_err(crate::Error::from)?;
    let child_dir = checkpoint(c, &round.child_version, out).await?;
    let base = base.to_path_buf();
    let (task, unrolls) = tokio::task::spawn_blocking(move || {
        let opts = InferenceOptions::default();
        let parent = IlPolicy::load(&base, &opts)?;
        let child = IlPolicy::load(&child_dir, &opts)?;
        let mut best: Option<(ShardTask, BeforeAfter)> = None;
        for t in cases {
            let b = BeforeAfter::unroll(
                &t.scenario,
                &t.agents,
                &t.config,
                t.range.start,
                &parent,
                &child,
            )?;
            if best.as_ref().is_none_or(|(_, x)| b.telling() > x.telling()) {
                best = Some((t, b));
            }
        }
        best.ok_or(Error::NothingToRender)
    })
    .await??;
    Ok(BeforeAfterCase {
        task,
        unrolls,
        parent: round.parent_version.clone(),
        child: round.child_version.clone(),
    })
}
