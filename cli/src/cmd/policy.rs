//! `drfsearch train`: closed-loop training of the imitation-learning policy with offline expert
//! queries (`drfsearch eval` is in [`super::eval`]). Flags become a `TrainConfig`; loading the
//! datasets, the loop and its checkpoint cadence are `drfsearch_worker::policy::run`, which a
//! trainer process calls too; this module prints the progress.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use drfsearch_sim::drf::BinaryPalette;
use drfsearch_sim::search::SelectionConfig;
use drfsearch_worker::policy::run::{self, RunEvent};
use drfsearch_worker::policy::{
    AugmentationMode, DaggerConfig, Device, HeadKind, ModelConfig, Preset, TrainConfig, Trainer,
};

use crate::cmd::augment::behaviour_set;
use crate::progress::Progress;

/// `drfsearch train`.
#[derive(Debug, clap::Args)]
#[command(group = clap::ArgGroup::new("augmentation").args(["augmented", "dagger"]))]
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
    /// DAgger fine-tuning in critical traffic: critical picks (JSON: `drfsearch critical`'s
    /// output, or any list of picks) of --dagger-data. The policy drives each pick's window
    /// with its DRF agents reacting live, and the DRF ego showing --expert is queried from the
    /// states it reaches for the targets; the manifest records the picks' fingerprint.
    #[arg(
        long,
        env = "DRFSEARCH_DAGGER",
        value_name = "PICKS.json",
        conflicts_with = "augmented"
    )]
    pub dagger: Option<PathBuf>,
    /// The dataset the --dagger picks were searched on (default: the first --data).
    #[arg(long, env = "DRFSEARCH_DAGGER_DATA", requires = "dagger")]
    pub dagger_data: Option<PathBuf>,
    /// The DAgger expert: the DRF-controlled ego with this desired behaviour (`drfsearch
    /// behaviours` lists them).
    #[arg(long, default_value = "drf-only", env = "DRFSEARCH_EXPERT")]
    pub expert: String,
    /// More behaviours for --expert (TOML, as `drfsearch behaviours --behaviours` reads).
    #[arg(long, env = "DRFSEARCH_BEHAVIOURS")]
    pub behaviours: Option<PathBuf>,
    /// Query the DAgger expert from every N-th state of a critical window.
    #[arg(
        long,
        default_value_t = DaggerConfig::default().query_every,
        env = "DRFSEARCH_DAGGER_QUERY_EVERY",
        value_name = "N"
    )]
    pub dagger_query_every: usize,
    /// Logged frames kept before each --dagger pick's window: the search's --history (a DRF
    /// agent's speed limit reads every kept frame, so another value drives a slightly
    /// different scenario).
    #[arg(
        long,
        default_value_t = drfsearch_worker::policy::table::HISTORY,
        env = "DRFSEARCH_DAGGER_HISTORY",
        requires = "dagger",
        value_name = "FRAMES"
    )]
    pub dagger_history: usize,
    /// Share of every batch drawn from the --augmented or --dagger windows, in [0, 1]
    /// (rounded to whole windows: 0.4 of a batch of 6 is 2). Default 0.4.
    #[arg(
        long,
        env = "DRFSEARCH_AUGMENTED_FRACTION",
        requires = "augmentation",
        value_name = "F"
    )]
    pub augmented_fraction: Option<f64>,
    /// Iterations over which that share rises linearly from none to --augmented-fraction (as
    /// CAT ramps its adversarial share); 0: the whole share from the first iteration. At most
    /// --iterations.
    #[arg(
        long,
        default_value_t = 0,
        env = "DRFSEARCH_AUGMENTED_RAMP",
        requires = "augmentation",
        value_name = "N"
    )]
    pub augmented_ramp: u64,
    /// Write the learning curve as CSV: per iteration the loss, the states in it, and of those
    /// the critical ones (DAgger) with their own loss.
    #[arg(long, env = "DRFSEARCH_CURVE", value_name = "FILE.csv")]
    pub curve: Option<PathBuf>,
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

