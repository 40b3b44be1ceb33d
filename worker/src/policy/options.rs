//! The policy's command-line options (the `clap` feature): which ego drives ([`EgoArgs`]:
//! scripted or a checkpoint), `drfsearch eval`'s policies and windows ([`EvalArgs`]), `drfsearch critical`'s windows
//! ([`CriticalArgs`]), and
//! `drfsearch train`'s run: its flags, checked by flag and
//! mapped onto a [`TrainConfig`], and the [`Trainer`] they describe (new, resumed or
//! fine-tuned, with its data, augmented windows and DAgger critical windows loaded). The
//! binary prints the run's progress.

use std::path::{Path, PathBuf};

use drfsearch_sim::augment::BehaviourError;
use drfsearch_sim::dataset::{NoDefaultDataset, default_dataset};
use drfsearch_sim::drf::BinaryPalette;
use drfsearch_sim::flags::behaviour_set;
use drfsearch_sim::metrics::MetricsConfig;
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::search::SelectionConfig;
use drfsearch_sim::search::windows::{Starts, WindowPlan};

use crate::policy::eval::eval_windows;
use crate::policy::run::{self, RunError};
use crate::policy::table::{LoadWindowsError, TableConfig, TableWindow, load_windows};
use crate::policy::{
    AugmentationMode, DaggerConfig, Device, HeadKind, IlPolicy, InferenceOptions, ModelConfig,
    Preset, TrainConfig, Trainer,
};

