//! Arguments and helpers shared by several subcommands: choosing a dataset and a scenario,
//! tables.

use std::path::PathBuf;

use anyhow::Context;
use drfsearch_sim::scenario::{Scenario, ScenarioConfig};

/// How long a window is, in one of two counts (every command with a window shares them):
/// `--steps N` is drfsearch's count, `--frames N` l5kit's (`num_simulation_steps = N`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::Args)]
pub struct Steps {
    /// Number of 0.1 s steps to unroll after the logged start state: N steps give N + 1 frames
    /// (frame 0 is the logged start), and every per-frame metric covers frames 0..=N. l5kit's
    /// `num_simulation_steps = N` unrolls N frames in all: ask for that with `--frames N`.
    #[arg(
        long = "steps",
        default_value_t = 40,
        env = "DRFSEARCH_STEPS",
        conflicts_with = "frames",
        value_parser = clap::value_parser!(u32).range(1..)
    )]
    steps: u32,
    /// Frames of the window in all, the logged start frame included, as l5kit counts them
    /// (`num_simulation_steps = N`): `--frames N` is `--steps N-1`. At least 2.
    #[arg(
        long = "frames",
        env = "DRFSEARCH_FRAMES",
        value_parser = clap::value_parser!(u32).range(2..)
    )]
    frames: Option<u32>,
}

impl Steps {
    /// Simulated steps (frames minus the logged start frame).
    pub fn get(&self) -> u32 {
        self.frames.map_or(self.steps, |f| f - 1)
    }

    /// [`Steps::get`] as a count.
    pub fn count(&self) -> usize {
        self.get() as usize
    }
}

/// Which scenario to unroll.
#[derive(Debug, Clone, clap::Args)]
pub struct ScenarioArgs {
    /// Lyft-format zarr dataset (default: the real sample beside the checkout).
    #[arg(long, env = "DRFSEARCH_DATA")]
    pub data: Option<PathBuf>,
    /// Scene index in the dataset.
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_SCENE")]
    pub scene: usize,
    /// Scene-local frame index of the first step.
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_START")]
    pub start: usize,
    #[command(flatten)]
    pub steps: Steps,
}

impl ScenarioArgs {
    /// `--data`, or the sample found at run time ([`crate::dataset`]).
    pub fn dataset_path(&self) -> Result<PathBuf, crate::dataset::NoDefaultDataset> {
        crate::dataset::dataset_or_default(self.data.as_deref())
    }

    /// Opens the dataset and cuts the scenario window.
    pub fn load(&self) -> anyhow::Result<Scenario> {
        let path = self.dataset_path()?;
        let ds = crate::dataset::open("--data", &path)?;
        let scene = ds
            .load_scene(self.scene)
            .with_context(|| format!("loading scene {}", self.scene))?;
        let cfg = ScenarioConfig {
            start_frame: self.start,
            steps: self.steps.count(),
            ..ScenarioConfig::default()
        };
        Ok(Scenario::from_scene(&scene, &cfg)?)
    }
}

/// A table with the house style.
pub fn table(header: &[&str]) -> comfy_table::Table {
    let mut t = comfy_table::Table::new();
    t.load_preset(comfy_table::presets::UTF8_FULL_CONDENSED);
    t.set_header(header.iter().copied());
    t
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
    pub fn load(&self) -> anyhow::Result<Box<dyn drfsearch_sim::rollout::EgoPolicy>> {
        match &self.policy {
            None => Ok(Box::new(self.ego)),
            Some(dir) => {
                let opts = drfsearch_worker::policy::InferenceOptions::default();
                let p = drfsearch_worker::policy::IlPolicy::load(dir, &opts)
                    .with_context(|| format!("loading policy checkpoint {}", dir.display()))?;
                Ok(Box::new(p))
            }
        }
    }
}

/// `s` with control characters replaced by spaces: text from the coordinator (a worker's
/// failure reason) printed to a terminal must not carry escape sequences that move the cursor,
/// rewrite earlier lines or change the terminal's title.
pub fn printable(s: &str) -> String {
    s.chars()
        .map(|c| if c.is_control() { ' ' } else { c })
        .collect()
}
