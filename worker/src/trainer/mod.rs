//! The trainer process (`drfsearch trainer`): the fourth step of the development cycle.
//!
//! It registers with the coordinator as a TRAINER and polls for training rounds. For a round
//! it fetches the parent policy (FetchPolicy, SHA-256 checked, cached on disk like a search
//! worker's policies), prepares the critical data in the round's mode (DAgger, the default:
//! every critical scenario cut as a window the policy drives in its critical traffic, the
//! DRF-controlled ego with the desired behaviour queried from the states it reaches,
//! [`round::critical_windows`]; or, when the round asks for them, replayed demonstrations of
//! that ego, [`round::build_demonstrations`]), fine-tunes the parent on its training data plus
//! that critical data ([`round::fine_tune`]), publishes the child with
//! PublishPolicy naming the round (idempotent by round: a retried round never makes a second
//! version) and completes the round with every job's outcome. The CPU work runs on a blocking
//! thread; meanwhile the loop keeps polling with the round named, which extends its lease.
//!
//! Its lifecycle is the search worker's, the same code ([`crate::lifecycle`]): register
//! (retrying while the coordinator is away), poll, register again when the coordinator answers
//! NotFound (it lost its database, or is a new one), keep a lease alive at the cadence the
//! coordinator gave at registration (a relative duration, never its deadline read against this
//! machine's clock), drain on shutdown, back off with jitter, and deliver a round's completion,
//! failure or hand-back while the coordinator is away until it is back or the round's lease
//! would have expired (dropped after one try, the round would wait out its lease and spend an
//! attempt).
//!
//! Everything follows one cancellation token: cancelling it (SIGTERM) stops the fine-tuning
//! between iterations and hands the round back (a `HandBack`, no failed attempt), so the next
//! trainer takes it at once instead of after the lease expires. A revoked lease (it expired and was
//! granted again) stops the work the same way, without a report: the round is someone
//! else's now.

#[cfg(feature = "clap")]
pub mod options;
pub mod round;

use std::path::PathBuf;
use std::time::Duration;

use drfsearch_proto::MAX_MESSAGE_BYTES;
use drfsearch_proto::client::{Channel, ClientSecurity};
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use drfsearch_sim::augment::NamedBehaviour;
use tokio_util::sync::CancellationToken;
use tracing::{Instrument, info, info_span, warn};

use crate::lifecycle::{self, Identity, LifecycleError, Role, Session, WorkerSecret};
use crate::policy::TrainConfig;
use crate::policy::publish::{CheckpointPolicy, Published, publish_round};
use crate::policy::train::AugmentationMode;
use crate::service::ids::WorkerId;
use crate::service::policy_cache::PolicyCache;
use crate::service::task::PolicyRef;

pub use round::{Outcome, RoundTimings};

/// What a trainer trains on and how.
#[derive(Debug, Clone)]
pub struct TrainerSettings {
    /// The original training data (Lyft-format zarr datasets).
    pub data: Vec<PathBuf>,
    /// The desired behaviour of the DRF-controlled ego: DAgger's expert, or the ego of the
    /// replayed demonstrations.
    pub behaviour: NamedBehaviour,
    /// Keep only demonstrations in which the behaviour's follower rule applied (replayed
    /// demonstrations only).
    pub require_rule: bool,
    /// Fine-tuning: iterations, learning rate, seed, and the share of every batch drawn from
    /// the critical data (`augmented_fraction`). Its `augmentation_mode` is set per round by
    /// [`round::round_settings`]: the round, not the trainer, names the mode.
    pub train: TrainConfig,
    /// Frames between the starts of consecutive training windows.
    pub stride: usize,
}

/// A trainer process's configuration.
#[derive(Debug, Clone)]
pub struct TrainerConfig {
    /// The coordinator's URL (`http://host:port`).
    pub coordinator: String,
    /// Free-form name for logs and dashboards.
    pub name: String,
    /// Most augmentation jobs in one round.
    pub max_jobs: u32,
    /// Rounds' critical data and checkpoints (`<work_dir>/round-<id>/`) and the policy cache
    /// (`<work_dir>/policies/`).
    pub work_dir: PathBuf,
    pub settings: TrainerSettings,
    /// Timeout of each call to the coordinator.
    pub rpc_timeout: Duration,
    /// The worker token and TLS settings (`https://` URLs) it connects with.
    pub security: ClientSecurity,
}

