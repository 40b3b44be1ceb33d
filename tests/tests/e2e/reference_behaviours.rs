//! METRICS.md's reference behaviours on the real Lyft sample: scripted egos moving a fixed
//! distance per step for 20 steps from the start of the scene, every other agent replaying the
//! log, each fail exactly one validator after l5kit's intervention processing.

use drfsearch_sim::metrics::{Metrics, MetricsConfig, Validator, evaluate};
use drfsearch_sim::rollout::{Instance, ScriptedEgo, unroll};
use drfsearch_tests::sample_scenario;

fn run(ego: ScriptedEgo) -> Metrics {
    let sc = sample_scenario(0, 20);
    let mut inst = [Instance::log_replay(&sc)];
    let r = unroll(&mut inst, &ego).expect("unroll");
    evaluate(&sc, &r[0], &MetricsConfig::default())
}

fn only_failure(m: &Metrics) -> Validator {
    let f = m.processed_failures();
    assert_eq!(
        f.len(),
        1,
        "expected exactly one failing validator, got {f:?} (raw {:?})",
        m.failures
    );
    f[0].validator
}

#[test]
fn stopped_ego_is_hit_from_behind() {
    let m = run(ScriptedEgo::Stop);
    assert_eq!(only_failure(&m), Validator::CollisionRear);
    // Nothing else goes wrong before the hit: the ego sits on its logged path.
    assert_eq!(m.max_distance_to_reference(), 0.0);
}

#[test]
fn two_metres_per_step_leaves_the_reference_trajectory() {
    let m = run(ScriptedEgo::Advance(2.0));
    assert_eq!(only_failure(&m), Validator::DistanceToReference);
    assert!(m.first_any_collision().is_none());
    assert!(m.max_distance_to_reference() > 4.0);
}

#[test]
fn five_metres_per_step_hits_the_car_ahead() {
    let m = run(ScriptedEgo::Advance(5.0));
    assert_eq!(only_failure(&m), Validator::CollisionFront);
}

#[test]
fn log_replay_fails_nothing() {
    let m = run(ScriptedEgo::Replay);
    assert!(m.failures.is_empty(), "{:?}", m.failures);
    assert!(m.intervention.is_none());
    assert_eq!(m.max_displacement(), 0.0);
    // The logged ego drives about 6-13 m/s: 20 steps cover 12-27 m.
    assert!(
        (12.0..27.0).contains(&m.driven_distance),
        "{}",
        m.driven_distance
    );
}
