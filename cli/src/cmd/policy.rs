//! `drfsearch train`: closed-loop training of the imitation-learning policy with offline expert
//! queries (`drfsearch eval` is in [`super::eval`]). Flags become a `TrainConfig`; loading the
//! datasets, the loop and its checkpoint cadence are `drfsearch_worker::policy::run`, which a
//! trainer process calls too; this module prints the progress.

use std::path::PathBuf;

use drfsearch_worker::policy::run::{self, RunEvent};
use drfsearch_worker::policy::{Device, HeadKind, ModelConfig, Preset, TrainConfig, Trainer};

use crate::progress::Progress;

/// `drfsearch train`.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Lyft-format zarr datasets to sample windows from (repeatable; default: the sample).
    #[arg(long = "data", env = "DRFSEARCH_DATA", value_delimiter = ',')]
    pub data: Vec<PathBuf>,
    /// Output folder; checkpoints go to `<out>/iter-<n>` and `<out>/final`.
    #[arg(long, env = "DRFSEARCH_TRAIN_OUT")]
    pub out: PathBuf,
    /// Architecture: `urban-driver` or `small`.
    #[arg(long, default_value = "urban-driver", env = "DRFSEARCH_PRESET")]
    pub preset: String,
    /// Output head: `spline` (seed paper) or `waypoints` (Urban Driver baseline).
    #[arg(long, default_value = "spline", env = "DRFSEARCH_HEAD")]
    pub head: String,
    /// Continue the run saved in this checkpoint folder (exact: weights, AdamW moments,
    /// iteration).
    #[arg(long, env = "DRFSEARCH_RESUME")]
    pub resume: Option<PathBuf>,
    /// Start a new run from this checkpoint's weights (recorded as the parent version).
    #[arg(long, env = "DRFSEARCH_FINE_TUNE", conflicts_with = "resume")]
    pub fine_tune: Option<PathBuf>,
    /// K: steps unrolled with the current policy before the loss starts.
    #[arg(long, default_value_t = 12, env = "DRFSEARCH_UNROLL_STEPS")]
    pub unroll_steps: usize,
    /// T: last step in the loss.
    #[arg(long, default_value_t = 20, env = "DRFSEARCH_HORIZON")]
    pub horizon: usize,
    #[arg(long, default_value_t = 0.8, env = "DRFSEARCH_GAMMA")]
    pub gamma: f64,
    #[arg(long, default_value_t = 6, env = "DRFSEARCH_BATCH_SIZE")]
    pub batch_size: usize,
    #[arg(long, default_value_t = 1e-4, env = "DRFSEARCH_LR")]
    pub lr: f64,
    /// Learning rate at the last iteration (linear decay).
    #[arg(long, default_value_t = 1e-5, env = "DRFSEARCH_LR_MIN")]
    pub lr_min: f64,
    #[arg(long, default_value_t = 0.01, env = "DRFSEARCH_WEIGHT_DECAY")]
    pub weight_decay: f64,
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_SEED")]
    pub seed: u64,
    /// Total iterations of the run (a resumed run continues to this count).
    #[arg(long, default_value_t = 1000, env = "DRFSEARCH_ITERATIONS")]
    pub iterations: u64,
    /// Checkpoint every this many iterations (0 = only at the end).
    #[arg(long, default_value_t = 500, env = "DRFSEARCH_CHECKPOINT_EVERY")]
    pub checkpoint_every: u64,
    /// Frames between the starts of consecutive training windows.
    #[arg(long, default_value_t = 1, env = "DRFSEARCH_WINDOW_STRIDE")]
    pub stride: usize,
    /// Augmented demonstrations (Lyft-format zarr datasets written by `drfsearch augment`) to
    /// mix into every batch (repeatable); their fingerprints and DRF behaviour go into the
    /// manifest.
    #[arg(long = "augmented", env = "DRFSEARCH_AUGMENTED", value_delimiter = ',')]
    pub augmented: Vec<PathBuf>,
    /// Share of every batch drawn from the --augmented windows, in [0, 1] (rounded to whole
    /// windows: 0.4 of a batch of 6 is 2). Default 0.4 with --augmented; needs --augmented.
    #[arg(
        long,
        env = "DRFSEARCH_AUGMENTED_FRACTION",
        requires = "augmented",
        value_name = "F"
    )]
    pub augmented_fraction: Option<f64>,
}