/// Why the trainer stopped, or a round could not be trained.
#[derive(Debug, thiserror::Error)]
pub enum TrainerError {
    #[error("trainer setting: {0}")]
    Setup(String),
    /// The coordinator's address, token or TLS settings cannot be used.
    #[error(transparent)]
    Connect(#[from] drfsearch_proto::client::ClientError),
    #[error("{what}: {} ({:?})", status.message(), status.code())]
    Rpc { what: String, status: tonic::Status },
    /// The round's lease is malformed: no retry can fix it.
    #[error("malformed round: {0}")]
    BadRound(String),
    #[error("augmentation: {0}")]
    Augment(String),
    #[error("training: {0}")]
    Training(String),
    #[error("fetching the parent policy: {0}")]
    Parent(crate::service::ShardError),
    #[error("publishing the child: {0}")]
    Publish(String),
    #[error("no demonstration was accepted ({0})")]
    NothingAccepted(String),
    /// The round's scenarios are too short to train on with these settings.
    #[error("{0}")]
    TooShort(String),
    #[error("cancelled")]
    Cancelled,
    #[error(transparent)]
    Lifecycle(#[from] LifecycleError),
}

impl TrainerError {
    /// Whether another attempt (by this or another trainer) may succeed.
    fn retryable(&self) -> bool {
        !matches!(
            self,
            Self::BadRound(_) | Self::NothingAccepted(_) | Self::TooShort(_)
        )
    }

    /// Whether the round did not fail at all and is handed back (no failed attempt): the
    /// trainer is stopping, or the coordinator could not be reached for the parent policy.
    fn hands_back(&self) -> bool {
        match self {
            Self::Cancelled => true,
            Self::Parent(e) => e.hands_back(),
            _ => false,
        }
    }
}

/// This trainer as the coordinator registered it when a round was leased: the id and the
/// secret every report on the round carries.
type Registration = (WorkerId, WorkerSecret);

/// What a trainer reports while it runs.
#[derive(Debug, Clone)]
pub enum TrainerEvent {
    Registered {
        worker_id: String,
    },
    RoundLeased {
        round_id: String,
        attempt: u32,
        jobs: usize,
        parent: String,
    },
    /// The round's critical data is ready: replayed demonstrations written, or DAgger's
    /// critical windows cut.
    Demonstrations {
        mode: AugmentationMode,
        accepted: usize,
        rejected: usize,
    },
    Iteration {
        iteration: u64,
        of: u64,
        smoothed_loss: f64,
    },
    RoundCompleted {
        round_id: String,
        child: String,
        /// The control trained beside the child, when the round asked for one.
        control: Option<String>,
        timings: RoundTimings,
        batch_ids: Vec<String>,
    },
    RoundHandedBack {
        round_id: String,
        reason: String,
    },
}

impl TrainerEvent {
    /// Whether the event is worth a line in a log a person reads: every event but the
    /// fine-tuning's iterations, of which every 50th and the last.
    pub fn is_notable(&self) -> bool {
        match self {
            TrainerEvent::Iteration { iteration, of, .. } => {
                *iteration % 50 == 0 || iteration == of
            }
            _ => true,
        }
    }
}

/// One line (a round's steps indented under it), as a trainer's log shows it.
impl std::fmt::Display for TrainerEvent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TrainerEvent::Registered { worker_id } => {
                write!(f, "trainer registered as {worker_id}")
            }
            TrainerEvent::RoundLeased {
                round_id,
                attempt,
                jobs,
                parent,
            } => {
                write!(
                    f,
                    "round {round_id} (attempt {attempt}): {jobs} critical scenarios of {parent}"
                )
            }
            TrainerEvent::Demonstrations {
                mode,
                accepted,
                rejected,
            } => match mode {
                AugmentationMode::Dagger => {
                    write!(
                        f,
                        "  DAgger critical windows: {accepted} accepted, {rejected} rejected"
                    )
                }
                AugmentationMode::Demonstrations => {
                    write!(
                        f,
                        "  demonstrations: {accepted} accepted, {rejected} rejected"
                    )
                }
            },
            TrainerEvent::Iteration {
                iteration,
                of,
                smoothed_loss,
            } => write!(f, "  fine-tuning {iteration}/{of}, loss {smoothed_loss:.4}"),
            TrainerEvent::RoundCompleted {
                round_id,
                child,
                control,
                timings,
                batch_ids,
            } => write!(
                f,
                "round {round_id} published {child}{} (critical data {:.1} s, fine-tuning {:.1} s{}, \
             publishing {:.2} s); {} re-validation batches",
                control
                    .as_ref()
                    .map(|c| format!(" and its control {c}"))
                    .unwrap_or_default(),
                timings.demonstrations.as_secs_f64(),
                timings.fine_tuning.as_secs_f64(),
                if control.is_some() {
                    format!(
                        ", control fine-tuning {:.1} s",
                        timings.control_fine_tuning.as_secs_f64()
                    )
                } else {
                    String::new()
                },
                timings.publishing.as_secs_f64(),
                batch_ids.len()
            ),
            TrainerEvent::RoundHandedBack { round_id, reason } => {
                write!(f, "round {round_id} handed back: {reason}")
            }
        }
    }
}

