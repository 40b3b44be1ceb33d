//! Metric semantics on small hand-built scenes whose answers can be worked out by hand.

use super::*;
use crate::geometry::{CollisionKind, Pose2, Vec2};
use crate::ids::TrackId;
use crate::rollout::{Instance, ScriptedEgo, unroll};
use crate::scene::{AgentClass, AgentState, LoggedFrame};

/// A straight road along +x: the ego at 10 m/s from x = 0, a car 12 m ahead and a car 8 m
/// behind, both at the ego's speed, for `frames` frames.
fn convoy(frames: usize) -> Vec<LoggedFrame> {
    let car = |id, x: f64| AgentState {
        track_id: TrackId(id),
        position: Vec2::new(x, 0.0),
        yaw: 0.0,
        speed: 10.0,
        length: 4.5,
        width: 1.9,
        class: AgentClass::Car,
        p_car: 1.0,
    };
    (0..frames)
        .map(|i| {
            let x = i as f64;
            LoggedFrame {
                frame_index: i,
                timestamp_ns: i as i64 * 100_000_000,
                ego: Pose2::new(x, 0.0, 0.0),
                ego_speed: 10.0,
                agents: vec![car(1, x + 12.0), car(2, x - 8.0)],
            }
        })
        .collect()
}

fn window(frames: usize, steps: usize) -> Scenario {
    Scenario::from_frames(0, convoy(frames), 0, steps).expect("valid scenario")
}

fn run(sc: &Scenario, ego: ScriptedEgo) -> Metrics {
    let mut inst = [Instance::log_replay(sc)];
    let r = unroll(&mut inst, &ego).expect("unroll");
    evaluate(sc, &r[0], &MetricsConfig::default())
}

#[test]
fn replay_fails_nothing() {
    let sc = window(60, 40);
    let m = run(&sc, ScriptedEgo::Replay);
    assert!(m.failures.is_empty(), "{:?}", m.failures);
    assert!(m.intervention.is_none());
    assert!(m.displacement_error.iter().all(|&d| d == 0.0));
    assert!((m.driven_distance - 40.0).abs() < 1e-9);
    assert_eq!(m.distance_to_reference.len(), (41.0 * 0.8) as usize);
}

#[test]
fn stopping_is_a_rear_collision_at_the_right_frame() {
    // The follower is 8 m behind centre to centre: boxes (4.87 + 4.5) / 2 = 4.685 m long each
    // half-sum, so contact when the gap closes by 8 - 4.685 = 3.315 m, at 1 m per frame: frame 4.
    let sc = window(60, 20);
    let m = run(&sc, ScriptedEgo::Stop);
    let rear = m
        .first_collision(CollisionKind::Rear)
        .expect("rear collision");
    assert_eq!(rear.frame, 4);
    assert_eq!(rear.track_id, TrackId(2));
    assert_eq!(
        m.intervention,
        Some(Failure {
            validator: Validator::CollisionRear,
            frame: 4
        })
    );
    // A stopped ego also drifts from the log, but only by 1 m per frame: 20 m < 30 m, and the
    // distance to the reference stays 0 as long as the ego sits on the logged path.
    assert!(!m.fails(Validator::Displacement));
    assert!(!m.fails(Validator::DistanceToReference));
}

#[test]
fn speeding_is_a_front_collision_then_off_reference() {
    // 3 m/step closes 2 m per step on the leader: contact when 12 - 2t <= 4.685, t = 4.
    let sc = window(60, 20);
    let m = run(&sc, ScriptedEgo::Advance(3.0));
    assert_eq!(
        m.first_collision(CollisionKind::Front).map(|c| c.frame),
        Some(4)
    );
    assert_eq!(
        m.intervention.map(|f| f.validator),
        Some(Validator::CollisionFront)
    );
    // The window's logged path ends at x = 20 (steps 0..=20); the ego passes x = 24 at t = 8.
    let off = m
        .failures
        .iter()
        .find(|f| f.validator == Validator::DistanceToReference)
        .expect("off reference");
    assert_eq!(off.frame, 9);
    assert_eq!(m.processed_failures().len(), 1);
    assert!(m.driven_distance_before_intervention < m.driven_distance);
    assert!((m.driven_distance_before_intervention - 12.0).abs() < 1e-9);
}

#[test]
fn passive_ego_needs_23_frames_in_a_row() {
    // Stopping loses 10 m/s at once; a rear collision happens too, but the speed validators
    // are reported beside interventions. 22 steps: frames 1..=22 violate, 22 frames: no.
    let m = run(&window(80, 22), ScriptedEgo::Stop);
    assert!(!m.fails(Validator::PassiveEgo));
    let m = run(&window(80, 23), ScriptedEgo::Stop);
    let f = m
        .failures
        .iter()
        .find(|f| f.validator == Validator::PassiveEgo)
        .expect("passive");
    assert_eq!(f.frame, 23);
    assert!(
        m.processed_failures()
            .iter()
            .any(|f| f.validator == Validator::PassiveEgo)
    );
}

#[test]
fn displacement_fails_above_30_m() {
    // Advancing 2.6 m per step gains 1.6 m per step on the log: 30 m is passed at step 19.
    let sc = Scenario::from_frames(
        0,
        convoy(60)
            .into_iter()
            .map(|mut f| {
                f.agents.clear();
                f
            })
            .collect(),
        0,
        25,
    )
    .expect("scenario");
    let m = run(&sc, ScriptedEgo::Advance(2.6));
    let f = m
        .failures
        .iter()
        .find(|f| f.validator == Validator::Displacement)
        .expect("displacement");
    assert_eq!(f.frame, 19);
    // Off-reference comes first (the log ends at x = 25 after 25 steps: 4 m past at x = 29,
    // reached at step 12), so it is the intervention.
    assert_eq!(
        m.intervention.map(|f| f.validator),
        Some(Validator::DistanceToReference)
    );
}

#[test]
fn summary_counts_raw_and_processed() {
    let sc = window(60, 20);
    let all = [
        run(&sc, ScriptedEgo::Replay),
        run(&sc, ScriptedEgo::Stop),
        run(&sc, ScriptedEgo::Advance(3.0)),
    ];
    let s = Summary::of(&all);
    assert_eq!(s.scenarios, 3);
    // Log-replayed agents drive on through the ego, so a collision that starts at the rear
    // sweeps through side and front too: raw counts see every kind in both failing unrolls,
    // intervention processing keeps only the first.
    assert_eq!(
        (s.collision_front, s.collision_rear, s.collision_side),
        (2, 2, 2)
    );
    assert_eq!(s.off_road, 1);
    assert_eq!(s.interventions.off_road, 0);
    assert_eq!(s.interventions.collision_front, 1);
    assert_eq!(s.interventions.collision_rear, 1);
}

#[test]
fn accidents_count_distinct_agents_hit_plus_off_road() {
    let sc = window(60, 20);
    // The stopped ego is driven through by the follower only: one accident, although the
    // follower's box sweeps rear, side and front.
    let m = run(&sc, ScriptedEgo::Stop);
    assert!(m.fails(Validator::CollisionRear) && m.fails(Validator::CollisionSide));
    assert_eq!(m.accidents(), 1);
    // The speeding ego hits the leader and leaves the reference: two.
    assert_eq!(run(&sc, ScriptedEgo::Advance(3.0)).accidents(), 2);
    assert_eq!(run(&sc, ScriptedEgo::Replay).accidents(), 0);
}
