//! `drfsearch trainer`: a trainer process (`drfsearch_worker::trainer::run`) that leases
//! training rounds from a coordinator, retrains and publishes, until Ctrl-C / SIGTERM (which
//! hands the round in progress back).

use std::path::PathBuf;
use std::time::Duration;

use drfsearch_worker::policy::TrainConfig;
use drfsearch_worker::policy::train::AugmentationMode;
use drfsearch_worker::trainer::{TrainerConfig, TrainerEvent, TrainerSettings};

use crate::cmd::augment::behaviour_set;
use crate::cmd::client::{CoordinatorAddr, runtime, shutdown_on_signal};

/// What the trainer trains on and how (shared by `trainer` and `cycle`).
#[derive(Debug, Clone, clap::Args)]
pub struct TrainerOptions {
    /// The original training data the parent is fine-tuned on beside the critical data
    /// (Lyft-format zarr datasets; repeatable; default: the real sample).
    #[arg(
        long = "train-data",
        env = "DRFSEARCH_TRAIN_DATA",
        value_delimiter = ','
    )]
    pub train_data: Vec<PathBuf>,
    /// The desired behaviour of the DRF-controlled ego, the expert (see `drfsearch
    /// behaviours`).
    #[arg(
        long,
        default_value = "assertive-when-followed",
        env = "DRFSEARCH_BEHAVIOUR"
    )]
    pub behaviour: String,
    /// A TOML file of extra or overriding behaviours.
    #[arg(long, env = "DRFSEARCH_BEHAVIOURS")]
    pub behaviours: Option<PathBuf>,
    /// Keep only demonstrations in which the behaviour's follower rule applied (rounds that
    /// ask for replayed demonstrations).
    #[arg(long, env = "DRFSEARCH_REQUIRE_RULE")]
    pub require_rule: bool,
    /// Most augmentation jobs per round.
    #[arg(long, default_value_t = 256, env = "DRFSEARCH_MAX_JOBS")]
    pub max_jobs: u32,
    /// Fine-tuning iterations per round.
    #[arg(
        long = "train-iterations",
        default_value_t = 300,
        env = "DRFSEARCH_TRAIN_ITERATIONS"
    )]
    pub iterations: u64,
    /// Share of every batch drawn from the round's critical data, in (0, 1] (a round may ask
    /// for another). How the round fine-tunes is the round's choice: DAgger unless its batch
    /// asked for replayed demonstrations (`drfsearch cycle --fine-tuning`).
    #[arg(long, default_value_t = 0.4, env = "DRFSEARCH_AUGMENTED_FRACTION")]
    pub augmented_fraction: f64,
    #[arg(long, default_value_t = 1e-4, env = "DRFSEARCH_LR")]
    pub lr: f64,
    #[arg(long, default_value_t = 1e-5, env = "DRFSEARCH_LR_MIN")]
    pub lr_min: f64,
    #[arg(long, default_value_t = 8, env = "DRFSEARCH_BATCH_SIZE")]
    pub batch_size: usize,
    /// Seed of the fine-tuning's batch sampling (explicit: the same round gives the same
    /// weights on the same machine).
    #[arg(long, default_value_t = 2, env = "DRFSEARCH_TRAIN_SEED")]
    pub seed: u64,
    /// Frames between the starts of consecutive training windows.
    #[arg(long, default_value_t = 5, env = "DRFSEARCH_WINDOW_STRIDE")]
    pub stride: usize,
}

impl TrainerOptions {
    pub fn settings(&self) -> anyhow::Result<TrainerSettings> {
        anyhow::ensure!(self.max_jobs >= 1, "--max-jobs must be at least 1");
        anyhow::ensure!(
            self.augmented_fraction > 0.0 && self.augmented_fraction <= 1.0,
            "--augmented-fraction {} is not in (0, 1]",
            self.augmented_fraction
        );
        let behaviour = behaviour_set(self.behaviours.as_ref())?.get(&self.behaviour)?;
        let train = TrainConfig {
            batch_size: self.batch_size,
            lr: self.lr,
            lr_min: self.lr_min,
            seed: self.seed,
            iterations: self.iterations,
            checkpoint_every: 0,
            augmented_fraction: self.augmented_fraction,
            ..TrainConfig::default()
        };
        train.validate()?;
        let data = if self.train_data.is_empty() {
            vec![crate::dataset::default_dataset()?]
        } else {
            self.train_data.clone()
        };
        Ok(TrainerSettings {
            data,
            behaviour,
            require_rule: self.require_rule,
            train,
            stride: self.stride,
        })
    }
}

/// `drfsearch trainer`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    /// Name shown in the coordinator's logs.
    #[arg(long, default_value = "trainer", env = "DRFSEARCH_TRAINER_NAME")]
    pub name: String,
    /// Rounds' critical data and checkpoints, and the policy cache.
    #[arg(long, default_value = "trainer-work", env = "DRFSEARCH_TRAINER_DIR")]
    pub work_dir: PathBuf,
    /// Serve Prometheus metrics on this address (e.g. 0.0.0.0:9101), so a scraper sees the
    /// process; off when unset. The rounds themselves are counted by the coordinator
    /// (`drfsearch_rounds_*`).
    #[arg(long, env = "DRFSEARCH_METRICS_LISTEN")]
    pub metrics_listen: Option<std::net::SocketAddr>,
    #[command(flatten)]
    pub options: TrainerOptions,
}

/// The trainer configuration of `options` for the coordinator at `url`.
pub fn config(
    options: &TrainerOptions,
    url: &str,
    name: &str,
    work_dir: PathBuf,
) -> anyhow::Result<TrainerConfig> {
    Ok(TrainerConfig {
        coordinator: url.to_string(),
        name: name.to_string(),
        max_jobs: options.max_jobs,
        work_dir,
        settings: options.settings()?,
        rpc_timeout: Duration::from_secs(120),
        security: Default::default(),
    })
}

/// One line per event on stderr.
pub fn print_event(e: TrainerEvent) {
    match e {
        TrainerEvent::Registered { worker_id } => eprintln!("trainer registered as {worker_id}"),
        TrainerEvent::RoundLeased {
            round_id,
            attempt,
            jobs,
            parent,
        } => {
            eprintln!("round {round_id} (attempt {attempt}): {jobs} critical scenarios of {parent}")
        }
        TrainerEvent::Demonstrations {
            mode,
            accepted,
            rejected,
        } => match mode {
            AugmentationMode::Dagger => {
                eprintln!("  DAgger critical windows: {accepted} accepted, {rejected} rejected")
            }
            AugmentationMode::Demonstrations => {
                eprintln!("  demonstrations: {accepted} accepted, {rejected} rejected")
            }
        },
        TrainerEvent::Iteration {
            iteration,
            of,
            smoothed_loss,
        } => {
            if iteration % 50 == 0 || iteration == of {
                eprintln!("  fine-tuning {iteration}/{of}, loss {smoothed_loss:.4}")
            }
        }
        TrainerEvent::RoundCompleted {
            round_id,
            child,
            control,
            timings,
            batch_ids,
        } => eprintln!(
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
            eprintln!("round {round_id} handed back: {reason}")
        }
    }
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let mut cfg = config(&a.options, &a.coordinator.url, &a.name, a.work_dir.clone())?;
    cfg.security = a.coordinator.security()?;
    runtime()?.block_on(async move {
        if let Some(addr) = a.metrics_listen {
            drfsearch_worker::telemetry::install_prometheus(addr)?;
        }
        let shutdown = shutdown_on_signal();
        drfsearch_worker::trainer::run(cfg, shutdown, print_event).await?;
        Ok(())
    })
}