fn rpc(what: impl Into<String>) -> impl FnOnce(tonic::Status) -> TrainerError {
    let what = what.into();
    move |status| TrainerError::Rpc { what, status }
}

/// Runs a trainer until `shutdown` is cancelled. `on_event` sees its progress (the CLI prints
/// it; `cycle` waits on it).
pub async fn run(
    config: TrainerConfig,
    shutdown: CancellationToken,
    on_event: impl Fn(TrainerEvent) + Send + Sync + 'static,
) -> Result<(), TrainerError> {
    if config.max_jobs == 0 {
        return Err(TrainerError::Setup("max_jobs must be at least 1".into()));
    }
    config
        .settings
        .train
        .validate()
        .map_err(|e| TrainerError::Setup(e.to_string()))?;
    let endpoint = config
        .security
        .endpoint(&config.coordinator)?
        .connect_timeout(config.rpc_timeout)
        .timeout(config.rpc_timeout);
    let client = WorkServiceClient::new(config.security.connect_lazy(endpoint))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let span = info_span!("trainer", name = %config.name);
    let identity = Identity {
        role: pb::WorkerRole::Trainer,
        capacity: 1,
        name: config.name.clone(),
    };
    let session = Session::new(client.clone(), identity, MAX_HEARTBEAT, shutdown);
    let mut trainer = Loop {
        policies: PolicyCache::new(config.work_dir.join("policies"), 1),
        config,
        client,
        on_event: std::sync::Arc::new(on_event),
    };
    async {
        lifecycle::live(&session, &mut trainer).await?;
        info!("trainer stopped");
        Ok::<_, TrainerError>(())
    }
    .instrument(span)
    .await
}

/// The longest gap between a trainer's polls, whatever the coordinator asks.
const MAX_HEARTBEAT: Duration = Duration::from_secs(60);

struct Loop<F> {
    config: TrainerConfig,
    client: WorkServiceClient<Channel>,
    policies: PolicyCache,
    on_event: std::sync::Arc<F>,
}

/// Waits `d` or until `shutdown`; false when shut down.
async fn pause(d: Duration, shutdown: &CancellationToken) -> bool {
    tokio::select! {
        _ = shutdown.cancelled() => false,
        _ = tokio::time::sleep(d) => true,
    }
}

impl<F: Fn(TrainerEvent) + Send + Sync + 'static> Role for Loop<F> {
    type Answer = pb::PollTrainingRoundResponse;
    type Error = TrainerError;

    fn registered(&mut self, session: &Session) {
        (self.on_event)(TrainerEvent::Registered {
            worker_id: session.registration().0.into(),
        });
    }

    async fn before_poll(&mut self, session: &Session) -> bool {
        !session.shutdown().is_cancelled()
    }

    fn poll(
        &mut self,
        mut client: WorkServiceClient<Channel>,
        id: WorkerId,
        secret: WorkerSecret,
    ) -> impl Future<Output = Result<tonic::Response<pb::PollTrainingRoundResponse>, tonic::Status>> + Send
    {
        let req = pb::PollTrainingRoundRequest {
            worker_id: id.into(),
            worker_secret: secret.into(),
            max_jobs: self.config.max_jobs,
            active: None,
        };
        async move { client.poll_training_round(req).await }
    }

    async fn answered(
        &mut self,
        session: &Session,
        r: pb::PollTrainingRoundResponse,
    ) -> Result<Duration, TrainerError> {
        match r.round {
            Some(round) => {
                self.round(session, round).await?;
                Ok(Duration::ZERO)
            }
            None => Ok(Duration::from_millis(r.poll_after_ms.clamp(50, 5_000))),
        }
    }

    async fn wait(&mut self, session: &Session, d: Duration) {
        pause(d, session.shutdown()).await;
    }
}

