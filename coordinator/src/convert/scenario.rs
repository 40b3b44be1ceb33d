//! `Scenario` <-> `drfsearch.v1.Scenario`: scenario windows travel inline in leases and in
//! inline-scene submissions.

use drfsearch_proto::v1 as pb;
use drfsearch_sim::TrackId;
use drfsearch_sim::geometry::{Pose2, Vec2};
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::scene::{AgentClass, AgentState, LoggedFrame};

use super::Violations;

pub fn class_to_pb(c: AgentClass) -> pb::AgentClass {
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

pub fn class_from_pb(c: pb::AgentClass) -> AgentClass {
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

fn pose_to_pb(p: &Pose2) -> pb::Pose2 {
    pb::Pose2 {
        x: p.x,
        y: p.y,
        yaw: p.yaw,
    }
}

/// Encodes a scenario window (never fails).
pub fn scenario_to_pb(s: &Scenario) -> pb::Scenario {
    pb::Scenario {
        scene_index: s.scene_index as u64,
        origin: s.history_len() as u32,
        steps: s.steps as u32,
        frames: s
            .all_frames()
            .iter()
            .map(|f| pb::LoggedFrame {
                frame_index: f.frame_index as u64,
                timestamp_ns: f.timestamp_ns,
                ego: Some(pose_to_pb(&f.ego)),
                ego_speed: f.ego_speed,
                agents: f
                    .agents
                    .iter()
                    .map(|a| pb::AgentState {
                        track_id: a.track_id.0,
                        x: a.position.x,
                        y: a.position.y,
                        yaw: a.yaw,
                        speed: a.speed,
                        length: a.length,
                        width: a.width,
                        class: class_to_pb(a.class) as i32,
                        p_car: a.p_car,
                    })
                    .collect(),
            })
            .collect(),
    }
}

/// Decodes a scenario window, reporting every bad field under `path` (e.g. `scenes[0].inline`).
/// Returns `None` when anything was wrong.
pub fn scenario_from_pb(s: &pb::Scenario, path: &str, v: &mut Violations) -> Option<Scenario> {
    let before = v.0.len();
    if s.frames.is_empty() {
        v.push(format!("{path}.frames"), "a scene needs at least one frame");
        return None;
    }
    if s.steps == 0 {
        v.push(format!("{path}.steps"), "must be at least 1");
    }
    let needed = s.origin as u64 + s.steps as u64;
    if needed >= s.frames.len() as u64 {
        v.push(
            format!("{path}.frames"),
            format!(
                "{} frames given; origin {} + steps {} needs frame index {needed}",
                s.frames.len(),
                s.origin,
                s.steps
            ),
        );
    }
    let mut frames = Vec::with_capacity(s.frames.len());
    for (i, f) in s.frames.iter().enumerate() {
        let fp = format!("{path}.frames[{i}]");
        let ego = match &f.ego {
            Some(e) => {
                v.finite(|| format!("{fp}.ego.x"), e.x);
                v.finite(|| format!("{fp}.ego.y"), e.y);
                v.finite(|| format!("{fp}.ego.yaw"), e.yaw);
                Pose2::new(e.x, e.y, e.yaw)
            }
            None => {
                v.push(format!("{fp}.ego"), "the ego pose is required");
                Pose2::default()
            }
        };
        if !(f.ego_speed.is_finite() && f.ego_speed >= 0.0) {
            v.push(
                format!("{fp}.ego_speed"),
                format!("must be finite and non-negative, got {}", f.ego_speed),
            );
        }
        let mut agents = Vec::with_capacity(f.agents.len());
        for (k, a) in f.agents.iter().enumerate() {
            let ap = format!("{fp}.agents[{k}]");
            v.finite(|| format!("{ap}.x"), a.x);
            v.finite(|| format!("{ap}.y"), a.y);
            v.finite(|| format!("{ap}.yaw"), a.yaw);
            if !(a.speed.is_finite() && a.speed >= 0.0) {
                v.push(
                    format!("{ap}.speed"),
                    format!("must be finite and non-negative, got {}", a.speed),
                );
            }
            for (name, val) in [("length", a.length), ("width", a.width)] {
                if !(val.is_finite() && val > 0.0) {
                    v.push(
                        format!("{ap}.{name}"),
                        format!("must be finite and positive, got {val}"),
                    );
                }
            }
            if !(a.p_car.is_finite() && (0.0..=1.0).contains(&a.p_car)) {
                v.push(
                    format!("{ap}.p_car"),
                    format!("must be in [0, 1], got {}", a.p_car),
                );
            }
            let class = match pb::AgentClass::try_from(a.class) {
                Ok(c) => class_from_pb(c),
                Err(_) => {
                    v.push(format!("{ap}.class"), format!("unknown class {}", a.class));
                    AgentClass::Unknown
                }
            };
            agents.push(AgentState {
                track_id: TrackId(a.track_id),
                position: Vec2::new(a.x, a.y),
                yaw: a.yaw,
                speed: a.speed,
                length: a.length,
                width: a.width,
                class,
                p_car: a.p_car,
            });
        }
        frames.push(LoggedFrame {
            frame_index: f.frame_index as usize,
            timestamp_ns: f.timestamp_ns,
            ego,
            ego_speed: f.ego_speed,
            agents,
        });
    }
    if v.0.len() > before {
        return None;
    }
    match Scenario::from_frames(
        s.scene_index as usize,
        frames,
        s.origin as usize,
        s.steps as usize,
    ) {
        Ok(sc) => Some(sc),
        Err(e) => {
            v.push(format!("{path}.frames"), e.to_string());
            None
        }
    }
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

    #[test]
    fn scenario_round_trips_bit_for_bit() {
        let s = straight_scenario(3, 20, 10);
        let wire = scenario_to_pb(&s);
        assert_eq!(wire.origin, 2);
        assert_eq!(wire.frames.len(), 20);
        let mut v = Violations::default();
        let back = scenario_from_pb(&wire, "scene", &mut v).expect("decodes");
        assert!(v.is_empty(), "{v:?}");
        assert_eq!(back, s);
    }

    #[test]
    fn bad_frames_are_reported_with_paths() {
        let s = straight_scenario(2, 12, 5);
        let mut wire = scenario_to_pb(&s);
        wire.frames[3].agents[1].x = f64::NAN;
        wire.frames[4].ego = None;
        wire.frames[5].agents[0].length = 0.0;
        let mut v = Violations::default();
        assert!(scenario_from_pb(&wire, "scenes[1].inline", &mut v).is_none());
        let fields: Vec<_> = v.0.iter().map(|f| f.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "scenes[1].inline.frames[3].agents[1].x",
                "scenes[1].inline.frames[4].ego",
                "scenes[1].inline.frames[5].agents[0].length"
            ]
        );
        let mut v = Violations::default();
        let empty = pb::Scenario {
            steps: 3,
            ..Default::default()
        };
        assert!(scenario_from_pb(&empty, "s", &mut v).is_none());
        assert_eq!(v.0[0].field, "s.frames");
        let mut v = Violations::default();
        let mut short = scenario_to_pb(&s);
        short.steps = 40;
        assert!(scenario_from_pb(&short, "s", &mut v).is_none());
        assert_eq!(v.0[0].field, "s.frames");
    }
}
