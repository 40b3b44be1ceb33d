//! Logged scenes in the form the simulator uses: frames of ego poses and agent observations.
//!
//! The raw records keep the dataset's quirks (row-major rotation matrices, velocity fields that
//! are mostly zero, label probabilities); this module turns them into poses, speeds derived from
//! positions, and one class per agent, once, when a scene is loaded.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::geometry::{OrientedBox, Pose2, Vec2};
use crate::ids::TrackId;
use crate::zarr::records::{AgentRecord, FrameRecord, NUM_LABELS, SceneRecord};
use crate::{DT, EGO_EXTENT};

/// The Lyft label classes that matter here (the rest map to `Unknown`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentClass {
    Unknown,
    Car,
    Van,
    Bus,
    Truck,
    OtherVehicle,
    Bicycle,
    Motorcycle,
    Cyclist,
    Motorcyclist,
    Pedestrian,
}

/// Label index of CAR in `label_probabilities`.
pub const LABEL_CAR: usize = 3;

impl AgentClass {
    /// The class for a label index (LYFT_FORMAT.md).
    pub fn from_label(label: usize) -> Self {
        match label {
            3 => Self::Car,
            4 => Self::Van,
            6 => Self::Bus,
            7 => Self::Truck,
            9 => Self::OtherVehicle,
            10 => Self::Bicycle,
            11 => Self::Motorcycle,
            12 => Self::Cyclist,
            13 => Self::Motorcyclist,
            14 => Self::Pedestrian,
            _ => Self::Unknown,
        }
    }

    /// The label index written for this class by the dataset writer.
    pub fn label(&self) -> usize {
        match self {
            Self::Unknown => 1,
            Self::Car => 3,
            Self::Van => 4,
            Self::Bus => 6,
            Self::Truck => 7,
            Self::OtherVehicle => 9,
            Self::Bicycle => 10,
            Self::Motorcycle => 11,
            Self::Cyclist => 12,
            Self::Motorcyclist => 13,
            Self::Pedestrian => 14,
        }
    }

    /// The most probable label (first on ties).
    pub fn from_probabilities(p: &[f32; NUM_LABELS]) -> Self {
        let mut best = 0;
        for (i, &v) in p.iter().enumerate() {
            if v > p[best] {
                best = i;
            }
        }
        Self::from_label(best)
    }

    /// Motorised road vehicles: the agents a DRF perceives as obstacles and may control.
    pub fn is_vehicle(&self) -> bool {
        matches!(
            self,
            Self::Car | Self::Van | Self::Bus | Self::Truck | Self::OtherVehicle
        )
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Unknown => "unknown",
            Self::Car => "car",
            Self::Van => "van",
            Self::Bus => "bus",
            Self::Truck => "truck",
            Self::OtherVehicle => "other_vehicle",
            Self::Bicycle => "bicycle",
            Self::Motorcycle => "motorcycle",
            Self::Cyclist => "cyclist",
            Self::Motorcyclist => "motorcyclist",
            Self::Pedestrian => "pedestrian",
        }
    }
}

/// One agent at one instant, logged or simulated.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    pub track_id: TrackId,
    /// Centre, metres, world frame.
    pub position: Vec2,
    /// Radians.
    pub yaw: f64,
    /// m/s along the heading (non-negative).
    pub speed: f64,
    /// Metres along the heading.
    pub length: f64,
    /// Metres across.
    pub width: f64,
    pub class: AgentClass,
    /// P(CAR) from the label probabilities: l5kit only controls agents with P(CAR) > 0.5.
    pub p_car: f32,
}

impl AgentState {
    #[inline]
    pub fn bbox(&self) -> OrientedBox {
        OrientedBox::new(self.position, self.yaw, self.length, self.width)
    }

    pub fn pose(&self) -> Pose2 {
        Pose2::new(self.position.x, self.position.y, self.yaw)
    }
}

/// One logged frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoggedFrame {
    /// Index of the frame within its scene.
    pub frame_index: usize,
    /// Nanoseconds.
    pub timestamp_ns: i64,
    pub ego: Pose2,
    /// m/s, from positions.
    pub ego_speed: f64,
    /// The frame's agents in dataset order (which matters: collisions take the first hit).
    pub agents: Vec<AgentState>,
}

/// The ego's box at a pose.
pub fn ego_box(pose: &Pose2) -> OrientedBox {
    OrientedBox::new(pose.position(), pose.yaw, EGO_EXTENT.0, EGO_EXTENT.1)
}

/// A whole logged scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// Index of the scene in its dataset.
    pub index: usize,
    pub host: String,
    pub frames: Vec<LoggedFrame>,
}

/// Why records could not be turned into a scene.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SceneError {
    #[error("scene {scene}: frame {frame} has a non-finite ego pose")]
    NonFiniteEgo { scene: usize, frame: usize },
    #[error("scene {scene}: frame {frame}, agent {agent} has a non-finite {field}")]
    NonFiniteAgent {
        scene: usize,
        frame: usize,
        agent: usize,
        field: &'static str,
    },
    #[error(
        "scene {scene}: frame {frame}'s agent interval {start}..{end} is outside the {len} agents given"
    )]
    AgentInterval {
        scene: usize,
        frame: usize,
        start: i64,
        end: i64,
        len: usize,
    },
    #[error("scene {scene} has no frames")]
    Empty { scene: usize },
}

