//! Collisions the ego could have avoided: nuPlan's `no_ego_at_fault_collisions` classification.
//!
//! l5kit's collision types say which side of the ego was touched; a queueing ego hit from behind
//! is a "rear collision" although nothing it did could have prevented it. nuPlan (and the NAVSIM
//! and challenge scorers built on it) classify each collision instead, at the first frame the
//! ego's box meets the other track's box, in this order:
//! 1. **stopped ego**: the ego's speed is at most [`AtFaultConfig::stopped_ego_speed`];
//! 2. **stopped track**: the other track's speed is at most
//!    [`AtFaultConfig::stopped_track_speed`];
//! 3. **active rear**: the track's centre is behind the ego's rear axle (more than
//!    [`AtFaultConfig::behind_angle_deg`] from the ego's heading);
//! 4. **active front**: the ego's front bumper (its FL-FR edge) touches the track's box;
//! 5. **active lateral**: anything else.
//!
//! Stopped-track and active-front collisions are the ego's fault; active-lateral ones only when
//! the ego is outside its lane or straddles it (nuPlan: its corners are not all in one lane or
//! connected lanes). Without a map, the lane here is the *logged path's corridor*: the polyline
//! of the logged ego positions of the window (history and future included), extended by one ego
//! length at each end along its end headings, [`AtFaultConfig::lane_width`] wide. The ego is off
//! its corridor when any corner of its box is farther than half that width from the polyline.
//! Each other track counts once per scenario, at its first contact.

use serde::{Deserialize, Serialize};

use crate::DT;
use crate::geometry::{Pose2, Vec2};
use crate::ids::TrackId;
use crate::scenario::Scenario;
use crate::scene::{AgentState, ego_box};

/// Thresholds of the classification (nuPlan's values where nuPlan has one).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AtFaultConfig {
    /// The ego counts as stopped at or below this speed (m/s; nuPlan: 0.05).
    pub stopped_ego_speed: f64,
    /// A track counts as stopped at or below this speed (m/s; nuPlan: 0.005).
    pub stopped_track_speed: f64,
    /// A track is behind the ego when the direction from the ego's rear axle to its centre is
    /// more than this far from the ego's heading (degrees; nuPlan: 150).
    pub behind_angle_deg: f64,
    /// Distance from the ego's box centre back to its rear axle (m): half the wheelbase of the
    /// Lyft ego (2.85 m), its axles being centred under the 4.87 m box.
    pub rear_axle_to_center: f64,
    /// Width of the lane corridor around the logged ego path (m).
    pub lane_width: f64,
}

impl Default for AtFaultConfig {
    fn default() -> Self {
        Self {
            stopped_ego_speed: 0.05,
            stopped_track_speed: 0.005,
            behind_angle_deg: 150.0,
            rear_axle_to_center: 1.425,
            lane_width: 3.5,
        }
    }
}

/// nuPlan's collision categories, in the order they are tested.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionCategory {
    StoppedEgo,
    StoppedTrack,
    ActiveFront,
    ActiveRear,
    ActiveLateral,
}

impl CollisionCategory {
    pub const ALL: [CollisionCategory; 5] = [
        CollisionCategory::StoppedEgo,
        CollisionCategory::StoppedTrack,
        CollisionCategory::ActiveFront,
        CollisionCategory::ActiveRear,
        CollisionCategory::ActiveLateral,
    ];

    pub fn as_str(&self) -> &'static str {
        match self {
            CollisionCategory::StoppedEgo => "stopped_ego",
            CollisionCategory::StoppedTrack => "stopped_track",
            CollisionCategory::ActiveFront => "active_front",
            CollisionCategory::ActiveRear => "active_rear",
            CollisionCategory::ActiveLateral => "active_lateral",
        }
    }

    /// Header label.
    pub fn label(&self) -> &'static str {
        match self {
            CollisionCategory::StoppedEgo => "stopped ego",
            CollisionCategory::StoppedTrack => "stopped track",
            CollisionCategory::ActiveFront => "active front",
            CollisionCategory::ActiveRear => "active rear",
            CollisionCategory::ActiveLateral => "active lateral",
        }
    }

    /// Whether a collision of this category is the ego's fault; `off_corridor` decides for a
    /// lateral one.
    pub fn at_fault(&self, off_corridor: bool) -> bool {
        match self {
            CollisionCategory::StoppedTrack | CollisionCategory::ActiveFront => true,
            CollisionCategory::ActiveLateral => off_corridor,
            CollisionCategory::StoppedEgo | CollisionCategory::ActiveRear => false,
        }
    }
}

/// The ego's first contact with one other track in a scenario, classified.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Contact {
    pub track_id: TrackId,
    /// Step index of the first contact (0 = scenario start).
    pub frame: usize,
    pub category: CollisionCategory,
    /// The ego's speed at that frame (m/s): its last displacement over one step, the logged
    /// speed at frame 0.
    pub ego_speed: f64,
    /// The track's speed at that frame (m/s).
    pub track_speed: f64,
    /// Whether some corner of the ego's box was outside its lane corridor at that frame.
    pub off_corridor: bool,
}

impl Contact {
    /// Whether the ego is at fault (nuPlan's rule).
    pub fn at_fault(&self) -> bool {
        self.category.at_fault(self.off_corridor)
    }
}

