//! `drfsearch cycle`'s options (the `clap` feature): the flags of the whole development
//! cycle in one process, every input checked before any work starts ([`CycleArgs::check`]),
//! and the [`CycleConfig`] they describe ([`CycleArgs::config`]): the base policy (the shipped
//! `small` checkpoint unless `--base`), a fresh database, the coordinator's settings, the
//! trainer, and the search batch of every (scene, start) of the synthetic dataset and the
//! sample's starts.

use std::path::{Path, PathBuf};

use drfsearch_coordinator::flags::{CoordinatorConfigArgs, LOOPBACK_IDLE_POLL};
use drfsearch_proto::v1 as pb;
use drfsearch_sim::dataset::{self, DatasetError, Resolved, SyntheticDefault};
use drfsearch_sim::files::write_atomic;
use drfsearch_sim::flags::{IndexList, parse_list};
use drfsearch_worker::policy::publish::{PublishError, read_checkpoint};
use drfsearch_worker::service::WorkerConfig;
use drfsearch_worker::service::options::{OptionsError, WorkerOptions};
use drfsearch_worker::trainer::options::{self as trainer_options, TrainerOptions};

use crate::cycle::CycleConfig;
use crate::serve::SetupError;

/// An input of the cycle that cannot be used, named by its flag, or a file that could not be
/// written.
#[derive(Debug, thiserror::Error)]
pub enum CycleArgsError {
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Dataset(Box<DatasetError>),
    #[error("--base {}", dir.display())]
    Base {
        dir: PathBuf,
        source: Box<PublishError>,
    },
    #[error(transparent)]
    Checkpoint(Box<PublishError>),
    #[error("{what} {}", path.display())]
    Io {
        what: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Setup(Box<SetupError>),
    #[error(transparent)]
    Worker(Box<OptionsError>),
    #[error(transparent)]
    Trainer(Box<trainer_options::OptionsError>),
}

/// `?` boxes each library's error (some are large) into its variant.
macro_rules! boxed_from {
    ($($variant:ident($error:ty)),* $(,)?) => {$(
        impl From<$error> for CycleArgsError {
            fn from(e: $error) -> Self {
                CycleArgsError::$variant(Box::new(e))
            }
        }
    )*};
}

boxed_from!(
    Dataset(DatasetError),
    Checkpoint(PublishError),
    Setup(SetupError),
    Worker(OptionsError),
    Trainer(trainer_options::OptionsError),
);

/// A `map_err` for an I/O error while doing `what` to `path`.
fn io(what: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> CycleArgsError {
    let path = path.to_path_buf();
    move |source| CycleArgsError::Io { what, path, source }
}

/// The base policy shipped with the repository (see `assets/policies/README.md`), embedded in
/// the binary so an installed `drfsearch` needs no source tree: written to `<out>/base`.
fn shipped_base(out: &Path) -> Result<PathBuf, CycleArgsError> {
    const MANIFEST: &[u8] = include_bytes!("../../assets/policies/il-small-synth101/manifest.json");
    const WEIGHTS: &[u8] =
        include_bytes!("../../assets/policies/il-small-synth101/weights.safetensors");
    let dir = out.join("base");
    std::fs::create_dir_all(&dir).map_err(io("creating", &dir))?;
    for (name, bytes) in [
        ("weights.safetensors", WEIGHTS),
        ("manifest.json", MANIFEST),
    ] {
        let path = dir.join(name);
        write_atomic(&path, bytes).map_err(io("writing", &path))?;
    }
    Ok(dir)
}

/// `drfsearch cycle`.
#[derive(Debug, clap::Args)]
pub struct CycleArgs {
    /// Output folder: database, datasets, the trainer's work, the GIF and `table2.json`.
    #[arg(long, default_value = "out/cycle", env = "DRFSEARCH_CYCLE_OUT")]
    pub out: PathBuf,
    /// The base policy checkpoint folder (default: the shipped `small` policy trained on the
    /// seeded synthetic dataset).
    #[arg(long, env = "DRFSEARCH_BASE")]
    pub base: Option<PathBuf>,
    /// Scenes of the synthetic training dataset (seeded; the shipped base was trained on 60
    /// scenes of seed 101).
    #[arg(long, default_value_t = 60, env = "DRFSEARCH_SYNTH_SCENES")]
    pub synth_scenes: usize,
    #[arg(long, default_value_t = 101, env = "DRFSEARCH_SYNTH_SEED")]
    pub synth_seed: u64,
    /// Synthetic scenes searched (indices or ranges).
    #[arg(long, default_value = "0-11", value_parser = parse_list, env = "DRFSEARCH_CYCLE_SCENES")]
    pub scenes: IndexList,
    /// Window starts searched in each scene (at least 10: demonstrations keep 10 logged
    /// frames before the window).
    #[arg(long, default_value = "10,50", value_parser = parse_list, env = "DRFSEARCH_CYCLE_STARTS")]
    pub starts: IndexList,
    /// The real Lyft sample (its scene 0) whose windows are searched beside the synthetic ones
    /// (default: `DRFSEARCH_LYFT_SAMPLE`, or the sample beside the checkout; with neither, the
    /// synthetic windows alone).
    #[arg(long, visible_alias = "data", env = "DRFSEARCH_DATA")]
    pub sample: Option<PathBuf>,
    /// Window starts searched in the real sample scene.
    #[arg(long, default_value = "10,60,110", value_parser = parse_list, env = "DRFSEARCH_SAMPLE_STARTS")]
    pub sample_starts: IndexList,
    /// M: agents given a DRF behaviour (2^M combinations per window).
    #[arg(long, default_value_t = 4, env = "DRFSEARCH_AGENTS")]
    pub agents: u32,
    /// Search workers in this process.
    #[arg(long, default_value_t = 2, env = "DRFSEARCH_WORKERS")]
    pub workers: u32,
    #[command(flatten)]
    pub trainer: TrainerOptions,
    #[command(flatten)]
    pub worker: WorkerOptions,
    /// Share of the searched scenes held out for validation, in [0, 1]: chosen by scene (every
    /// window of a scene goes the same way) from a SHA-256 of the seed and the scene, never
    /// trained on by any generation. 0: Table 2 on the in-sample windows only.
    #[arg(long, default_value_t = 0.25, value_parser = fraction, env = "DRFSEARCH_VALIDATION_FRACTION")]
    pub validation_fraction: f64,
    #[arg(long, default_value_t = 7, env = "DRFSEARCH_VALIDATION_SEED")]
    pub validation_seed: u64,
    /// How the child trains on the critical scenarios: `dagger` (the policy drives them in
    /// their critical traffic, the DRF-controlled ego queried from every state it reaches gives
    /// the targets) or `demonstrations` (the DRF ego's unrolls, replayed like the logs).
    #[arg(long, default_value = "dagger", value_parser = fine_tuning_mode, env = "DRFSEARCH_FINE_TUNING")]
    pub fine_tuning: pb::FineTuningMode,
    /// Train no control arm (by default each round also fine-tunes the parent with the same
    /// iterations and seed without the critical data, and Table 2 compares the child with it).
    #[arg(long, env = "DRFSEARCH_NO_CONTROL")]
    pub no_control: bool,
    /// Rounds in the lineage: each next generation retrains the previous child on its own
    /// critical picks of the training windows.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=10), env = "DRFSEARCH_GENERATIONS")]
    pub generations: u32,
    /// Print Table 2 as JSON on stdout instead of a table.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

/// A share in [0, 1].
fn fraction(s: &str) -> Result<f64, String> {
    let f: f64 = s.parse().map_err(|e| format!("{e}"))?;
    if (0.0..=1.0).contains(&f) {
        Ok(f)
    } else {
        Err(format!("{f} is not in [0, 1]"))
    }
}

impl CycleArgs {
    /// The seeded synthetic dataset the cycle searches and trains on.
    pub fn synthetic(&self) -> SyntheticDefault {
        SyntheticDefault {
            scenes: self.synth_scenes,
            seed: self.synth_seed,
        }
    }

    /// Resolves and checks every input before any work starts: the window starts, the sample
    /// (`None`: none found, the caller says so), the base checkpoint and the held-out split
    /// (the coordinator checks it again). Returns the sample's absolute path.
    pub fn check(&self) -> Result<Option<PathBuf>, CycleArgsError> {
        if !self
            .starts
            .0
            .iter()
            .chain(&self.sample_starts.0)
            .all(|s| *s >= 10)
        {
            return Err(CycleArgsError::Invalid(
                "window starts must be at least 10 (demonstrations keep 10 logged frames before \
                 them)"
                    .into(),
            ));
        }
        let sample = match dataset::resolve(self.sample.as_deref()) {
            Resolved::NotFound => None,
            Resolved::Named(path) | Resolved::Sample(path) => {
                dataset::open("--data", &path)?;
                Some(std::path::absolute(&path).map_err(io("resolving", &path))?)
            }
        };
        if let Some(b) = &self.base {
            read_checkpoint(b).map_err(|source| CycleArgsError::Base {
                dir: b.clone(),
                source: Box::new(source),
            })?;
        }
        let distinct = self.scenes.0.len() + usize::from(sample.is_some());
        let held = drfsearch_coordinator::cycle::held_out_count(distinct, self.validation_fraction);
        if held >= distinct {
            return Err(CycleArgsError::Invalid(format!(
                "--validation-fraction {} holds out all {distinct} distinct scenes searched: no \
                 scene is left to train on (pass a smaller share, or more --scenes)",
                self.validation_fraction
            )));
        }
        Ok(sample)
    }

    /// The cycle under `out` (an absolute folder) on the synthetic dataset at `synth` and the
    /// `sample`: the base written there unless `--base`, the database `out/cycle.db` removed
    /// if it is there, the coordinator's and trainer's settings and the search request.
    /// Returns the configuration and the base's policy version.
    pub fn config(
        &self,
        out: &Path,
        synth: &Path,
        sample: Option<&Path>,
    ) -> Result<(CycleConfig, String), CycleArgsError> {
        let base = match &self.base {
            Some(b) => b.clone(),
            None => shipped_base(out)?,
        };
        let db = out.join("cycle.db");
        for f in ["", "-wal", "-shm"] {
            let p = PathBuf::from(format!("{}{f}", db.display()));
            if p.exists() {
                std::fs::remove_file(&p).map_err(io("removing", &p))?;
            }
        }
        let mut trainer_opts = self.trainer.clone();
        let datasets: Vec<&Path> = std::iter::once(synth).chain(sample).collect();
        if trainer_opts.train_data.is_empty() {
            trainer_opts.train_data = datasets.iter().map(|p| p.to_path_buf()).collect();
        }
        let config = CoordinatorConfigArgs {
            register_checkpoint: Some(base.clone()),
            max_generations: self.generations,
            ..CoordinatorConfigArgs::defaults(db.clone())
        }
        .with_default_roots(&datasets);
        let trainer =
            trainer_options::config(&trainer_opts, "", "cycle-trainer", out.join("trainer"))?;
        let base_version = read_checkpoint(&base)?.version;
        let cfg = CycleConfig {
            db,
            setup: crate::serve::setup(&config, LOOPBACK_IDLE_POLL)?,
            workers: self.workers,
            worker: self
                .worker
                .config(&WorkerConfig::default().coordinator, None)?,
            trainer,
            base,
            request: search_request(self, synth, sample, &base_version),
            generations: self.generations,
            out: out.to_path_buf(),
        };
        Ok((cfg, base_version))
    }
}

/// The search batch: every (scene, start) of the synthetic dataset and the sample's starts.
fn search_request(
    a: &CycleArgs,
    synth: &Path,
    sample: Option<&Path>,
    policy: &str,
) -> pb::SubmitBatchRequest {
    let dataset = |path: &Path, scene: u32, start: u32| pb::SceneInput {
        source: Some(pb::scene_input::Source::Dataset(pb::DatasetSceneRef {
            dataset_path: path.to_string_lossy().into_owned(),
            scene_index: scene,
            start_frame: start,
        })),
        ..Default::default()
    };
    let mut scenes = Vec::new();
    for s in &a.scenes.0 {
        for st in &a.starts.0 {
            scenes.push(dataset(synth, *s, *st));
        }
    }
    if let Some(p) = sample {
        for st in &a.sample_starts.0 {
            scenes.push(dataset(p, 0, *st));
        }
    }
    pb::SubmitBatchRequest {
        scenes,
        settings: Some(pb::SearchSettings {
            agents: a.agents,
            radius_m: 60.0,
            allow_fewer: true,
            steps: 40,
            ..Default::default()
        }),
        policy_version: policy.to_string(),
        idempotency_key: String::new(),
        label: "cycle search".into(),
        cycle: Some(pb::CycleSettings {
            validation_fraction: a.validation_fraction,
            validation_seed: a.validation_seed,
            control: !a.no_control,
            generations: Some(a.generations),
            fine_tuning: Some(pb::FineTuning {
                mode: a.fine_tuning.into(),
                ..Default::default()
            }),
            ..Default::default()
        }),
    }
}

/// `--fine-tuning`: `dagger` or `demonstrations`.
fn fine_tuning_mode(s: &str) -> Result<pb::FineTuningMode, String> {
    match s {
        "dagger" => Ok(pb::FineTuningMode::Dagger),
        "demonstrations" => Ok(pb::FineTuningMode::Demonstrations),
        other => Err(format!(
            "unknown fine-tuning mode `{other}`: expected `dagger` or `demonstrations`"
        )),
    }
}