/// A flag out of range (the message names it), an unknown expert, no data, a failed load.
#[derive(Debug, thiserror::Error)]
pub enum OptionsError {
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Behaviour(#[from] BehaviourError),
    #[error(transparent)]
    Data(#[from] NoDefaultDataset),
    #[error(transparent)]
    Policy(#[from] crate::policy::Error),
    #[error(transparent)]
    Run(#[from] RunError),
    #[error("loading policy checkpoint {}", dir.display())]
    LoadCheckpoint {
        dir: PathBuf,
        source: crate::policy::Error,
    },
    #[error(transparent)]
    Dataset(#[from] drfsearch_sim::dataset::DatasetError),
    #[error(transparent)]
    Windows(#[from] LoadWindowsError),
    #[error("--dagger {}", path.display())]
    Dagger { path: PathBuf, source: RunError },
}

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
        default_value_t = crate::policy::table::HISTORY,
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

fn data_paths(given: &[PathBuf]) -> Result<Vec<PathBuf>, NoDefaultDataset> {
    if given.is_empty() {
        Ok(vec![default_dataset()?])
    } else {
        Ok(given.to_vec())
    }
}

/// The flags `TrainConfig::validate` would only name by field, checked by flag.
fn check_flags(args: &TrainArgs) -> Result<(), OptionsError> {
    let bad = |m: String| Err(OptionsError::Invalid(m));
    if let Some(f) = args.augmented_fraction
        && !(f.is_finite() && (0.0..=1.0).contains(&f))
    {
        return bad(format!("--augmented-fraction {f} is outside [0, 1]"));
    }
    if args.augmented_ramp > args.iterations {
        return bad(format!(
            "--augmented-ramp {} is longer than the run (--iterations {})",
            args.augmented_ramp, args.iterations
        ));
    }
    if args.dagger_query_every < 1 {
        return bad("--dagger-query-every must be at least 1".into());
    }
    Ok(())
}

impl TrainArgs {
    /// The run's configuration, every flag checked (by its name) before anything is read.
    pub fn config(&self) -> Result<TrainConfig, OptionsError> {
        let args = self;
        check_flags(args)?;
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
        Ok(cfg)
    }

    /// The trainer of `cfg` ([`Self::config`]): resumed, fine-tuned or new, on the data the
    /// flags name.
    pub fn trainer(&self, cfg: &TrainConfig, device: &Device) -> Result<Trainer, OptionsError> {
        let args = self;
        let preset: Preset = args.preset.parse()?;
        let head: HeadKind = args.head.parse()?;
        let paths = data_paths(&args.data)?;
        // The expert is looked up before any data is read: a typo fails at once.
        let expert = match &args.dagger {
            Some(_) => Some(behaviour_set(args.behaviours.as_ref())?.get(&args.expert)?),
            None => None,
        };
        let (mut data, prints) = run::training_data(&paths, &args.augmented, cfg, args.stride)?;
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
                .map_err(|source| OptionsError::Dagger {
                    path: picks.clone(),
                    source,
                })?,
            );
        }
        let trainer = if let Some(dir) = &args.resume {
            Trainer::resume(dir, Some(cfg), data, prints, device)?
        } else if let Some(dir) = &args.fine_tune {
            Trainer::fine_tune(dir, cfg, data, prints, device)?
        } else {
            Trainer::new(
                &ModelConfig::preset(preset, head),
                cfg,
                data,
                prints,
                device,
            )?
        };
        Ok(trainer)
    }
}

/// Which ego policy drives: a scripted one, or a trained checkpoint.
#[derive(Debug, Clone, clap::Args)]
pub struct EgoArgs {
    /// Scripted ego: `replay`, `stop` or `advance:<metres per step>` (ignored with --policy).
    #[arg(long, default_value = "replay", env = "DRFSEARCH_EGO")]
    pub ego: drfsearch_sim::rollout::ScriptedEgo,
    /// A trained policy checkpoint folder (from `drfsearch train`) to drive the ego instead.
    #[arg(long, env = "DRFSEARCH_POLICY")]
    pub policy: Option<PathBuf>,
}

impl EgoArgs {
    /// The selected policy, loaded (a checkpoint is verified against its manifest's SHA-256).
    pub fn load(&self) -> Result<Box<dyn drfsearch_sim::rollout::EgoPolicy>, OptionsError> {
        match &self.policy {
            None => Ok(Box::new(self.ego)),
            Some(dir) => {
                let opts = crate::policy::InferenceOptions::default();
                let p = crate::policy::IlPolicy::load(dir, &opts).map_err(|source| {
                    OptionsError::LoadCheckpoint {
                        dir: dir.clone(),
                        source,
                    }
                })?;
                Ok(Box::new(p))
            }
        }
    }
}

/// `drfsearch eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Checkpoint folder of the policy to evaluate.
    #[arg(long, env = "DRFSEARCH_POLICY")]
    pub policy: PathBuf,
    /// A second checkpoint, shown side by side (with --critical: and compared window by
    /// window).
    #[arg(long, env = "DRFSEARCH_COMPARE")]
    pub compare: Option<PathBuf>,
    /// Critical picks (JSON: a list of picks, `{"picks": [...]}`, `drfsearch critical` or
    /// `drfsearch results --json` output): print Table 2 on them instead of Table 1.
    #[arg(long, env = "DRFSEARCH_CRITICAL", value_name = "PICKS.json")]
    pub critical: Option<PathBuf>,
    /// Lyft-format zarr dataset (default: the sample).
    #[arg(long, env = "DRFSEARCH_DATA")]
    pub data: Option<PathBuf>,
    #[command(flatten)]
    pub steps: drfsearch_sim::flags::Steps,
    /// Frames between scenario starts (Table 1; default: the scenario length, no overlap).
    #[arg(long, env = "DRFSEARCH_EVAL_STRIDE")]
    pub stride: Option<usize>,
    /// At most this many scenarios, or picks with --critical (0 = all).
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_MAX_SCENARIOS")]
    pub max_scenarios: usize,
    /// Logged frames kept before a pick's window (fewer near the scene start). Keep the
    /// search's value (3 for `search` and `critical`, and batches by default): a DRF agent's
    /// speed limit reads every kept frame, so another value replays a slightly different
    /// scenario.
    #[arg(long, default_value_t = crate::policy::table::HISTORY, env = "DRFSEARCH_HISTORY")]
    pub history: usize,
    /// Picks that give `m` instead of track ids: only vehicles within this distance (m).
    #[arg(long, default_value_t = 60.0, env = "DRFSEARCH_RADIUS")]
    pub radius: f64,
    /// Picks that give `m` instead of track ids: skip vehicles slower than this (m/s).
    #[arg(long, default_value_t = 1.0, env = "DRFSEARCH_MIN_SPEED")]
    pub min_speed: f64,
    /// Discordant windows listed per column in the table (--json lists all).
    #[arg(long, default_value_t = 10, env = "DRFSEARCH_SHOW_IDS")]
    pub show_ids: usize,
    /// Instances per batched forward pass.
    #[arg(long, default_value_t = 64, env = "DRFSEARCH_EVAL_BATCH")]
    pub batch: usize,
    /// Aggressive driving: the ego's perceived risk must exceed this...
    #[arg(long, default_value_t = 1e5, env = "DRFSEARCH_AGGRESSIVE_RISK")]
    pub aggressive_risk: f64,
    /// ... in more than this fraction of the simulated frames (the follow-up's 0.5; 0 = in
    /// any frame, the seed paper's wording).
    #[arg(long, default_value_t = 0.5, env = "DRFSEARCH_AGGRESSIVE_FRACTION")]
    pub aggressive_fraction: f64,
    /// CPU threads for inference.
    #[arg(long, default_value_t = 1, env = "DRFSEARCH_THREADS")]
    pub threads: usize,
    /// Print JSON instead of a table.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

impl EvalArgs {
    /// The policy and, with --compare, the second one, each on --threads threads.
    pub fn policies(&self) -> Result<Vec<IlPolicy>, OptionsError> {
        let load = |dir: &PathBuf| {
            let opts = InferenceOptions {
                threads: self.threads,
                ..InferenceOptions::default()
            };
            IlPolicy::load(dir, &opts).map_err(|source| OptionsError::LoadCheckpoint {
                dir: dir.clone(),
                source,
            })
        };
        let mut out = vec![load(&self.policy)?];
        if let Some(c) = &self.compare {
            out.push(load(c)?);
        }
        Ok(out)
    }

    /// The validators' thresholds, with the aggressive-driving rule from the flags.
    pub fn metrics_config(&self) -> MetricsConfig {
        MetricsConfig {
            aggressive_driving: drfsearch_sim::drf::AggressiveDrivingConfig {
                threshold: self.aggressive_risk,
                fraction: self.aggressive_fraction,
            },
            ..MetricsConfig::default()
        }
    }

    /// Table 1's log-replay windows of the dataset at `path`: every --stride frames of every
    /// scene, at most --max-scenarios.
    pub fn table1_scenarios(&self, path: &Path) -> Result<Vec<Scenario>, OptionsError> {
        let scenes = drfsearch_sim::dataset::load_scenes("--data", path, None)?;
        let steps = self.steps.count();
        let stride = self.stride.unwrap_or(steps);
        let mut scenarios: Vec<Scenario> = scenes
            .iter()
            .flat_map(|s| eval_windows(s, steps, stride))
            .collect();
        if self.max_scenarios > 0 {
            scenarios.truncate(self.max_scenarios);
        }
        if scenarios.is_empty() {
            return Err(OptionsError::Invalid(format!(
                "{}: no scenario of {steps} steps",
                path.display()
            )));
        }
        Ok(scenarios)
    }

    /// Table 2's windows: the critical picks of `picks` resolved on the dataset at `data`.
    pub fn table2_windows(
        &self,
        data: &Path,
        picks: &Path,
    ) -> Result<Vec<TableWindow>, OptionsError> {
        let selection = SelectionConfig {
            radius: self.radius,
            min_logged_speed: self.min_speed,
            ..SelectionConfig::default()
        };
        Ok(load_windows(
            picks,
            data,
            self.history,
            &selection,
            self.max_scenarios,
        )?)
    }

    /// How Table 2's windows are evaluated.
    pub fn table_config(&self) -> TableConfig {
        TableConfig {
            batch: self.batch,
            metrics: self.metrics_config(),
            ..TableConfig::default()
        }
    }
}

/// `drfsearch critical`.
#[derive(Debug, clap::Args)]
pub struct CriticalArgs {
    /// Lyft-format zarr dataset (default: the real sample).
    #[arg(long, env = "DRFSEARCH_DATA")]
    pub data: Option<PathBuf>,
    /// Scene indices: a list and/or ranges, e.g. `0-99` or `0,2,5-7` (default: every scene).
    #[arg(long, value_parser = drfsearch_sim::flags::parse_list, env = "DRFSEARCH_SCENES")]
    pub scenes: Option<drfsearch_sim::flags::IndexList>,
    /// A window every N frames of each scene, from frame --history on (default: --steps, so
    /// windows do not overlap).
    #[arg(long, env = "DRFSEARCH_START_EVERY", conflicts_with = "starts")]
    pub start_every: Option<usize>,
    /// Explicit start frames in every scene, e.g. `10,60,110` (starts a scene is too short
    /// for are skipped and counted).
    #[arg(long, value_parser = drfsearch_sim::flags::parse_list, env = "DRFSEARCH_STARTS")]
    pub starts: Option<drfsearch_sim::flags::IndexList>,
    #[command(flatten)]
    pub steps: drfsearch_sim::flags::Steps,
    /// Logged frames the scene must have before a window's start (by default what `augment`
    /// writes before a demonstration, so that every pick can become one). The searched window
    /// itself keeps 3, as `search` and `eval --critical` do.
    #[arg(long, default_value_t = drfsearch_sim::augment::DEMONSTRATION_HISTORY, env = "DRFSEARCH_HISTORY")]
    pub history: usize,
    #[command(flatten)]
    pub search: drfsearch_sim::flags::SearchArgs,
    #[command(flatten)]
    pub ego: EgoArgs,
    /// Where to write the critical picks (JSON: the dataset with its fingerprint, the policy
    /// and the list of picks; written to a temporary file, then renamed).
    #[arg(long, env = "DRFSEARCH_PICKS_OUT", value_name = "PICKS.json")]
    pub out: PathBuf,
    /// Also write the per-window report (critical cost, accidents, skipped windows) as JSON.
    #[arg(long, env = "DRFSEARCH_REPORT")]
    pub report: Option<PathBuf>,
    /// Only write picks whose critical unroll has an accident.
    #[arg(long, env = "DRFSEARCH_ACCIDENTS_ONLY")]
    pub accidents_only: bool,
    /// Search at most this many windows, in scene then start order (0 = all).
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_MAX_WINDOWS")]
    pub max_windows: usize,
    /// Print the report as JSON on stdout instead of the summary.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

impl CriticalArgs {
    /// The scenes the flags name (`None`: every scene).
    pub fn scene_indices(&self) -> Option<Vec<usize>> {
        self.scenes
            .as_ref()
            .map(|l| l.0.iter().map(|&i| i as usize).collect())
    }

    /// Which windows of those scenes are searched: the windows keep what `search`, default
    /// batches and `eval --critical` keep, so a pick replays bit for bit there (a DRF agent's
    /// speed limit reads every kept frame).
    pub fn plan(&self) -> WindowPlan {
        WindowPlan {
            starts: match &self.starts {
                Some(l) => Starts::List(l.0.iter().map(|&i| i as usize).collect()),
                None => Starts::Every(self.start_every.unwrap_or(self.steps.count())),
            },
            steps: self.steps.count(),
            min_history: self.history,
            history: crate::policy::table::HISTORY,
            future: crate::policy::table::FUTURE,
            max_windows: self.max_windows,
        }
    }
}
