//! DRF hot-path benchmarks: one DRF agent's controller update among 10 nearby vehicles (the
//! per-agent, per-step cost of a search shard; target < 3 us), the risk integral of one
//! vehicle, the ego's risk, and a short closed-loop unroll with four DRF agents.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use drfsearch_sim::TrackId;
use drfsearch_sim::drf::{DrfParams, DrfTraffic, Field, FieldParams, box_risk, ego_risk};
use drfsearch_sim::geometry::{OrientedBox, Pose2, Vec2};
use drfsearch_sim::rollout::{Instance, ScriptedEgo, unroll};
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::scene::{AgentClass, AgentState, LoggedFrame};

fn car(id: u64, x: f64, y: f64, yaw: f64, speed: f64) -> AgentState {
    AgentState {
        track_id: TrackId(id),
        position: Vec2::new(x, y),
        yaw,
        speed,
        length: 4.6,
        width: 1.9,
        class: AgentClass::Car,
        p_car: 1.0,
    }
}

/// Track 1 drives along a gentle left curve (radius 200 m) at 9 m/s; ten other vehicles sit
/// within 40 m: a lead in its lane, cars in the next lane and oncoming, one crossing ahead,
/// others behind. The ego is 15 m behind in the same lane.
fn busy_street(steps: usize) -> Scenario {
    let r = 200.0;
    let on_curve = |s: f64, lateral: f64| {
        let a = s / r;
        let rr = r - lateral;
        (rr * a.sin(), r - rr * a.cos(), a)
    };
    let frames = (0..=steps)
        .map(|t| {
            let time = t as f64 * 0.1;
            let mut agents = Vec::new();
            let (x, y, yaw) = on_curve(9.0 * time, 0.0);
            agents.push(car(1, x, y, yaw, 9.0));
            let others = [
                (2, 22.0, 0.0, 7.0),
                (3, 8.0, 3.5, 9.0),
                (4, 30.0, 3.5, 10.0),
                (5, 15.0, -3.5, -9.0),
                (6, 35.0, -3.5, -8.0),
                (7, -10.0, 0.2, 9.0),
                (8, -20.0, 3.4, 9.0),
                (9, 3.0, -3.6, -10.0),
            ];
            for (id, s, lat, v) in others {
                let (x, y, yaw) = on_curve(s + v * time, lat);
                let yaw = if v < 0.0 {
                    yaw + std::f64::consts::PI
                } else {
                    yaw
                };
                agents.push(car(id, x, y, yaw, v.abs()));
            }
            // A car crossing 28 m ahead and a parked van.
            agents.push(car(
                10,
                28.0,
                -12.0 + 5.0 * time,
                std::f64::consts::FRAC_PI_2,
                5.0,
            ));
            agents.push(AgentState {
                class: AgentClass::Van,
                ..car(11, 12.0, 7.0, 0.1, 0.0)
            });
            LoggedFrame {
                frame_index: t,
                timestamp_ns: t as i64 * 100_000_000,
                ego: Pose2::new(-15.0, 0.0, 0.0),
                ego_speed: 8.0,
                agents,
            }
        })
        .collect();
    Scenario::from_frames(0, frames, 0, steps).expect("scenario")
}

fn controller_update(c: &mut Criterion) {
    let sc = busy_street(60);
    let frame = sc.frame(0);
    let mut traffic =
        DrfTraffic::new(&sc, &[TrackId(1)], &[DrfParams::follow_up_default()]).expect("traffic");
    let current = [frame.agents[0]];
    let mut next = current;
    let ego = frame.ego;
    c.bench_function("drf/controller_update_10_vehicles", |b| {
        b.iter(|| {
            traffic.advance(
                0,
                &ego,
                black_box(&frame.agents),
                black_box(&current),
                &mut next,
            );
            black_box(next[0].speed)
        })
    });
}

fn risk_one_vehicle(c: &mut Criterion) {
    let params = FieldParams::ego_default();
    let lead = OrientedBox::new(Vec2::new(15.0, 0.4), 0.05, 4.6, 1.9);
    let d_la = params.d_la(10.0);
    let straight = Field::new(Pose2::default(), 0.0, &params);
    let arc = Field::new(Pose2::default(), 0.02, &params);
    c.bench_function("drf/risk_one_vehicle_straight", |b| {
        b.iter(|| {
            box_risk(
                &straight,
                black_box(&lead),
                d_la,
                params.p,
                params.vehicle_cost,
            )
        })
    });
    c.bench_function("drf/risk_one_vehicle_arc", |b| {
        b.iter(|| box_risk(&arc, black_box(&lead), d_la, params.p, params.vehicle_cost))
    });
    let sc = busy_street(1);
    let agents = &sc.frame(0).agents;
    let ego = sc.frame(0).ego;
    c.bench_function("drf/ego_risk_11_vehicles", |b| {
        b.iter(|| ego_risk(ego, 8.0, 0.01, black_box(agents).iter(), &params))
    });
}

fn short_unroll(c: &mut Criterion) {
    let sc = busy_street(40);
    let tracks = [TrackId(1), TrackId(2), TrackId(3), TrackId(7)];
    let params = vec![DrfParams::follow_up_default(); tracks.len()];
    c.bench_function("drf/unroll_40_steps_4_agents", |b| {
        b.iter(|| {
            let traffic = DrfTraffic::new(&sc, &tracks, &params).expect("traffic");
            let mut inst = [Instance::new(&sc, traffic)];
            unroll(&mut inst, &ScriptedEgo::Stop).expect("unroll")
        })
    });
}

criterion_group!(benches, controller_update, risk_one_vehicle, short_unroll);
criterion_main!(benches);
