//! Critical scenarios in the formats other tools read.
//!
//! A critical pick is only useful inside drfsearch until it leaves in a format that other
//! simulators replay: OpenSCENARIO XML 1.2 ([`xosc`]), the industry's exchange format, and
//! ScenarioNet's scenario description ([`scenarionet`]), the pickled dict MetaDrive, CAT and
//! the ScenarioNet tools read.
//!
//! Both writers start from one format-neutral [`Exported`] scenario built from a window and
//! its unroll ([`Exported::new`]): the ego and every agent present in any frame of the window,
//! each with its class, its box and one state per step (absent where the agent is not in the
//! frame), the DRF agents at their unrolled states, the others as logged, and the pick's
//! provenance. [`files::write_exports`] writes one file per pick and an index, atomically.
//!
//! This crate depends on `drfsearch-sim` only, so neither the coordinator nor the simulator
//! links an XML or pickle library.

pub mod files;
pub mod pickle;
pub mod picks;
pub mod scenarionet;
pub mod xosc;

use std::fmt;
use std::str::FromStr;

use drfsearch_sim::TrackId;
use drfsearch_sim::rollout::Rollout;
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::scene::AgentClass;
use serde::{Deserialize, Serialize};

pub use files::{ExportFile, Index, write_exports};

/// The formats a pick can be exported to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// OpenSCENARIO XML 1.2 (`.xosc`).
    Xosc,
    /// ScenarioNet's scenario description (`.pkl`).
    Scenarionet,
}

impl Format {
    pub const ALL: [Format; 2] = [Format::Xosc, Format::Scenarionet];

    pub fn as_str(&self) -> &'static str {
        match self {
            Format::Xosc => "xosc",
            Format::Scenarionet => "scenarionet",
        }
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Format {
    type Err = ExportError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Format::ALL
            .into_iter()
            .find(|f| f.as_str() == s)
            .ok_or_else(|| ExportError::UnknownFormat(s.to_string()))
    }
}

/// Which ego trajectory a scenario carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EgoTrajectory {
    /// The logged ego poses of the window.
    Logged,
    /// The ego poses the policy drove in the unroll.
    Simulated,
}

impl EgoTrajectory {
    pub fn as_str(&self) -> &'static str {
        match self {
            EgoTrajectory::Logged => "logged",
            EgoTrajectory::Simulated => "simulated",
        }
    }
}

impl FromStr for EgoTrajectory {
    type Err = ExportError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        [EgoTrajectory::Logged, EgoTrajectory::Simulated]
            .into_iter()
            .find(|e| e.as_str() == s)
            .ok_or_else(|| ExportError::UnknownEgoTrajectory(s.to_string()))
    }
}

/// Why a scenario could not be exported.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("unknown format `{0}`: expected xosc or scenarionet")]
    UnknownFormat(String),
    #[error("unknown ego trajectory `{0}`: expected logged or simulated")]
    UnknownEgoTrajectory(String),
    #[error(
        "the unroll controls tracks {unrolled:?}, the pick names {picked:?}: not the pick's unroll"
    )]
    AgentsMismatch {
        unrolled: Vec<TrackId>,
        picked: Vec<TrackId>,
    },
    #[error("the unroll has {unrolled} steps, the window {window}")]
    StepsMismatch { unrolled: usize, window: usize },
    #[error("{}: exists (pass --overwrite to replace it)", .0.display())]
    Exists(std::path::PathBuf),
    #[error("{}: {cause}", path.display())]
    Io {
        path: std::path::PathBuf,
        cause: std::io::Error,
    },
    #[error("writing XML: {0}")]
    Xml(String),
    #[error("writing {what}: {message}")]
    Encode { what: &'static str, message: String },
    #[error("two picks export to the same file {0}: the same window and combination")]
    Duplicate(String),
    #[error("reading {what}: {message}")]
    Read { what: &'static str, message: String },
}

/// Where an exported scenario comes from: recorded in the OpenSCENARIO `FileHeader` and
/// `ParameterDeclarations`, and in ScenarioNet's `metadata["drfsearch"]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// The dataset as the command was given it.
    pub dataset: String,
    /// SHA-256 of the dataset's metadata and scene index (the fingerprint picks record).
    pub dataset_sha256: String,
    pub scene: usize,
    pub start_frame: usize,
    pub steps: usize,
    /// The DRF agents, nearest first: bit i of `combination` is `agents[i]`'s behaviour.
    pub agents: Vec<TrackId>,
    pub combination: u64,
    /// The ego policy the unroll ran (`replay`, `il-<version>`, ...).
    pub policy: String,
    pub ego_trajectory: EgoTrajectory,
    /// The drfsearch version that wrote the file.
    pub project_version: String,
    /// When the file was written (ISO 8601, UTC).
    pub created: String,
}

impl Provenance {
    /// Whether agent `i` of the pick is aggressive (bit set) or cautious.
    pub fn aggressive(&self, i: usize) -> bool {
        i < 64 && (self.combination >> i) & 1 == 1
    }

