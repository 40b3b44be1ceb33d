//! Closed-loop behaviour checks of DRF agents (DRF.md section 6) on hand-built straight-road
//! scenarios: a lead car replaying its log and a DRF follower, the ego parked far away.

use crate::DT;
use crate::geometry::{Pose2, Vec2};
use crate::ids::TrackId;
use crate::rollout::{Instance, ScriptedEgo, unroll};
use crate::scenario::Scenario;
use crate::scene::{AgentClass, AgentState, LoggedFrame};

use super::agent::DrfTraffic;
use super::params::{DesiredSpeed, DrfParams};

const LEAD: TrackId = TrackId(1);
const FOLLOWER: TrackId = TrackId(2);
const LENGTH: f64 = 4.5;

fn car(id: TrackId, x: f64, speed: f64) -> AgentState {
    AgentState {
        track_id: id,
        position: Vec2::new(x, 0.0),
        yaw: 0.0,
        speed,
        length: LENGTH,
        width: 1.8,
        class: AgentClass::Car,
        p_car: 1.0,
    }
}

/// A straight road along +x: the lead starts at `lead_x` with constant speed `lead_v`, the
/// follower's log starts at 0 with speed `follower_v`; the ego is 1 km away.
fn road(lead_x: f64, lead_v: f64, follower_v: f64, steps: usize) -> Scenario {
    let frames = (0..=steps)
        .map(|t| {
            let time = t as f64 * DT;
            LoggedFrame {
                frame_index: t,
                timestamp_ns: (t as i64) * 100_000_000,
                ego: Pose2::new(0.0, 1000.0, 0.0),
                ego_speed: 0.0,
                agents: vec![
                    car(LEAD, lead_x + lead_v * time, lead_v),
                    car(FOLLOWER, follower_v * time, follower_v),
                ],
            }
        })
        .collect();
    Scenario::from_frames(0, frames, 0, steps).expect("valid scenario")
}

/// The follower's simulated states and the lead's logged ones, steps 0..=steps.
fn run(sc: &Scenario, params: DrfParams) -> Vec<(AgentState, AgentState)> {
    let traffic = DrfTraffic::new(sc, &[FOLLOWER], &[params]).expect("traffic");
    let mut inst = [Instance::new(sc, traffic)];
    let out = unroll(&mut inst, &ScriptedEgo::Stop).expect("unroll");
    (0..=sc.steps)
        .map(|t| {
            let f = out[0].controlled_at(t)[0];
            let lead = sc
                .frame(t)
                .agents
                .iter()
                .find(|a| a.track_id == LEAD)
                .copied()
                .expect("lead logged");
            (f, lead)
        })
        .collect()
}

/// Bumper-to-bumper gap.
fn gap(f: &AgentState, lead: &AgentState) -> f64 {
    lead.position.x - f.position.x - LENGTH
}

fn fixed(speed: f64, base: DrfParams) -> DrfParams {
    DrfParams {
        desired_speed: DesiredSpeed::Fixed { speed },
        ..base
    }
}

#[test]
fn follower_stays_on_its_path_and_is_deterministic() {
    let sc = road(60.0, 8.0, 8.0, 100);
    let a = run(&sc, fixed(13.5, DrfParams::follow_up_default()));
    let b = run(&sc, fixed(13.5, DrfParams::follow_up_default()));
    assert_eq!(a, b);
    for (f, _) in &a {
        assert_eq!(f.position.y, 0.0);
        assert_eq!(f.yaw, 0.0);
        assert!(f.speed >= 0.0);
    }
    // Positions advance by the new speed each step.
    for w in a.windows(2) {
        let (p, n) = (&w[0].0, &w[1].0);
        assert!((n.position.x - p.position.x - n.speed * DT).abs() < 1e-9);
    }
}

