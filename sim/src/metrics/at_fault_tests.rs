//! nuPlan's at-fault categories on constructed scenes whose answers can be worked out by hand,
//! and the classification's boundaries (speeds, the behind angle, the corridor's edge).

use super::*;
use crate::geometry::{CollisionKind, Pose2, Vec2};
use crate::ids::TrackId;
use crate::metrics::{Metrics, MetricsConfig, Summary, evaluate};
use crate::rollout::{EgoAction, EgoPolicy, Instance, PolicyError, ScriptedEgo, StepView, unroll};
use crate::scene::{AgentClass, AgentState, LoggedFrame};

fn car(id: u64, x: f64, y: f64, speed: f64) -> AgentState {
    AgentState {
        track_id: TrackId(id),
        position: Vec2::new(x, y),
        yaw: 0.0,
        speed,
        length: 4.5,
        width: 1.9,
        class: AgentClass::Car,
        p_car: 1.0,
    }
}

/// A straight road along +x: the logged ego at `ego_step` metres per frame from x = 0 (speed
/// `ego_step / DT`), and the agents of frame `i` from `agents(i)`.
fn road(
    frames: usize,
    ego_step: f64,
    agents: impl Fn(usize) -> Vec<AgentState>,
) -> Vec<LoggedFrame> {
    (0..frames)
        .map(|i| LoggedFrame {
            frame_index: i,
            timestamp_ns: i as i64 * 100_000_000,
            ego: Pose2::new(i as f64 * ego_step, 0.0, 0.0),
            ego_speed: ego_step / DT,
            agents: agents(i),
        })
        .collect()
}

fn scenario(frames: Vec<LoggedFrame>, steps: usize) -> Scenario {
    Scenario::from_frames(0, frames, 0, steps).expect("valid scenario")
}

fn run(sc: &Scenario, ego: &dyn EgoPolicy) -> Metrics {
    let mut inst = [Instance::log_replay(sc)];
    let r = unroll(&mut inst, ego).expect("unroll");
    evaluate(sc, &r[0], &MetricsConfig::default())
}

/// An ego that moves `forward` metres and `left` metres per step in its own frame.
struct Drift {
    forward: f64,
    left: f64,
}

impl EgoPolicy for Drift {
    fn name(&self) -> String {
        "drift".into()
    }