/// The share of a batch drawn from augmented windows when `--augmented` is given alone.
const DEFAULT_AUGMENTED_FRACTION: f64 = 0.4;

fn data_paths(given: &[PathBuf]) -> Result<Vec<PathBuf>, crate::dataset::NoDefaultDataset> {
    if given.is_empty() {
        Ok(vec![crate::dataset::default_dataset()?])
    } else {
        Ok(given.to_vec())
    }
}

pub fn run_train(args: TrainArgs) -> anyhow::Result<()> {
    let preset: Preset = args.preset.parse()?;
    let head: HeadKind = args.head.parse()?;
    let cfg = TrainConfig {
        unroll_steps: args.unroll_steps,
        horizon: args.horizon,
        gamma: args.gamma,
        batch_size: args.batch_size,
        lr: args.lr,
        lr_min: args.lr_min,
        weight_decay: args.weight_decay,
        seed: args.seed,
        iterations: args.iterations,
        checkpoint_every: args.checkpoint_every,
        augmented_fraction: match (&args.augmented[..], args.augmented_fraction) {
            ([], _) => 0.0,
            (_, f) => f.unwrap_or(DEFAULT_AUGMENTED_FRACTION),
        },
    };
    cfg.validate()?;
    let (data, prints) =
        run::training_data(&data_paths(&args.data)?, &args.augmented, &cfg, args.stride)?;
    let device = candle_device();
    let mut trainer = if let Some(dir) = &args.resume {
        Trainer::resume(dir, Some(&cfg), data, prints, &device)?
    } else if let Some(dir) = &args.fine_tune {
        Trainer::fine_tune(dir, &cfg, data, prints, &device)?
    } else {
        Trainer::new(
            &ModelConfig::preset(preset, head),
            &cfg,
            data,
            prints,
            &device,
        )?
    };
    let mcfg = trainer.model().config();
    // A resumed or fine-tuned run has its checkpoint's architecture, whatever --preset says.
    let arch = if args.resume.is_some() || args.fine_tune.is_some() {
        format!("d_model {}", mcfg.d_model)
    } else {
        args.preset.clone()
    };
    eprintln!(
        "training {arch} ({} parameters, head {}) on {} windows: K {}, T {}, batch {}",
        mcfg.num_parameters(),
        mcfg.head.as_str(),
        trainer.windows().len(),
        cfg.unroll_steps,
        cfg.horizon,
        cfg.batch_size
    );
    if let Some(a) = trainer.augmented() {
        eprintln!(
            "mixing in {} augmented windows (behaviour {}): {} of every {} per batch",
            a.windows.len(),
            a.behaviour.as_deref().unwrap_or("unknown"),
            cfg.augmented_per_batch(),
            cfg.batch_size
        );
    }
    let pb = Progress::bar(
        cfg.iterations.saturating_sub(trainer.iteration()),
        "training",
    );
    let summary = run::run_to_end(&mut trainer, &args.out, |e| match e {
        RunEvent::Step { smoothed_loss, .. } => {
            pb.set_message(format!("loss {smoothed_loss:.4}"));
            pb.inc(1);
        }
        RunEvent::Checkpoint { dir, manifest } => pb.println(format!(
            "checkpoint {} (version {})",
            dir.display(),
            manifest.version
        )),
    })?;
    pb.finish_and_clear();
    println!(
        "saved {} after {} iterations: version {}, smoothed loss {:.4}",
        summary.dir.display(),
        summary.manifest.iteration,
        summary.manifest.version,
        summary.smoothed_loss
    );
    Ok(())
}

fn candle_device() -> Device {
    Device::Cpu
}