    /// `A` for aggressive, `c` for cautious, one letter per DRF agent (as `results` prints).
    pub fn behaviours(&self) -> String {
        (0..self.agents.len())
            .map(|i| if self.aggressive(i) { 'A' } else { 'c' })
            .collect()
    }

    /// A name for the scenario, unique per pick of one dataset.
    pub fn id(&self) -> String {
        format!(
            "scene{}-frame{}-steps{}-combination{}",
            self.scene, self.start_frame, self.steps, self.combination
        )
    }
}

/// What an entity is in the scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Ego,
    /// A DRF-controlled agent at its unrolled states.
    Drf {
        aggressive: bool,
    },
    /// An agent replaying its log.
    Logged,
}

impl Role {
    pub fn as_str(&self) -> &'static str {
        match self {
            Role::Ego => "ego",
            Role::Drf { aggressive: true } => "drf-aggressive",
            Role::Drf { aggressive: false } => "drf-cautious",
            Role::Logged => "logged",
        }
    }
}

/// One entity's state at one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// Box centre, metres, the dataset's world frame.
    pub x: f64,
    pub y: f64,
    /// Radians, counter-clockwise from +x.
    pub yaw: f64,
    /// m/s along the heading.
    pub speed: f64,
    /// Metres along the heading and across.
    pub length: f64,
    pub width: f64,
}

/// The ego or one agent over the window.
#[derive(Debug, Clone, PartialEq)]
pub struct Entity {
    /// `ego`, or the agent's track id.
    pub name: String,
    pub track: Option<TrackId>,
    pub class: AgentClass,
    pub role: Role,
    /// Metres: the scene model keeps no heights, so a typical one for the class
    /// ([`height_of`]).
    pub height: f64,
    /// One per step `0..=steps`; `None` where the entity is not in the frame.
    pub states: Vec<Option<State>>,
}

impl Entity {
    /// The first step at which the entity is present, and its state there.
    pub fn first(&self) -> Option<(usize, &State)> {
        self.states
            .iter()
            .enumerate()
            .find_map(|(t, s)| s.as_ref().map(|s| (t, s)))
    }

    /// The last step at which the entity is present.
    pub fn last_step(&self) -> Option<usize> {
        self.states.iter().rposition(Option::is_some)
    }
}

/// A typical height (m) for an agent class: the boxes of the scene model are 2-D.
pub fn height_of(class: AgentClass) -> f64 {
    match class {
        AgentClass::Car | AgentClass::OtherVehicle | AgentClass::Unknown => 1.6,
        AgentClass::Van => 2.2,
        AgentClass::Bus => 3.2,
        AgentClass::Truck => 3.5,
        AgentClass::Bicycle | AgentClass::Cyclist => 1.7,
        AgentClass::Motorcycle | AgentClass::Motorcyclist => 1.5,
        AgentClass::Pedestrian => 1.75,
    }
}

/// A critical scenario ready to be written in any format.
#[derive(Debug, Clone, PartialEq)]
pub struct Exported {
    pub provenance: Provenance,
    /// Seconds per step.
    pub dt: f64,
    /// The ego first, then every agent in order of first appearance (dataset order within a
    /// frame).
    pub entities: Vec<Entity>,
}

impl Exported {
    /// The scenario of `rollout`, the unroll of `scenario` with the pick's DRF agents.
    pub fn new(
        scenario: &Scenario,
        rollout: &Rollout,
        provenance: Provenance,
    ) -> Result<Exported, ExportError> {
        if rollout.controlled != provenance.agents {
            return Err(ExportError::AgentsMismatch {
                unrolled: rollout.controlled.clone(),
                picked: provenance.agents.clone(),
            });
        }
        if rollout.steps != scenario.steps || rollout.ego.len() != scenario.steps + 1 {
            return Err(ExportError::StepsMismatch {
                unrolled: rollout.steps,
                window: scenario.steps,
            });
        }
        let frames = scenario.steps + 1;
        let (ego_length, ego_width) = drfsearch_sim::EGO_EXTENT;
        let ego_states = (0..frames)
            .map(|t| {
                let logged = scenario.frame(t);
                let (pose, speed) = match provenance.ego_trajectory {
                    EgoTrajectory::Logged => (logged.ego, logged.ego_speed),
                    EgoTrajectory::Simulated if t == 0 => (rollout.ego[0], logged.ego_speed),
                    EgoTrajectory::Simulated => {
                        let (a, b) = (rollout.ego[t - 1], rollout.ego[t]);
                        (b, (b.position() - a.position()).norm() / drfsearch_sim::DT)
                    }
                };
                Some(State {
                    x: pose.x,
                    y: pose.y,
                    yaw: pose.yaw,
                    speed,
                    length: ego_length,
                    width: ego_width,
                })
            })
            .collect();
        let mut entities = vec![Entity {
            name: "ego".to_string(),
            track: None,
            class: AgentClass::Car,
            role: Role::Ego,
            height: height_of(AgentClass::Car),
            states: ego_states,
        }];
        let mut index = std::collections::HashMap::new();
        for t in 0..frames {
            rollout.for_each_agent(scenario, t, |a, _| {
                let i = *index.entry(a.track_id).or_insert_with(|| {
                    let role = match provenance.agents.iter().position(|id| *id == a.track_id) {
                        Some(k) => Role::Drf {
                            aggressive: provenance.aggressive(k),
                        },
                        None => Role::Logged,
                    };
                    entities.push(Entity {
                        name: a.track_id.to_string(),
                        track: Some(a.track_id),
                        class: a.class,
                        role,
                        height: height_of(a.class),
                        states: vec![None; frames],
                    });
                    entities.len() - 1
                });
                entities[i].states[t] = Some(State {
                    x: a.position.x,
                    y: a.position.y,
                    yaw: a.yaw,
                    speed: a.speed,
                    length: a.length,
                    width: a.width,
                });
            });
        }
        Ok(Exported {
            provenance,
            dt: drfsearch_sim::DT,
            entities,
        })
    }