impl<F: Fn(TrainerEvent) + Send + Sync + 'static> Loop<F> {
    /// Trains one round while keeping its lease, then reports it.
    async fn round(
        &mut self,
        session: &Session,
        round: pb::TrainingRound,
    ) -> Result<(), TrainerError> {
        let id = round.round_id.clone();
        let attempt = round.attempt;
        let worker = session.registration();
        (self.on_event)(TrainerEvent::RoundLeased {
            round_id: id.clone(),
            attempt,
            jobs: round.jobs.len(),
            parent: round.parent_version.clone(),
        });
        let span = info_span!("round", round = %id, attempt);
        // Stops the work on shutdown, when the lease is revoked, and when this future is
        // dropped (the fine-tuning thread must not outlive it).
        let stop = session.shutdown().child_token();
        let _stop_on_drop = stop.clone().drop_guard();
        // The lease kept alive every heartbeat interval (relative to the last poll) until the
        // work ends; true when the coordinator revoked it.
        let keepalive = async {
            let every = session.agreed().heartbeat;
            loop {
                if !pause(every, &stop).await {
                    return false;
                }
                let mut client = session.client();
                let call = client.poll_training_round(pb::PollTrainingRoundRequest {
                    worker_id: worker.0.clone().into(),
                    worker_secret: worker.1.clone().into(),
                    max_jobs: 1,
                    active: Some(pb::RoundRef {
                        round_id: id.clone(),
                        attempt,
                    }),
                });
                match session.heartbeat(call).await {
                    Ok(r) if r.revoked => {
                        warn!(round = %id, "round revoked; dropping the work");
                        stop.cancel();
                        return true;
                    }
                    Ok(_) => {}
                    Err(s) => warn!(round = %id, cause = %s.message(), "heartbeat failed"),
                }
            }
        };
        let training = async {
            let r = self.train(&worker, round, &stop).instrument(span).await;
            stop.cancel();
            r
        };
        let (result, revoked) = tokio::join!(training, keepalive);
        let outcome = match result {
            Ok(Trained {
                child,
                control,
                outcomes,
                timings,
            }) => {
                // A completion the coordinator never heard is logged, not fatal: the lease
                // expires and the next attempt completes with the version already published.
                let result = pb::RoundResult {
                    published_version: child.clone(),
                    control_version: control.clone().unwrap_or_default(),
                    jobs: outcomes
                        .iter()
                        .map(|o| pb::JobOutcome {
                            job_id: o.job_id.clone(),
                            accepted: o.accepted,
                            rejection: o.rejection.clone().unwrap_or_default(),
                        })
                        .collect(),
                };
                let outcome = pb::complete_training_round_request::Outcome::Result(result);
                let r = match complete(session, &worker, &id, attempt, outcome).await {
                    Ok(r) => r,
                    Err(e) => {
                        warn!(round = %id, cause = %e, "completing the round failed");
                        return Ok(());
                    }
                };
                if r.stale {
                    warn!(round = %id, "completion was stale (the round is someone else's now)");
                } else {
                    (self.on_event)(TrainerEvent::RoundCompleted {
                        round_id: id.clone(),
                        child,
                        control,
                        timings,
                        batch_ids: r.batch_ids,
                    });
                }
                return Ok(());
            }
            Err(e) => e,
        };
        if revoked {
            return Ok(());
        }
        let (reason, report) = match &outcome {
            // Stopping, or a coordinator out of reach for the parent, is no failed attempt:
            // a hand-back.
            e if e.hands_back() => {
                let reason = match e {
                    TrainerError::Cancelled => "trainer shutting down: round handed back".into(),
                    e => format!("{e}: round handed back"),
                };
                let back = pb::HandBack {
                    reason: reason.clone(),
                };
                (
                    reason,
                    pb::complete_training_round_request::Outcome::HandBack(back),
                )
            }
            e => {
                let failure = pb::ShardFailure {
                    retryable: e.retryable(),
                    reason: e.to_string(),
                };
                (
                    failure.reason.clone(),
                    pb::complete_training_round_request::Outcome::Failure(failure),
                )
            }
        };
        warn!(round = %id, reason = %reason, "round not trained");
        if let Err(e) = complete(session, &worker, &id, attempt, report).await {
            warn!(round = %id, cause = %e, "reporting the round's failure failed");
            return Ok(());
        }
        (self.on_event)(TrainerEvent::RoundHandedBack {
            round_id: id,
            reason,
        });
        Ok(())
    }

    /// Demonstrations, fine-tuning and publishing; returns the child version and, when the
    /// round's cycle settings ask for a control arm, the control's: the same parent,
    /// iterations and seed without the critical data.
    async fn train(
        &mut self,
        worker: &Registration,
        round: pb::TrainingRound,
        stop: &CancellationToken,
    ) -> Result<Trained, TrainerError> {
        let dir = self
            .config
            .work_dir
            .join(format!("round-{}", round.round_id));
        std::fs::create_dir_all(&dir)
            .map_err(|e| TrainerError::Setup(format!("{}: {e}", dir.display())))?;
        let settings = round::round_settings(&self.config.settings, round.cycle.as_ref())?;
        let wants_control = round.cycle.as_ref().is_some_and(|c| c.control);
        let dagger = settings.train.augmentation_mode == AugmentationMode::Dagger;
        let (round, dir, prepared) = {
            let (behaviour, rule) = (settings.behaviour.clone(), settings.require_rule);
            tokio::task::spawn_blocking(move || {
                let p = if dagger {
                    round::critical_windows(&round, &behaviour).map(|c| Prepared {
                        outcomes: c.outcomes,
                        augmented: Vec::new(),
                        critical: c.data,
                        elapsed: c.elapsed,
                    })
                } else {
                    round::build_demonstrations(&round, &behaviour, rule, &dir).map(|d| Prepared {
                        outcomes: d.outcomes,
                        augmented: d.datasets,
                        critical: None,
                        elapsed: d.elapsed,
                    })
                };
                (round, dir, p)
            })
            .await
            .map_err(|e| TrainerError::Augment(format!("critical data task: {e}")))?
        };
        let demos = prepared?;
        let accepted = demos.outcomes.iter().filter(|o| o.accepted).count();
        (self.on_event)(TrainerEvent::Demonstrations {
            mode: settings.train.augmentation_mode,
            accepted,
            rejected: demos.outcomes.len() - accepted,
        });
        let mut timings = RoundTimings {
            demonstrations: demos.elapsed,
            ..RoundTimings::default()
        };
        let published = |v: &str| (!v.is_empty()).then(|| v.to_string());
        let (mut child, mut control) = (
            published(&round.published_version),
            published(&round.published_control),
        );
        if child.is_some() && (control.is_some() || !wants_control) {
            info!(child = ?child, control = ?control, "an earlier attempt published the round; completing");
            return Ok(Trained {
                child: child.unwrap_or_default(),
                control,
                outcomes: demos.outcomes,
                timings,
            });
        }
        if accepted == 0 {
            let mut reasons: Vec<String> = demos
                .outcomes
                .iter()
                .filter_map(|o| o.rejection.clone())
                .collect();
            reasons.sort();
            reasons.dedup();
            return Err(TrainerError::NothingAccepted(format!(
                "{} rejected: {}",
                demos.outcomes.len(),
                reasons.join("; ")
            )));
        }
        let parent = PolicyRef {
            version: round.parent_version.clone().into(),
            sha256: round.parent_sha256.to_ascii_lowercase(),
        };
        let parent_dir = self
            .policies
            .fetch_folder(&parent, &mut self.client)
            .await
            .map_err(TrainerError::Parent)?;
        let round = std::sync::Arc::new(round);
        if child.is_none() {
            let job = round::FineTuneJob {
                settings: settings.clone(),
                parent_dir: parent_dir.clone(),
                augmented: demos.augmented.clone(),
                critical: demos.critical.clone(),
                out: dir.join("train"),
            };
            let (ck, elapsed) = self.fine_tune(job, &round, stop).await?;
            timings.fine_tuning = elapsed;
            let (version, took) = self.publish(worker, &round, &ck, false).await?;
            timings.publishing += took;
            child = Some(version);
        }
        if wants_control && control.is_none() {
            let job = round::FineTuneJob {
                settings: round::control_settings(&settings),
                parent_dir,
                augmented: Vec::new(),
                critical: None,
                out: dir.join("control"),
            };
            let (ck, elapsed) = self.fine_tune(job, &round, stop).await?;
            timings.control_fine_tuning = elapsed;
            let (version, took) = self.publish(worker, &round, &ck, true).await?;
            timings.publishing += took;
            control = Some(version);
        }
        Ok(Trained {
            child: child.unwrap_or_default(),
            control,
            outcomes: demos.outcomes,
            timings,
        })
    }

    /// One fine-tuning run of `round` on a blocking thread, reporting its iterations.
    async fn fine_tune(
        &self,
        job: round::FineTuneJob,
        round: &std::sync::Arc<pb::TrainingRound>,
        stop: &CancellationToken,
    ) -> Result<(CheckpointPolicy, std::time::Duration), TrainerError> {
        let (stop, events, round) = (stop.clone(), self.on_event.clone(), round.clone());
        tokio::task::spawn_blocking(move || {
            round::fine_tune(
                &job,
                &round.held_out,
                &round.round_id,
                &stop,
                |iteration, of, smoothed_loss| {
                    if iteration % 10 == 0 || iteration == of {
                        events(TrainerEvent::Iteration {
                            iteration,
                            of,
                            smoothed_loss,
                        });
                    }
                },
            )
        })
        .await
        .map_err(|e| TrainerError::Training(format!("training task: {e}")))?
    }

    /// Publishes `ck` as the round's child (or its control); returns the version the
    /// coordinator holds for that arm and how long it took.
    async fn publish(
        &mut self,
        worker: &Registration,
        round: &pb::TrainingRound,
        ck: &CheckpointPolicy,
        control: bool,
    ) -> Result<(String, std::time::Duration), TrainerError> {
        let started = std::time::Instant::now();
        let published = publish_round(
            &mut self.client,
            ck,
            round,
            worker.0.as_str(),
            worker.1.expose(),
            control,
        )
        .await
        .map_err(|e| TrainerError::Publish(format!("{e:#}")))?;
        let version = match published {
            Published::Registered { version, .. } | Published::AlreadyRegistered { version } => {
                version
            }
        };
        Ok((version, started.elapsed()))
    }
}