#[test]
fn time_headway_is_roughly_independent_of_speed() {
    // The follower (desired 13.5 m/s, so it always wants to close in) settles behind leads at
    // three urban speeds. In the keep regime the equilibrium has d_la - gap fixed by the
    // threshold, so gap = v t_la - g0 (g0 ~ 13.6 m here): the bumper gap almost doubles from 8
    // to 13 m/s while the headway t_la - g0 / v changes by ~20 %. The tolerance (max/min
    // headway < 1.3) accepts that and rejects a constant-gap behaviour, whose headway ratio
    // would equal the speed ratio 1.6; the gap ratio must be > 1.6 (well away from constant).
    let mut headways = Vec::new();
    let mut gaps = Vec::new();
    for v in [8.0, 10.5, 13.0] {
        let sc = road(40.0, v, v, 450);
        let states = run(&sc, fixed(13.5, DrfParams::follow_up_default()));
        let tail = &states[states.len() - 50..];
        let mean_gap = tail.iter().map(|(f, l)| gap(f, l)).sum::<f64>() / tail.len() as f64;
        let mean_v = tail.iter().map(|(f, _)| f.speed).sum::<f64>() / tail.len() as f64;
        println!("lead {v} m/s: gap {mean_gap:.2} m, speed {mean_v:.3} m/s");
        assert!(
            (mean_v - v).abs() < 0.1,
            "follower speed {mean_v} vs lead {v}"
        );
        headways.push(mean_gap / mean_v);
        gaps.push(mean_gap);
    }
    let ratio = |x: &[f64]| {
        x.iter().cloned().fold(f64::MIN, f64::max) / x.iter().cloned().fold(f64::MAX, f64::min)
    };
    println!("headways {headways:?}, gaps {gaps:?}");
    assert!(ratio(&headways) < 1.3, "headways {headways:?}");
    assert!(ratio(&gaps) > 1.6, "gaps {gaps:?}");
}

#[test]
fn braking_for_a_stopped_car_starts_earlier_and_harder_when_faster() {
    let mut onsets = Vec::new();
    let mut early_decels = Vec::new();
    for v0 in [8.7, 13.5] {
        let sc = road(150.0, 0.0, v0, 300);
        let states = run(&sc, fixed(v0, DrfParams::follow_up_default()));
        let onset = states
            .iter()
            .position(|(f, _)| f.speed < v0 - 0.05)
            .expect("brakes");
        // The last metres are a slow creep toward the gap whose standstill risk is 1.1 C_t
        // (case 2b), so "stopped" means below 1 m/s.
        let stop = states
            .iter()
            .position(|(f, _)| f.speed < 1.0)
            .expect("stops");
        let onset_gap = gap(&states[onset].0, &states[onset].1);
        // Peak deceleration in the first second of braking. Later both runs end in the
        // p_brake regime at the same gap and brake at the dv_max limit (4 m/s^2), so the
        // difference lies in how hard the keep-regime field makes them start.
        let early_decel = states[onset..onset + 10]
            .windows(2)
            .map(|w| (w[0].0.speed - w[1].0.speed) / DT)
            .fold(f64::MIN, f64::max);
        let mean_decel =
            (states[onset].0.speed - states[stop].0.speed) / ((stop - onset) as f64 * DT);
        let final_gap = gap(&states[states.len() - 1].0, &states[states.len() - 1].1);
        println!(
            "v0 {v0}: onset gap {onset_gap:.1} m, early decel {early_decel:.2}, mean decel \
             {mean_decel:.2}, final gap {final_gap:.2}"
        );
        assert!(
            final_gap > 0.0,
            "v0 {v0}: ran into the stopped car ({final_gap} m)"
        );
        onsets.push(onset_gap);
        early_decels.push(early_decel);
    }
    assert!(onsets[1] > onsets[0] + 10.0, "onsets {onsets:?}");
    assert!(
        early_decels[1] > 1.2 * early_decels[0],
        "decelerations {early_decels:?}"
    );
}

#[test]
fn cautious_keeps_a_larger_gap_and_lower_speed_than_aggressive() {
    let sc = road(40.0, 8.0, 8.0, 400);
    let mut result = Vec::new();
    for params in [DrfParams::cautious(), DrfParams::aggressive()] {
        let states = run(&sc, fixed(13.5, params));
        let tail = &states[states.len() - 100..];
        let mean_gap = tail.iter().map(|(f, l)| gap(f, l)).sum::<f64>() / tail.len() as f64;
        let mean_v = states.iter().map(|(f, _)| f.speed).sum::<f64>() / states.len() as f64;
        let min_gap = states
            .iter()
            .map(|(f, l)| gap(f, l))
            .fold(f64::MAX, f64::min);
        println!("gap {mean_gap:.2}, mean speed {mean_v:.3}, min gap {min_gap:.2}");
        assert!(min_gap > 0.0);
        result.push((mean_gap, mean_v));
    }
    let (cautious, aggressive) = (result[0], result[1]);
    assert!(
        cautious.0 > 2.0 * aggressive.0,
        "{cautious:?} vs {aggressive:?}"
    );
    assert!(cautious.1 < aggressive.1, "{cautious:?} vs {aggressive:?}");
}