impl Scene {
    /// Builds a scene from its records. `agents` holds the global agents starting at global
    /// index `agent_offset` (so a reader can pass only the slice the scene needs).
    pub fn from_records(
        index: usize,
        record: &SceneRecord,
        frames: &[FrameRecord],
        agents: &[AgentRecord],
        agent_offset: i64,
    ) -> Result<Scene, SceneError> {
        if frames.is_empty() {
            return Err(SceneError::Empty { scene: index });
        }
        let mut out = Vec::with_capacity(frames.len());
        for (fi, f) in frames.iter().enumerate() {
            let r = &f.ego_rotation;
            let ego = Pose2::new(
                f.ego_translation[0],
                f.ego_translation[1],
                r[1][0].atan2(r[0][0]),
            );
            if !ego.is_finite() {
                return Err(SceneError::NonFiniteEgo {
                    scene: index,
                    frame: fi,
                });
            }
            let [start, end] = f.agent_index_interval;
            // Relative to the agents given; an interval that does not fit in i64 from there
            // (any record's values are possible) is outside them too.
            let local = |g: i64| {
                g.checked_sub(agent_offset)
                    .and_then(|v| usize::try_from(v).ok())
            };
            let (lo, hi) = match (local(start), local(end)) {
                (Some(lo), Some(hi)) if lo <= hi && hi <= agents.len() => (lo, hi),
                _ => {
                    return Err(SceneError::AgentInterval {
                        scene: index,
                        frame: fi,
                        start,
                        end,
                        len: agents.len(),
                    });
                }
            };
            let mut list = Vec::with_capacity(hi - lo);
            for (ai, a) in agents[lo..hi].iter().enumerate() {
                let bad = |field| SceneError::NonFiniteAgent {
                    scene: index,
                    frame: fi,
                    agent: ai,
                    field,
                };
                if !(a.centroid[0].is_finite() && a.centroid[1].is_finite()) {
                    return Err(bad("centroid"));
                }
                if !a.yaw.is_finite() {
                    return Err(bad("yaw"));
                }
                if !(a.extent[0].is_finite() && a.extent[1].is_finite()) {
                    return Err(bad("extent"));
                }
                list.push(AgentState {
                    track_id: TrackId(a.track_id),
                    position: Vec2::new(a.centroid[0], a.centroid[1]),
                    yaw: a.yaw as f64,
                    speed: 0.0,
                    length: a.extent[0] as f64,
                    width: a.extent[1] as f64,
                    class: AgentClass::from_probabilities(&a.label_probabilities),
                    p_car: a.label_probabilities[LABEL_CAR],
                });
            }
            out.push(LoggedFrame {
                frame_index: fi,
                timestamp_ns: f.timestamp,
                ego,
                ego_speed: 0.0,
                agents: list,
            });
        }
        derive_speeds(&mut out);
        Ok(Scene {
            index,
            host: record.host.clone(),
            frames: out,
        })
    }

    /// Number of distinct track ids in the scene.
    pub fn num_tracks(&self) -> usize {
        let mut ids: Vec<u64> = self
            .frames
            .iter()
            .flat_map(|f| f.agents.iter().map(|a| a.track_id.0))
            .collect();
        ids.sort_unstable();
        ids.dedup();
        ids.len()
    }

    /// The frames (scene-local indices) and states of one track.
    pub fn track(&self, id: TrackId) -> Vec<(usize, AgentState)> {
        self.frames
            .iter()
            .filter_map(|f| {
                f.agents
                    .iter()
                    .find(|a| a.track_id == id)
                    .map(|a| (f.frame_index, *a))
            })
            .collect()
    }
}

/// Seconds between two frames, falling back to the nominal 10 Hz step where the timestamps are
/// missing or not increasing (synthetic data, broken logs).
fn frame_dt(a: &LoggedFrame, b: &LoggedFrame) -> f64 {
    // Timestamps come from the records as they are: a difference that does not fit in i64
    // is no plausible frame step either.
    let Some(ns) = b.timestamp_ns.checked_sub(a.timestamp_ns) else {
        return DT;
    };
    let dt = ns as f64 * 1e-9;
    if dt > 0.01 && dt < 1.0 { dt } else { DT }
}

/// Speeds from positions: forward differences, the last frame (or a track's last appearance)
/// uses the backward difference, an agent seen in a single frame gets 0.
fn derive_speeds(frames: &mut [LoggedFrame]) {
    let n = frames.len();
    for i in 0..n {
        let j = if i + 1 < n {
            i + 1
        } else {
            i.saturating_sub(1)
        };
        if j != i {
            let dt = frame_dt(&frames[i.min(j)], &frames[i.max(j)]);
            frames[i].ego_speed = (frames[j].ego.position() - frames[i].ego.position()).norm() / dt;
        }
    }
    let index: Vec<HashMap<TrackId, usize>> = frames
        .iter()
        .map(|f| {
            f.agents
                .iter()
                .enumerate()
                .map(|(k, a)| (a.track_id, k))
                .collect()
        })
        .collect();
    for i in 0..n {
        for k in 0..frames[i].agents.len() {
            let id = frames[i].agents[k].track_id;
            let here = frames[i].agents[k].position;
            let other = (i + 1 < n)
                .then(|| index[i + 1].get(&id).map(|&m| (i + 1, m)))
                .flatten()
                .or_else(|| {
                    (i > 0)
                        .then(|| index[i - 1].get(&id).map(|&m| (i - 1, m)))
                        .flatten()
                });
            if let Some((j, m)) = other {
                let dt = frame_dt(&frames[i.min(j)], &frames[i.max(j)]);
                frames[i].agents[k].speed = (frames[j].agents[m].position - here).norm() / dt;
            }
        }
    }
}