/// The flags `TrainConfig::validate` would only name by field, checked by flag.
fn check_flags(args: &TrainArgs) -> anyhow::Result<()> {
    if let Some(f) = args.augmented_fraction {
        anyhow::ensure!(
            f.is_finite() && (0.0..=1.0).contains(&f),
            "--augmented-fraction {f} is outside [0, 1]"
        );
    }
    anyhow::ensure!(
        args.augmented_ramp <= args.iterations,
        "--augmented-ramp {} is longer than the run (--iterations {})",
        args.augmented_ramp,
        args.iterations
    );
    anyhow::ensure!(
        args.dagger_query_every >= 1,
        "--dagger-query-every must be at least 1"
    );
    Ok(())
}

pub fn run_train(args: TrainArgs) -> anyhow::Result<()> {
    check_flags(&args)?;
    let preset: Preset = args.preset.parse()?;
    let head: HeadKind = args.head.parse()?;
    let augmenting = !args.augmented.is_empty() || args.dagger.is_some();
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
        augmented_fraction: match (augmenting, args.augmented_fraction) {
            (false, _) => 0.0,
            (true, f) => f.unwrap_or(DEFAULT_AUGMENTED_FRACTION),
        },
        augmentation_mode: if args.dagger.is_some() {
            AugmentationMode::Dagger
        } else {
            AugmentationMode::Demonstrations
        },
        augmented_ramp: args.augmented_ramp,
        dagger: DaggerConfig {
            query_every: args.dagger_query_every,
        },
    };
    cfg.validate()?;
    let paths = data_paths(&args.data)?;
    // The expert is looked up before any data is read: a typo fails at once.
    let expert = match &args.dagger {
        Some(_) => Some(behaviour_set(args.behaviours.as_ref())?.get(&args.expert)?),
        None => None,
    };
    let (mut data, prints) = run::training_data(&paths, &args.augmented, &cfg, args.stride)?;
    if let (Some(picks), Some(expert)) = (&args.dagger, expert) {
        let source = args.dagger_data.as_ref().unwrap_or(&paths[0]);
        data.critical = Some(
            run::critical_data(
                source,
                picks,
                expert,
                &BinaryPalette::default(),
                &SelectionConfig::default(),
                args.dagger_history,
            )
            .with_context(|| format!("--dagger {}", picks.display()))?,
        );
    }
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
    let ramp = match cfg.augmented_ramp {
        0 => String::new(),
        n => format!(", ramped up over the first {n} iterations"),
    };
    if let Some(a) = trainer.augmented() {
        eprintln!(
            "mixing in {} augmented windows (behaviour {}): {} of every {} per batch{ramp}",
            a.windows.len(),
            a.behaviour.as_deref().unwrap_or("unknown"),
            cfg.augmented_per_batch(),
            cfg.batch_size
        );
    }
    if let Some(c) = trainer.critical() {
        eprintln!(
            "DAgger in {} critical windows (expert: the DRF ego, {}; queried every {} steps): \
             {} of every {} per batch{ramp}",
            c.windows.len(),
            c.expert.name,
            cfg.dagger.query_every,
            cfg.augmented_per_batch(),
            cfg.batch_size
        );
    }
    let mut curve = match &args.curve {
        Some(p) => {
            let mut w = std::io::BufWriter::new(
                std::fs::File::create(p).with_context(|| format!("--curve {}", p.display()))?,
            );
            writeln!(w, "iteration,loss,states,critical_states,critical_loss")?;
            Some(w)
        }
        None => None,
    };
    let mut curve_error = None;
    let pb = Progress::bar(
        cfg.iterations.saturating_sub(trainer.iteration()),
        "training",
    );
    let summary = run::run_to_end(&mut trainer, &args.out, |e| match e {
        RunEvent::Step {
            smoothed_loss,
            stats,
        } => {
            if let Some(w) = curve.as_mut() {
                let line = writeln!(
                    w,
                    "{},{},{},{},{}",
                    stats.iteration,
                    stats.loss,
                    stats.states,
                    stats.critical_states,
                    stats.critical_loss
                );
                if let Err(e) = line {
                    curve_error.get_or_insert(e);
                }
            }
            if stats.critical_states > 0 {
                pb.set_message(format!(
                    "loss {smoothed_loss:.4}, critical {:.4}",
                    stats.critical_loss
                ));
            } else {
                pb.set_message(format!("loss {smoothed_loss:.4}"));
            }
            pb.inc(1);
        }
        RunEvent::Checkpoint { dir, manifest } => pb.println(format!(
            "checkpoint {} (version {})",
            dir.display(),
            manifest.version
        )),
    })?;
    pb.finish_and_clear();
    if let Some(e) = curve_error {
        return Err(e).context("writing --curve");
    }
    if let Some(mut w) = curve {
        w.flush().context("writing --curve")?;
    }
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

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        args: TrainArgs,
    }

    /// `drfsearch train` with `flags` writing to `out`.
    fn train(out: &std::path::Path, flags: &[&str]) -> Result<TrainArgs, clap::Error> {
        let mut argv = vec!["train", "--out", out.to_str().expect("utf-8 path")];
        argv.extend_from_slice(flags);
        Cli::try_parse_from(argv).map(|c| c.args)
    }

    /// Bad augmentation flags fail naming the flag, before anything is read or written.
    #[test]
    fn bad_augmentation_flags_are_named_and_nothing_is_written() {
        let tmp = tempfile::tempdir().expect("tmp");
        let out = tmp.path().join("run");
        // No dataset is read before the flags are checked: these need none.
        let missing = tmp.path().join("no-such.zarr");
        let missing = missing.to_str().expect("utf-8");
        let cases: [(&[&str], &str); 5] = [
            (
                &["--dagger", "p.json", "--augmented-fraction", "1.5"],
                "--augmented-fraction 1.5 is outside [0, 1]",
            ),
            (
                &["--augmented", "a.zarr", "--augmented-fraction=-0.1"],
                "--augmented-fraction -0.1 is outside [0, 1]",
            ),
            (
                &[
                    "--dagger",
                    "p.json",
                    "--iterations",
                    "100",
                    "--augmented-ramp",
                    "101",
                ],
                "--augmented-ramp 101 is longer than the run (--iterations 100)",
            ),
            (
                &["--dagger", "p.json", "--dagger-query-every", "0"],
                "--dagger-query-every must be at least 1",
            ),
            (
                &["--dagger", "p.json", "--expert", "no-such-behaviour"],
                "no-such-behaviour",
            ),
        ];
        for (flags, want) in cases {
            let mut all = vec!["--data", missing];
            all.extend_from_slice(flags);
            let args = train(&out, &all).expect("parses");
            let err = format!("{:#}", run_train(args).expect_err("rejected"));
            assert!(err.contains(want), "{flags:?}: {err}");
            assert!(!out.exists(), "{flags:?} wrote {}", out.display());
        }
        // A ramp or a fraction needs data to mix in; DAgger and demonstrations exclude each
        // other.
        for flags in [
            &["--augmented-ramp", "10"][..],
            &["--augmented-fraction", "0.4"],
            &["--dagger", "p.json", "--augmented", "a.zarr"],
            &["--dagger-data", "d.zarr"],
        ] {
            let err = train(&out, flags).expect_err("refused by the parser");
            assert!(
                matches!(
                    err.kind(),
                    clap::error::ErrorKind::MissingRequiredArgument
                        | clap::error::ErrorKind::ArgumentConflict
                ),
                "{flags:?}: {err}"
            );
        }
    }
}