/// Classifies one collision of the ego at `ego` (box centre and heading) moving at `ego_speed`
/// with `track`, whose box meets the ego's.
pub fn classify(
    ego: &Pose2,
    ego_speed: f64,
    track: &AgentState,
    cfg: &AtFaultConfig,
) -> CollisionCategory {
    if ego_speed <= cfg.stopped_ego_speed {
        return CollisionCategory::StoppedEgo;
    }
    if track.speed <= cfg.stopped_track_speed {
        return CollisionCategory::StoppedTrack;
    }
    let heading = Vec2::new(ego.yaw.cos(), ego.yaw.sin());
    let rear_axle = ego.position() - heading * cfg.rear_axle_to_center;
    let to_track = track.position - rear_axle;
    let d = to_track.norm();
    // A track centred exactly on the axle has no direction (nuPlan's arccos of NaN: not behind).
    if d > 0.0 {
        let angle = (heading.dot(&to_track) / d).clamp(-1.0, 1.0).acos();
        if angle > cfg.behind_angle_deg.to_radians() {
            return CollisionCategory::ActiveRear;
        }
    }
    let [fl, fr, _, _] = ego_box(ego).corners();
    if track.bbox().meets_segment(fl, fr) {
        CollisionCategory::ActiveFront
    } else {
        CollisionCategory::ActiveLateral
    }
}

/// The lane corridor of a scenario: the logged ego path as a polyline, extended at both ends.
#[derive(Debug, Clone, PartialEq)]
pub struct Corridor {
    points: Vec<Vec2>,
    half_width: f64,
}

impl Corridor {
    /// Logged positions closer than this to the previous kept one are dropped.
    const MIN_SPACING: f64 = 0.1;

    /// The corridor around the logged ego path of every kept frame of `scenario`.
    pub fn of(scenario: &Scenario, lane_width: f64) -> Corridor {
        let frames = scenario.all_frames();
        let mut points: Vec<Vec2> = Vec::with_capacity(frames.len() + 2);
        for f in frames {
            let p = f.ego.position();
            if points
                .last()
                .is_none_or(|last| (p - last).norm() >= Self::MIN_SPACING)
            {
                points.push(p);
            }
        }
        let reach = crate::EGO_EXTENT.0;
        let along = |yaw: f64| Vec2::new(yaw.cos(), yaw.sin());
        // The end directions: the end chords, or the logged heading of a standing ego.
        let (start_dir, end_dir) = match points.len() {
            0 | 1 => {
                let yaw = frames.first().map_or(0.0, |f| f.ego.yaw);
                (along(yaw), along(yaw))
            }
            n => (
                (points[1] - points[0]).normalize(),
                (points[n - 1] - points[n - 2]).normalize(),
            ),
        };
        if let (Some(&first), Some(&last)) = (points.first(), points.last()) {
            points.insert(0, first - start_dir * reach);
            points.push(last + end_dir * reach);
        }
        Corridor {
            points,
            half_width: 0.5 * lane_width,
        }
    }

    /// Distance from `p` to the corridor's centre line (m).
    pub fn distance(&self, p: Vec2) -> f64 {
        self.points
            .windows(2)
            .map(|s| distance_to_segment(p, s[0], s[1]))
            .fold(f64::INFINITY, f64::min)
    }

    /// Whether some corner of the ego's box at `ego` is outside the corridor.
    pub fn leaves(&self, ego: &Pose2) -> bool {
        ego_box(ego)
            .corners()
            .iter()
            .any(|&c| self.distance(c) > self.half_width)
    }
}

fn distance_to_segment(p: Vec2, a: Vec2, b: Vec2) -> f64 {
    let ab = b - a;
    let len2 = ab.norm_squared();
    let t = if len2 > 0.0 {
        ((p - a).dot(&ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p - (a + ab * t)).norm()
}

/// The ego's speed at frame `t` of `ego` (its last displacement over one step; the logged speed
/// at frame 0).
pub(crate) fn ego_speed_at(scenario: &Scenario, ego: &[Pose2], t: usize) -> f64 {
    if t == 0 {
        scenario.frame(0).ego_speed
    } else {
        (ego[t].position() - ego[t - 1].position()).norm() / DT
    }
}

/// Classifies the first contact with every track in `touching` (per frame, the agents whose
/// boxes meet the ego's, in dataset order), each track once.
pub(crate) fn contacts(
    scenario: &Scenario,
    ego: &[Pose2],
    touching: &[Vec<AgentState>],
    cfg: &AtFaultConfig,
) -> Vec<Contact> {
    let mut out: Vec<Contact> = Vec::new();
    let mut corridor: Option<Corridor> = None;
    for (t, agents) in touching.iter().enumerate() {
        for a in agents {
            if out.iter().any(|c| c.track_id == a.track_id) {
                continue;
            }
            let ego_speed = ego_speed_at(scenario, ego, t);
            let corridor = corridor.get_or_insert_with(|| Corridor::of(scenario, cfg.lane_width));
            out.push(Contact {
                track_id: a.track_id,
                frame: t,
                category: classify(&ego[t], ego_speed, a, cfg),
                ego_speed,
                track_speed: a.speed,
                off_corridor: corridor.leaves(&ego[t]),
            });
        }
    }
    out
}

#[cfg(test)]
#[path = "at_fault_tests.rs"]
mod tests;
