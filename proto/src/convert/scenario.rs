//! `Scenario` <-> `drfsearch.v1.Scenario`: scenario windows travel inline in leases and in
//! inline-scene submissions.

use drfsearch_sim::TrackId;
use drfsearch_sim::geometry::{Pose2, Vec2};
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::scene::{AgentClass, AgentState, LoggedFrame};

use super::Violations;
use crate::v1 as pb;

impl From<AgentClass> for pb::AgentClass {
    fn from(c: AgentClass) -> Self {
        match c {
            AgentClass::Unknown => pb::AgentClass::Unknown,
            AgentClass::Car => pb::AgentClass::Car,
            AgentClass::Van => pb::AgentClass::Van,
            AgentClass::Bus => pb::AgentClass::Bus,
            AgentClass::Truck => pb::AgentClass::Truck,
            AgentClass::OtherVehicle => pb::AgentClass::OtherVehicle,
            AgentClass::Bicycle => pb::AgentClass::Bicycle,
            AgentClass::Motorcycle => pb::AgentClass::Motorcycle,
            AgentClass::Cyclist => pb::AgentClass::Cyclist,
            AgentClass::Motorcyclist => pb::AgentClass::Motorcyclist,
            AgentClass::Pedestrian => pb::AgentClass::Pedestrian,
        }
    }
}

impl From<pb::AgentClass> for AgentClass {
    fn from(c: pb::AgentClass) -> Self {
        match c {
            pb::AgentClass::Unknown => AgentClass::Unknown,
            pb::AgentClass::Car => AgentClass::Car,
            pb::AgentClass::Van => AgentClass::Van,
            pb::AgentClass::Bus => AgentClass::Bus,
            pb::AgentClass::Truck => AgentClass::Truck,
            pb::AgentClass::OtherVehicle => AgentClass::OtherVehicle,
            pb::AgentClass::Bicycle => AgentClass::Bicycle,
            pb::AgentClass::Motorcycle => AgentClass::Motorcycle,
            pb::AgentClass::Cyclist => AgentClass::Cyclist,
            pb::AgentClass::Motorcyclist => AgentClass::Motorcyclist,
            pb::AgentClass::Pedestrian => AgentClass::Pedestrian,
        }
    }
}

impl From<&Pose2> for pb::Pose2 {
    fn from(p: &Pose2) -> Self {
        pb::Pose2 {
            x: p.x,
            y: p.y,
            yaw: p.yaw,
        }
    }
}

impl From<&AgentState> for pb::AgentState {
    fn from(a: &AgentState) -> Self {
        pb::AgentState {
            track_id: a.track_id.0,
            x: a.position.x,
            y: a.position.y,
            yaw: a.yaw,
            speed: a.speed,
            length: a.length,
            width: a.width,
            class: pb::AgentClass::from(a.class) as i32,
            p_car: a.p_car,
        }
    }
}

impl From<&LoggedFrame> for pb::LoggedFrame {
    fn from(f: &LoggedFrame) -> Self {
        pb::LoggedFrame {
            frame_index: f.frame_index as u64,
            timestamp_ns: f.timestamp_ns,
            ego: Some(pb::Pose2::from(&f.ego)),
            ego_speed: f.ego_speed,
            agents: f.agents.iter().map(pb::AgentState::from).collect(),
        }
    }
}

/// Encodes a scenario window with every logged frame (history and future included).
impl From<&Scenario> for pb::Scenario {
    fn from(s: &Scenario) -> Self {
        pb::Scenario {
            scene_index: s.scene_index as u64,
            origin: s.history_len() as u32,
            steps: s.steps as u32,
            frames: s.all_frames().iter().map(pb::LoggedFrame::from).collect(),
        }
    }
}

/// Checks one agent observation, reporting bad fields under `frames[i].agents[k]` (the path
/// is built only for a violation kept).
fn check_agent(a: &pb::AgentState, i: usize, k: usize, v: &mut Violations) {
    let ap = |name: &str| format!("frames[{i}].agents[{k}].{name}");
    v.finite(|| ap("x"), a.x);
    v.finite(|| ap("y"), a.y);
    v.finite(|| ap("yaw"), a.yaw);
    if !(a.speed.is_finite() && a.speed >= 0.0) {
        v.push_with(
            || ap("speed"),
            || format!("must be finite and non-negative, got {}", a.speed),
        );
    }
    for (name, val) in [("length", a.length), ("width", a.width)] {
        if !(val.is_finite() && val > 0.0) {
            v.push_with(
                || ap(name),
                || format!("must be finite and positive, got {val}"),
            );
        }
    }
    if !(a.p_car.is_finite() && (0.0..=1.0).contains(&a.p_car)) {
        v.push_with(
            || ap("p_car"),
            || format!("must be in [0, 1], got {}", a.p_car),
        );
    }
    if pb::AgentClass::try_from(a.class).is_err() {
        v.push_with(|| ap("class"), || format!("unknown class {}", a.class));
    }
}

/// One checked agent observation.
fn agent_from_pb(a: &pb::AgentState) -> AgentState {
    AgentState {
        track_id: TrackId(a.track_id),
        position: Vec2::new(a.x, a.y),
        yaw: a.yaw,
        speed: a.speed,
        length: a.length,
        width: a.width,
        class: pb::AgentClass::try_from(a.class)
            .map(AgentClass::from)
            .unwrap_or(AgentClass::Unknown),
        p_car: a.p_car,
    }
}