    fn plan(&self, batch: &[StepView<'_>], actions: &mut [EgoAction]) -> Result<(), PolicyError> {
        for a in actions.iter_mut().take(batch.len()) {
            *a = EgoAction::Relative(Pose2::new(self.forward, self.left, 0.0));
        }
        Ok(())
    }
}

/// The only contact of an unroll.
fn only(m: &Metrics) -> Contact {
    assert_eq!(m.contacts.len(), 1, "{:?}", m.contacts);
    m.contacts[0]
}

#[test]
fn a_stopped_ego_hit_from_behind_is_never_at_fault() {
    // The ego stops; two followers 8 and 16 m behind at 10 m/s drive through it. l5kit calls
    // this a rear collision; nuPlan a stopped-ego collision, once per follower.
    let sc = scenario(
        road(60, 1.0, |i| {
            let x = i as f64;
            vec![
                car(1, x + 12.0, 0.0, 10.0),
                car(2, x - 8.0, 0.0, 10.0),
                car(3, x - 16.0, 0.0, 10.0),
            ]
        }),
        20,
    );
    let m = run(&sc, &ScriptedEgo::Stop);
    assert!(m.first_collision(CollisionKind::Rear).is_some());
    let ids: Vec<_> = m.contacts.iter().map(|c| c.track_id).collect();
    assert_eq!(ids, [TrackId(2), TrackId(3)], "each follower once");
    for c in &m.contacts {
        assert_eq!(c.category, CollisionCategory::StoppedEgo);
        assert_eq!(c.ego_speed, 0.0);
        assert!(!c.at_fault());
    }
    // Follower 2 closes 8 - 4.685 m at 1 m per frame: first contact at frame 4.
    assert_eq!(m.contacts[0].frame, 4);
    assert!(!m.at_fault());
    assert_eq!(m.at_fault_collisions(), 0);
}

#[test]
fn driving_into_a_parked_car_is_a_stopped_track_collision_at_fault() {
    // A car parked 15 m ahead; the ego replays its log at 10 m/s through it.
    let sc = scenario(road(60, 1.0, |_| vec![car(7, 15.0, 0.0, 0.0)]), 20);
    let m = run(&sc, &ScriptedEgo::Replay);
    let c = only(&m);
    assert_eq!(c.category, CollisionCategory::StoppedTrack);
    // 15 - 4.685 = 10.315 m: the boxes meet at frame 11.
    assert_eq!(c.frame, 11);
    assert!((c.ego_speed - 10.0).abs() < 1e-9);
    assert!(c.at_fault() && m.at_fault());
}

#[test]
fn closing_on_a_slower_leader_is_an_active_front_collision_at_fault() {
    // The leader drives 5 m/s from 10 m ahead; the ego replays 10 m/s: it gains 0.5 m a frame
    // and meets the leader when 10 - 0.5 t <= 4.685, at frame 11.
    let sc = scenario(
        road(60, 1.0, |i| vec![car(4, 10.0 + 0.5 * i as f64, 0.0, 5.0)]),
        20,
    );
    let m = run(&sc, &ScriptedEgo::Replay);
    let c = only(&m);
    assert_eq!((c.category, c.frame), (CollisionCategory::ActiveFront, 11));
    assert!(!c.off_corridor);
    assert!(c.at_fault());
}

#[test]
fn a_faster_follower_is_an_active_rear_collision_not_at_fault() {
    // The ego replays 5 m/s; a follower 10 m behind drives 15 m/s.
    let sc = scenario(
        road(60, 0.5, |i| vec![car(5, -10.0 + 1.5 * i as f64, 0.0, 15.0)]),
        20,
    );
    let m = run(&sc, &ScriptedEgo::Replay);
    let c = only(&m);
    assert_eq!(c.category, CollisionCategory::ActiveRear);
    assert!(!c.at_fault() && !m.at_fault());
    assert!(m.first_collision(CollisionKind::Rear).is_some());
}

/// A car alongside in the left lane, level with the ego and at its speed, at `y(i)` in frame
/// `i`.
fn alongside(y: impl Fn(usize) -> f64) -> Scenario {
    scenario(road(60, 1.0, |i| vec![car(6, i as f64, y(i), 10.0)]), 20)
}

#[test]
fn a_cut_in_on_an_ego_in_its_lane_is_lateral_and_not_at_fault() {
    // The neighbour drifts in 0.2 m a frame from y = 3.5; the boxes meet when the gap between
    // centres is (1.85 + 1.9) / 2 = 1.875 m, at frame 9 (y = 1.7).
    let sc = alongside(|i| (3.5 - 0.2 * i as f64).max(0.0));
    let m = run(&sc, &ScriptedEgo::Replay);
    let c = only(&m);
    assert_eq!((c.category, c.frame), (CollisionCategory::ActiveLateral, 9));
    assert!(!c.off_corridor, "the ego replays its log");
    assert!(!c.at_fault());
    // l5kit sees a side collision.
    assert!(m.first_collision(CollisionKind::Side).is_some());
}

#[test]
fn a_lateral_collision_of_an_ego_straddling_its_corridor_is_at_fault() {
    // The neighbour keeps its lane at y = 2.9; the ego drifts left 0.1 m a frame off its logged
    // path (y = 0): contact when its y reaches 2.9 - 1.875 = 1.025, at frame 11 (y = 1.1), when
    // its left corners are 1.1 + 0.925 m > 1.75 m from the path.
    let sc = alongside(|_| 2.9);
    let m = run(
        &sc,
        &Drift {
            forward: 1.0,
            left: 0.1,
        },
    );
    let c = only(&m);
    assert_eq!(
        (c.category, c.frame),
        (CollisionCategory::ActiveLateral, 11)
    );
    assert!(c.off_corridor);
    assert!(c.at_fault() && m.at_fault());
    let s = Summary::of([&m]);
    assert_eq!((s.at_fault, s.at_fault_collisions), (1, 1));
    assert_eq!(s.categories.active_lateral, 1);
    assert_eq!(s.categories.active_front + s.categories.stopped_ego, 0);
}

/// A scene whose agent touches the ego at frame 0: the logged ego speed decides whether the ego
/// is stopped, the agent's logged speed whether the track is.
fn touching_at_start(ego_speed: f64, track_speed: f64) -> Contact {
    let mut frames = road(30, 0.0, |_| vec![car(9, 4.0, 0.0, track_speed)]);
    frames[0].ego_speed = ego_speed;
    let m = run(&scenario(frames, 5), &ScriptedEgo::Stop);
    assert_eq!(m.contacts[0].frame, 0);
    m.contacts[0]
}

#[test]
fn the_stopped_speeds_are_inclusive_bounds() {
    let cat = |ego: f64, track: f64| touching_at_start(ego, track).category;
    // The ego: at most 0.05 m/s is stopped, whatever the track does.
    assert_eq!(cat(0.05, 3.0), CollisionCategory::StoppedEgo);
    assert_eq!(cat(0.05, 0.0), CollisionCategory::StoppedEgo);
    assert_eq!(cat(0.0501, 3.0), CollisionCategory::ActiveFront);
    // The track: at most 0.005 m/s is stopped.
    assert_eq!(cat(1.0, 0.005), CollisionCategory::StoppedTrack);
    assert_eq!(cat(1.0, 0.0051), CollisionCategory::ActiveFront);
    let c = touching_at_start(0.0501, 0.005);
    assert_eq!((c.ego_speed, c.track_speed), (0.0501, 0.005));
}

#[test]
fn behind_means_more_than_150_degrees_from_the_heading_at_the_rear_axle() {
    let cfg = AtFaultConfig::default();
    let ego = Pose2::new(0.0, 0.0, 0.0);
    let axle = -cfg.rear_axle_to_center;
    // A track 4 m from the rear axle in direction `deg` from the ego's heading.
    let at = |deg: f64| {
        let a = deg.to_radians();
        classify(
            &ego,
            5.0,
            &car(1, axle + 4.0 * a.cos(), 4.0 * a.sin(), 5.0),
            &cfg,
        )
    };
    assert_eq!(at(180.0), CollisionCategory::ActiveRear);
    assert_eq!(at(150.5), CollisionCategory::ActiveRear);
    assert_eq!(at(-150.5), CollisionCategory::ActiveRear);
    assert_ne!(at(149.5), CollisionCategory::ActiveRear);
    assert_ne!(at(-149.5), CollisionCategory::ActiveRear);
    // On the axle itself: no direction, not behind.
    assert_ne!(
        classify(&ego, 5.0, &car(1, axle, 0.0, 5.0), &cfg),
        CollisionCategory::ActiveRear
    );
    // The rule turns with the ego.
    let turned = Pose2::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
    assert_eq!(
        classify(&turned, 5.0, &car(1, 0.0, -5.0, 5.0), &cfg),
        CollisionCategory::ActiveRear
    );
}

#[test]
fn front_means_touching_the_front_bumper_corners_included() {
    let cfg = AtFaultConfig::default();
    let ego = Pose2::new(0.0, 0.0, 0.0);
    let front = 0.5 * crate::EGO_EXTENT.0;
    let half_w = 0.5 * crate::EGO_EXTENT.1;
    // A small box whose rear-right corner sits exactly on the ego's front-left corner.
    let mut corner = car(2, front + 0.5, half_w + 0.5, 3.0);
    corner.length = 1.0;
    corner.width = 1.0;
    assert_eq!(
        classify(&ego, 5.0, &corner, &cfg),
        CollisionCategory::ActiveFront
    );
    // Moved back along the ego's side until its front edge is 1 cm behind the bumper, it only
    // touches the side.
    corner.position.x -= 1.01;
    assert_eq!(
        classify(&ego, 5.0, &corner, &cfg),
        CollisionCategory::ActiveLateral
    );
}

#[test]
fn the_corridor_is_the_logged_path_one_lane_wide() {
    let sc = scenario(road(30, 1.0, |_| vec![]), 10);
    let corridor = Corridor::of(&sc, 3.5);
    // Corners at 0.925 m from the path: 0.825 m of lateral room on each side.
    assert!(!corridor.leaves(&Pose2::new(5.0, 0.82, 0.0)));
    assert!(corridor.leaves(&Pose2::new(5.0, 0.83, 0.0)));
    assert!(corridor.leaves(&Pose2::new(5.0, -0.83, 0.0)));
    // Turned across the lane, the front corners stick out.
    assert!(corridor.leaves(&Pose2::new(5.0, 0.0, 0.6)));
    // The path runs on one ego length past its last logged position (x = 29)...
    assert!(!corridor.leaves(&Pose2::new(29.0 + 2.4, 0.0, 0.0)));
    assert!(corridor.leaves(&Pose2::new(29.0 + 7.0, 0.0, 0.0)));
    // ... and a standing ego's corridor runs along its logged heading.
    let standing = scenario(road(30, 0.0, |_| vec![]), 10);
    let c = Corridor::of(&standing, 3.5);
    assert!(!c.leaves(&Pose2::new(0.0, 0.0, 0.0)));
    assert!(c.leaves(&Pose2::new(0.0, 0.0, std::f64::consts::FRAC_PI_2)));
    assert!((c.distance(Vec2::new(-3.0, 2.0)) - 2.0).abs() < 1e-12);
}

#[test]
fn at_fault_follows_the_category() {
    use CollisionCategory::*;
    for off in [false, true] {
        assert!(StoppedTrack.at_fault(off) && ActiveFront.at_fault(off));
        assert!(!StoppedEgo.at_fault(off) && !ActiveRear.at_fault(off));
        assert_eq!(ActiveLateral.at_fault(off), off);
    }
}
