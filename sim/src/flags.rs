//! Command-line arguments of the domain (the `clap` feature), shared by the binary's commands
//! and mapped onto the domain's configurations here, once: a window's length in steps or
//! l5kit frames ([`Steps`]), one scenario of a dataset ([`ScenarioArgs`]), the search's
//! settings ([`SearchArgs`] -> [`SearchConfig`]), the replay of critical picks as
//! demonstrations ([`AugmentArgs`]) and index lists such as `0,2,5-7` ([`parse_list`]).

use std::path::{Path, PathBuf};

use crate::augment::{
    AugmentConfig, BehaviourError, BehaviourSet, CriticalPick, NamedBehaviour, PickError,
};
use crate::dataset::DatasetError;
use crate::ids::TrackId;
use crate::rollout::Sharing;
use crate::scenario::{Scenario, ScenarioConfig, ScenarioError};
use crate::search::{SearchConfig, SelectionConfig};
use crate::zarr::ZarrError;

/// Why [`ScenarioArgs::load_from`] found no scenario.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioArgsError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("loading scene {scene}")]
    Scene {
        scene: usize,
        source: Box<ZarrError>,
    },
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
}

/// A list of indices given as `0,2,5-7`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IndexList(pub Vec<u32>);

/// Parses `0,2,5-7` into `[0, 2, 5, 6, 7]`.
pub fn parse_list(s: &str) -> Result<IndexList, String> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                let a: u32 = a.trim().parse().map_err(|_| format!("bad number `{a}`"))?;
                let b: u32 = b.trim().parse().map_err(|_| format!("bad number `{b}`"))?;
                if b < a || b - a > 100_000 {
                    return Err(format!("bad range `{part}`"));
                }
                out.extend(a..=b);
            }
            None => out.push(part.parse().map_err(|_| format!("bad number `{part}`"))?),
        }
    }
    if out.is_empty() {
        return Err("empty list".into());
    }
    Ok(IndexList(out))
}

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
    /// Lyft-format zarr dataset (default: the real sample beside the checkout, else the
    /// synthetic default).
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
    /// Cuts the scenario window from the dataset at `path`: what `--data` resolved to
    /// (`crate::dataset`: the flag, the sample, or the synthetic default).
    pub fn load_from(&self, path: &Path) -> Result<Scenario, ScenarioArgsError> {
        let ds = crate::dataset::open("--data", path)?;
        let scene = ds
            .load_scene(self.scene)
            .map_err(|source| ScenarioArgsError::Scene {
                scene: self.scene,
                source: Box::new(source),
            })?;
        let cfg = ScenarioConfig {
            start_frame: self.start,
            steps: self.steps.count(),
            ..ScenarioConfig::default()
        };
        Ok(Scenario::from_scene(&scene, &cfg)?)
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct SearchArgs {
    /// M: agents given a DRF behaviour (2^M combinations).
    #[arg(long, default_value_t = 6, env = "DRFSEARCH_AGENTS")]
    pub agents: usize,
    /// Only vehicles within this distance of the ego at the first frame (m).
    #[arg(long, default_value_t = 60.0, env = "DRFSEARCH_RADIUS")]
    pub radius: f64,
    /// Largest M accepted.
    #[arg(long, default_value_t = 12, env = "DRFSEARCH_MAX_AGENTS")]
    pub max_agents: usize,
    /// Search with fewer agents when the scenario has fewer candidates, instead of failing.
    #[arg(long, env = "DRFSEARCH_ALLOW_FEWER")]
    pub allow_fewer: bool,
    /// Skip vehicles whose logged speed stays below this (m/s): parked cars stay parked.
    #[arg(long, default_value_t = 1.0, env = "DRFSEARCH_MIN_SPEED")]
    pub min_speed: f64,
    /// Weight of the distance term of J.
    #[arg(long, default_value_t = 1.0, env = "DRFSEARCH_W_DISTANCE")]
    pub w_distance: f64,
    /// Weight of the accident term of J.
    #[arg(long, default_value_t = 1.0, env = "DRFSEARCH_W_ACCIDENTS")]
    pub w_accidents: f64,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_THREADS")]
    pub threads: usize,
    /// Combinations per batched unroll (fewer when that gives every thread a batch); sharing,
    /// bigger batches share more worlds.
    #[arg(long, default_value_t = 256, env = "DRFSEARCH_BATCH")]
    pub batch: usize,
    /// Plan combinations whose worlds are still identical once (`exact`) or every combination
    /// at every step (`off`); the results are the same bits either way.
    #[arg(long, value_enum, default_value_t = SharingArg::Exact, env = "DRFSEARCH_SHARING")]
    pub sharing: SharingArg,
}

/// `--sharing` ([`Sharing`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SharingArg {
    Exact,
    Off,
}

