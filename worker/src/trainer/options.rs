//! The trainer's command-line options (the `clap` feature): what a trainer trains on and how,
//! shared by `drfsearch trainer` and `drfsearch cycle`, mapped onto [`TrainerSettings`] and
//! [`TrainerConfig`].

use std::path::PathBuf;
use std::time::Duration;

use drfsearch_sim::dataset::default_dataset;
use drfsearch_sim::flags::behaviour_set;

use crate::policy::TrainConfig;
pub use crate::policy::options::OptionsError;
use crate::trainer::{TrainerConfig, TrainerSettings};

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
    pub fn settings(&self) -> Result<TrainerSettings, OptionsError> {
        if self.max_jobs < 1 {
            return Err(OptionsError::Invalid(
                "--max-jobs must be at least 1".into(),
            ));
        }
        if !(self.augmented_fraction > 0.0 && self.augmented_fraction <= 1.0) {
            return Err(OptionsError::Invalid(format!(
                "--augmented-fraction {} is not in (0, 1]",
                self.augmented_fraction
            )));
        }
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
            vec![default_dataset()?]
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

/// The trainer configuration of `options` for the coordinator at `url`.
pub fn config(
    options: &TrainerOptions,
    url: &str,
    name: &str,
    work_dir: PathBuf,
) -> Result<TrainerConfig, OptionsError> {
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