    /// Frames in the scenario (steps + 1).
    pub fn frames(&self) -> usize {
        self.provenance.steps + 1
    }

    /// Seconds from the start at step `t`, rounded as a decimal (step 3 is 0.3 s, not
    /// 0.30000000000000004).
    pub fn time(&self, t: usize) -> f64 {
        let per_second = (1.0 / self.dt).round();
        t as f64 / per_second
    }
}

#[cfg(test)]
pub(crate) mod testing {
    //! A small exported scenario from a synthetic scene, for the writers' tests.

    use super::*;
    use drfsearch_sim::rollout::ScriptedEgo;
    use drfsearch_sim::scenario::ScenarioConfig;
    use drfsearch_sim::search::{SearchConfig, SelectionConfig, select_agents, unroll_combination};

    pub fn exported(ego_trajectory: EgoTrajectory) -> Exported {
        let cfg = drfsearch_sim::synth::SynthConfig {
            num_scenes: 1,
            seed: 7,
            frames_per_scene: 60,
            ..Default::default()
        };
        let c = drfsearch_sim::synth::generate_scene(&cfg, 0).expect("synthetic scene");
        let scene =
            drfsearch_sim::scene::Scene::from_records(0, &c.scenes[0], &c.frames, &c.agents, 0)
                .expect("scene");
        let scenario = Scenario::from_scene(
            &scene,
            &ScenarioConfig {
                start_frame: 10,
                steps: 20,
                ..ScenarioConfig::default()
            },
        )
        .expect("window");
        let agents = select_agents(
            &scenario,
            &SelectionConfig {
                agents: 3,
                allow_fewer: true,
                ..SelectionConfig::default()
            },
        )
        .expect("agents");
        let policy = ScriptedEgo::Advance(1.0);
        let rollout =
            unroll_combination(&scenario, &agents, &SearchConfig::default(), &policy, 0b101)
                .expect("unroll");
        Exported::new(
            &scenario,
            &rollout,
            Provenance {
                dataset: "synth.zarr".into(),
                dataset_sha256: "00".repeat(32),
                scene: 0,
                start_frame: 10,
                steps: 20,
                agents,
                combination: 0b101,
                policy: "advance:1".into(),
                ego_trajectory,
                project_version: "0.1.0".into(),
                created: "2026-12-23T12:00:00Z".into(),
            },
        )
        .expect("exported")
    }
}

#[cfg(test)]
mod tests {
    use super::testing::exported;
    use super::*;

    #[test]
    fn every_agent_of_the_window_is_an_entity_with_the_drf_agents_unrolled() {
        let e = exported(EgoTrajectory::Simulated);
        assert_eq!(e.entities[0].role, Role::Ego);
        let drf: Vec<(TrackId, Role)> = e
            .entities
            .iter()
            .filter(|x| matches!(x.role, Role::Drf { .. }))
            .map(|x| (x.track.expect("agent"), x.role))
            .collect();
        let p = &e.provenance;
        assert_eq!(drf.len(), p.agents.len());
        for (i, id) in p.agents.iter().enumerate() {
            assert!(drf.contains(&(*id, Role::Drf { aggressive: i != 1 })));
        }
        assert!(e.entities.iter().all(|x| x.states.len() == 21));
        assert_eq!(e.time(3), 0.3);
        // The simulated ego advances 1 m per step from the logged start.
        let ego = &e.entities[0].states;
        let (s0, s1) = (ego[0].expect("step 0"), ego[1].expect("step 1"));
        assert!(((s1.x - s0.x).hypot(s1.y - s0.y) - 1.0).abs() < 1e-9);
        assert!((s1.speed - 10.0).abs() < 1e-9);
    }

    #[test]
    fn formats_parse_and_unknown_ones_name_the_choices() {
        assert_eq!("xosc".parse::<Format>().ok(), Some(Format::Xosc));
        assert_eq!(
            "scenarionet".parse::<Format>().ok(),
            Some(Format::Scenarionet)
        );
        let e = "opendrive".parse::<Format>().expect_err("unknown");
        assert_eq!(
            e.to_string(),
            "unknown format `opendrive`: expected xosc or scenarionet"
        );
    }
}