impl From<SharingArg> for Sharing {
    fn from(s: SharingArg) -> Self {
        match s {
            SharingArg::Exact => Sharing::Exact,
            SharingArg::Off => Sharing::Off,
        }
    }
}

impl SearchArgs {
    pub fn config(&self) -> SearchConfig {
        SearchConfig {
            selection: SelectionConfig {
                agents: self.agents,
                radius: self.radius,
                max_agents: self.max_agents,
                allow_fewer: self.allow_fewer,
                min_logged_speed: self.min_speed,
            },
            weights: crate::search::CostWeights {
                distance: self.w_distance,
                accidents: self.w_accidents,
            },
            batch: self.batch,
            sharing: self.sharing.into(),
            ..SearchConfig::default()
        }
    }
}

/// `drfsearch augment`.
#[derive(Debug, clap::Args)]
pub struct AugmentArgs {
    /// The dataset the picks come from (default: the real sample beside the checkout).
    #[arg(long, env = "DRFSEARCH_DATA")]
    pub data: Option<PathBuf>,
    /// Critical picks as JSON: a list of picks, `{"picks": [...]}` or `drfsearch results
    /// --json` output. Without it, one pick from --scene/--start/--agents/--combination.
    #[arg(long, env = "DRFSEARCH_PICKS", conflicts_with_all = ["combination", "track"])]
    pub picks: Option<PathBuf>,
    /// One pick: scene index.
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_SCENE")]
    pub scene: usize,
    /// One pick: scene-local start frame.
    #[arg(long, default_value_t = 10, env = "DRFSEARCH_START")]
    pub start: usize,
    #[command(flatten)]
    pub steps: Steps,
    /// One pick: M, the DRF agents (selected as the search does: nearest moving vehicles
    /// within --radius).
    #[arg(long, default_value_t = 6, env = "DRFSEARCH_AGENTS")]
    pub agents: usize,
    /// One pick: the DRF agents' track ids, nearest first, instead of selecting M.
    #[arg(long = "track", value_delimiter = ',', env = "DRFSEARCH_TRACKS")]
    pub track: Vec<u64>,
    /// One pick: the combination index (bit i set = agent i aggressive).
    #[arg(long, env = "DRFSEARCH_COMBINATION")]
    pub combination: Option<u64>,
    /// The desired behaviour of the ego (see `drfsearch behaviours`).
    #[arg(
        long,
        default_value = "assertive-when-followed",
        env = "DRFSEARCH_BEHAVIOUR"
    )]
    pub behaviour: String,
    /// A TOML file of extra or overriding behaviours.
    #[arg(long, env = "DRFSEARCH_BEHAVIOURS")]
    pub behaviours: Option<PathBuf>,
    /// Logged frames written before each window (the start frame needs this many).
    #[arg(long, default_value_t = crate::augment::DEMONSTRATION_HISTORY, env = "DRFSEARCH_HISTORY")]
    pub history: usize,
    /// Agent selection for picks that give M: vehicles within this distance (m).
    #[arg(long, default_value_t = 60.0, env = "DRFSEARCH_RADIUS")]
    pub radius: f64,
    /// Agent selection: skip vehicles whose logged speed stays below this (m/s).
    #[arg(long, default_value_t = 1.0, env = "DRFSEARCH_MIN_SPEED")]
    pub min_speed: f64,
    /// Keep only demonstrations in which the behaviour's follower rule applied (the others are
    /// rejected as `rule_inactive`).
    #[arg(long, env = "DRFSEARCH_REQUIRE_RULE")]
    pub require_rule: bool,
    /// Output zarr (written to a temporary folder beside it, then renamed).
    #[arg(
        long,
        env = "DRFSEARCH_AUGMENT_OUT",
        required_unless_present = "check_only"
    )]
    pub out: Option<PathBuf>,
    /// Replay and check every pick and report, writing nothing: how often the DRF ego itself
    /// fails in these critical scenarios (the floor a policy is compared with).
    #[arg(long, env = "DRFSEARCH_CHECK_ONLY", conflicts_with_all = ["out", "overwrite"])]
    pub check_only: bool,
    /// Replace an existing output.
    #[arg(long, env = "DRFSEARCH_OVERWRITE")]
    pub overwrite: bool,
    /// Print JSON instead of a table.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