/// Checks one logged frame, reporting bad fields under `frames[i]`.
fn check_frame(f: &pb::LoggedFrame, i: usize, v: &mut Violations) {
    match &f.ego {
        Some(e) => {
            v.finite(|| format!("frames[{i}].ego.x"), e.x);
            v.finite(|| format!("frames[{i}].ego.y"), e.y);
            v.finite(|| format!("frames[{i}].ego.yaw"), e.yaw);
        }
        None => v.push_with(
            || format!("frames[{i}].ego"),
            || "the ego pose is required".into(),
        ),
    }
    if !(f.ego_speed.is_finite() && f.ego_speed >= 0.0) {
        v.push_with(
            || format!("frames[{i}].ego_speed"),
            || format!("must be finite and non-negative, got {}", f.ego_speed),
        );
    }
    for (k, a) in f.agents.iter().enumerate() {
        check_agent(a, i, k, v);
    }
}

/// One checked logged frame.
fn frame_from_pb(f: &pb::LoggedFrame) -> LoggedFrame {
    let ego = f
        .ego
        .as_ref()
        .map_or_else(Pose2::default, |e| Pose2::new(e.x, e.y, e.yaw));
    LoggedFrame {
        frame_index: f.frame_index as usize,
        timestamp_ns: f.timestamp_ns,
        ego,
        ego_speed: f.ego_speed,
        agents: f.agents.iter().map(agent_from_pb).collect(),
    }
}

/// Decodes a scenario window, reporting every bad field (paths relative to the scenario:
/// `frames[3].agents[1].x`). Everything is checked before anything is built, so a rejected
/// window allocates only its violations (at most [`super::MAX_VIOLATIONS`]).
impl TryFrom<&pb::Scenario> for Scenario {
    type Error = Violations;

    fn try_from(s: &pb::Scenario) -> Result<Self, Violations> {
        scenario_with_steps(s, s.steps)
    }
}

/// Decodes `s` as a window of `steps` steps whatever its own `steps` says (an inline scene of
/// a request may leave them to the batch), without copying the message.
pub fn scenario_with_steps(s: &pb::Scenario, steps: u32) -> Result<Scenario, Violations> {
    let mut v = Violations::default();
    if s.frames.is_empty() {
        v.push("frames", "a scene needs at least one frame");
        return Err(v);
    }
    if steps == 0 {
        v.push("steps", "must be at least 1");
    }
    let needed = s.origin as u64 + steps as u64;
    if needed >= s.frames.len() as u64 {
        v.push(
            "frames",
            format!(
                "{} frames given; origin {} + steps {} needs frame index {needed}",
                s.frames.len(),
                s.origin,
                steps
            ),
        );
    }
    for (i, f) in s.frames.iter().enumerate() {
        check_frame(f, i, &mut v);
    }
    if !v.is_empty() {
        return Err(v);
    }
    Scenario::from_frames(
        s.scene_index as usize,
        s.frames.iter().map(frame_from_pb).collect(),
        s.origin as usize,
        steps as usize,
    )
    .map_err(|e| Violations::one("frames", e.to_string()))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A straight-road window: the ego drives at 10 m/s along +x, `n_agents` cars ahead of it
    /// at 10 m spacing drive at the same speed; `frames` frames with origin 2.
    pub fn straight_scenario(n_agents: usize, frames: usize, steps: usize) -> Scenario {
        let frames: Vec<LoggedFrame> = (0..frames)
            .map(|i| {
                let x0 = i as f64;
                LoggedFrame {
                    frame_index: i,
                    timestamp_ns: i as i64 * 100_000_000,
                    ego: Pose2::new(x0, 0.0, 0.0),
                    ego_speed: 10.0,
                    agents: (0..n_agents)
                        .map(|k| AgentState {
                            track_id: TrackId(100 + k as u64),
                            position: Vec2::new(x0 + 10.0 * (k + 1) as f64, 3.5 * (k % 2) as f64),
                            yaw: 0.0,
                            speed: 10.0,
                            length: 4.5,
                            width: 1.8,
                            class: AgentClass::Car,
                            p_car: 0.9,
                        })
                        .collect(),
                }
            })
            .collect();
        Scenario::from_frames(7, frames, 2, steps).expect("scenario")
    }

    fn fields(v: &Violations) -> Vec<&str> {
        v.0.iter().map(|f| f.field.as_str()).collect()
    }

    #[test]
    fn scenario_round_trips_bit_for_bit() {
        let s = straight_scenario(3, 20, 10);
        let wire = pb::Scenario::from(&s);
        assert_eq!(wire.origin, 2);
        assert_eq!(wire.frames.len(), 20);
        let back = Scenario::try_from(&wire).expect("decodes");
        assert_eq!(back, s);
    }

    #[test]
    fn bad_frames_are_reported_with_paths() {
        let s = straight_scenario(2, 12, 5);
        let mut wire = pb::Scenario::from(&s);
        wire.frames[3].agents[1].x = f64::NAN;
        wire.frames[4].ego = None;
        wire.frames[5].agents[0].length = 0.0;
        let v = Scenario::try_from(&wire)
            .expect_err("rejected")
            .under("scenes[1].inline");
        assert_eq!(
            fields(&v),
            [
                "scenes[1].inline.frames[3].agents[1].x",
                "scenes[1].inline.frames[4].ego",
                "scenes[1].inline.frames[5].agents[0].length"
            ]
        );
        let empty = pb::Scenario {
            steps: 3,
            ..Default::default()
        };
        let v = Scenario::try_from(&empty).expect_err("empty").under("s");
        assert_eq!(fields(&v), ["s.frames"]);
        let mut short = pb::Scenario::from(&s);
        short.steps = 40;
        let v = Scenario::try_from(&short).expect_err("short").under("s");
        assert_eq!(v.0[0].field, "s.frames");
    }
}