/// Reports how a round ended, as `worker` (the registration that leased it), delivered while the
/// coordinator is away until the round's lease would have expired.
async fn complete(
    session: &Session,
    worker: &Registration,
    id: &str,
    attempt: u32,
    outcome: pb::complete_training_round_request::Outcome,
) -> Result<pb::CompleteTrainingRoundResponse, TrainerError> {
    let req = pb::CompleteTrainingRoundRequest {
        worker_id: worker.0.clone().into(),
        worker_secret: worker.1.clone().into(),
        round_id: id.to_string(),
        attempt,
        outcome: Some(outcome),
    };
    let send = || {
        let (mut client, req) = (session.client(), req.clone());
        async move { client.complete_training_round(req).await }
    };
    session
        .deliver("a training round's report", send)
        .await
        .map_err(rpc(format!("completing round {id}")))
}

/// A round's critical data, in either mode, with every job's outcome.
struct Prepared {
    outcomes: Vec<Outcome>,
    /// Replayed demonstrations: the written datasets.
    augmented: Vec<PathBuf>,
    /// DAgger: the critical windows.
    critical: Option<crate::policy::dagger::CriticalData>,
    elapsed: std::time::Duration,
}

/// What a trained round reports.
#[derive(Debug)]
struct Trained {
    child: String,
    control: Option<String>,
    outcomes: Vec<Outcome>,
    timings: RoundTimings,
}