/// `drfsearch behaviours`.
#[derive(Debug, clap::Args)]
pub struct BehavioursArgs {
    /// A TOML file of extra or overriding behaviours to list with the built-in ones.
    #[arg(long, env = "DRFSEARCH_BEHAVIOURS")]
    pub behaviours: Option<PathBuf>,
    /// Print every behaviour in full as TOML (a starting point for a behaviour file).
    #[arg(long, env = "DRFSEARCH_TOML")]
    pub toml: bool,
}

/// The built-in behaviours and those of `file`.
pub fn behaviour_set(file: Option<&PathBuf>) -> Result<BehaviourSet, BehaviourError> {
    let mut set = BehaviourSet::builtin();
    if let Some(f) = file {
        set.load(f)?;
    }
    Ok(set)
}

/// Why `augment`'s flags name no picks or no behaviour.
#[derive(Debug, thiserror::Error)]
pub enum AugmentArgsError {
    #[error("{0}")]
    Invalid(&'static str),
    #[error(transparent)]
    Behaviour(#[from] BehaviourError),
    #[error(transparent)]
    Pick(#[from] PickError),
}

impl AugmentArgs {
    /// The desired behaviour the flags name.
    pub fn behaviour(&self) -> Result<NamedBehaviour, AugmentArgsError> {
        Ok(behaviour_set(self.behaviours.as_ref())?.get(&self.behaviour)?)
    }

    /// The picks to replay: `--picks`, or the one the pick flags give.
    pub fn picks(&self) -> Result<Vec<CriticalPick>, AugmentArgsError> {
        let picks = match &self.picks {
            Some(p) => CriticalPick::load(p)?,
            None => {
                let combination = self.combination.ok_or(AugmentArgsError::Invalid(
                    "give --picks FILE, or one pick with --scene, --start, --agents (or --track) \
                     and --combination",
                ))?;
                vec![CriticalPick {
                    scene: self.scene,
                    start_frame: self.start,
                    steps: self.steps.count(),
                    agents: self.track.iter().copied().map(TrackId).collect(),
                    m: self.track.is_empty().then_some(self.agents),
                    combination,
                }]
            }
        };
        if picks.is_empty() {
            return Err(AugmentArgsError::Invalid("no critical picks to replay"));
        }
        Ok(picks)
    }

    /// How the picks are replayed and checked.
    pub fn config(&self) -> AugmentConfig {
        AugmentConfig {
            history: self.history,
            require_rule: self.require_rule,
            selection: SelectionConfig {
                radius: self.radius,
                min_logged_speed: self.min_speed,
                ..SelectionConfig::default()
            },
            ..AugmentConfig::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{IndexList, parse_list};

    #[test]
    fn lists_and_ranges_parse() {
        assert_eq!(parse_list("0,2,5-7"), Ok(IndexList(vec![0, 2, 5, 6, 7])));
        assert_eq!(parse_list(" 3 "), Ok(IndexList(vec![3])));
        assert!(parse_list("7-5").is_err());
        assert!(parse_list("x").is_err());
        assert!(parse_list("").is_err());
    }
}
