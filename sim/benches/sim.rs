//! Simulator benchmarks on the real Lyft sample: rollout throughput and collision checks.
//!
//! `cargo bench -p drfsearch-sim --bench sim`. Throughput is reported by criterion in
//! elements per second, where an element is one scene-step (one instance advanced by 0.1 s).

use std::hint::black_box;

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use drfsearch_sim::TrackId;
use drfsearch_sim::geometry::{OrientedBox, Vec2};
use drfsearch_sim::metrics::{MetricsConfig, detect_collision, evaluate};
use drfsearch_sim::rollout::{Instance, ScriptedEgo, unroll};
use drfsearch_sim::scenario::{Scenario, ScenarioConfig};
use drfsearch_sim::scene::{AgentClass, AgentState, ego_box};
use drfsearch_sim::zarr::ZarrDataset;

const BATCH: usize = 256;
const STEPS: usize = 40;

fn sample_scenario() -> Scenario {
    let path = drfsearch_sim::testdata::require_lyft_sample();
    let scene = ZarrDataset::open(&path)
        .and_then(|d| d.load_scene(0))
        .expect("load the sample scene");
    Scenario::from_scene(
        &scene,
        &ScenarioConfig {
            start_frame: 10,
            steps: STEPS,
            ..Default::default()
        },
    )
    .expect("scenario window")
}

fn rollouts(c: &mut Criterion) {
    let sc = sample_scenario();
    let policy = ScriptedEgo::Advance(1.0);
    let mut g = c.benchmark_group("rollout");
    g.throughput(Throughput::Elements((BATCH * STEPS) as u64));
    g.sample_size(20);
    g.bench_function("unroll_256x40_log_replay", |b| {
        b.iter_batched(
            || {
                (0..BATCH)
                    .map(|_| Instance::log_replay(&sc))
                    .collect::<Vec<_>>()
            },
            |mut inst| black_box(unroll(&mut inst, &policy).expect("unroll")),
            BatchSize::SmallInput,
        )
    });
    g.bench_function("unroll_and_metrics_256x40", |b| {
        b.iter_batched(
            || {
                (0..BATCH)
                    .map(|_| Instance::log_replay(&sc))
                    .collect::<Vec<_>>()
            },
            |mut inst| {
                let r = unroll(&mut inst, &policy).expect("unroll");
                let cfg = MetricsConfig::default();
                black_box(r.iter().map(|r| evaluate(&sc, r, &cfg)).collect::<Vec<_>>())
            },
            BatchSize::SmallInput,
        )
    });
    g.finish();
}

fn car(id: u64, x: f64, y: f64, yaw: f64) -> AgentState {
    AgentState {
        track_id: TrackId(id),
        position: Vec2::new(x, y),
        yaw,
        speed: 5.0,
        length: 4.5,
        width: 1.9,
        class: AgentClass::Car,
        p_car: 1.0,
    }
}

fn collisions(c: &mut Criterion) {
    let sc = sample_scenario();
    // A real frame: the 100 first agents of the busiest frame of the window.
    let frame = sc
        .all_frames()
        .iter()
        .max_by_key(|f| f.agents.len())
        .expect("frames");
    let real: Vec<AgentState> = frame.agents.iter().take(100).copied().collect();
    let ego = ego_box(&frame.ego);
    // Worst case: 100 agents all inside the prefilter radius, none touching (every one needs
    // the exact separating-axis test).
    let origin = OrientedBox::new(Vec2::zeros(), 0.0, 4.87, 1.85);
    let near: Vec<AgentState> = (0..4000u64)
        .map(|i| {
            let a = i as f64 * 0.618_034 * std::f64::consts::TAU;
            let r = 4.0 + (i % 7) as f64 * 0.15;
            car(i, r * a.cos(), r * a.sin(), (i % 13) as f64 * 0.5)
        })
        .filter(|a| {
            drfsearch_sim::geometry::may_touch(&origin, &a.bbox()) && !origin.intersects(&a.bbox())
        })
        .take(100)
        .collect();
    assert_eq!(
        near.len(),
        100,
        "worst-case set needs 100 near, non-touching agents"
    );
    let mut g = c.benchmark_group("collision");
    g.bench_function("ego_vs_100_real_agents", |b| {
        b.iter(|| black_box(detect_collision(&ego, black_box(&real), 0)))
    });
    g.bench_function("ego_vs_100_agents_all_near", |b| {
        b.iter(|| black_box(detect_collision(&origin, black_box(&near), 0)))
    });
    g.finish();
}

/// The exhaustive search with a log-replay ego, M = 8 (256 combinations x 40 steps), on one
/// thread and on all cores. Throughput elements are agent-steps (combinations x steps x M).
fn search(c: &mut Criterion) {
    use drfsearch_sim::search::{SearchConfig, SelectionConfig, exhaustive};
    let path = drfsearch_sim::testdata::require_lyft_sample();
    let scene = ZarrDataset::open(&path)
        .and_then(|d| d.load_scene(0))
        .expect("load the sample scene");
    let sc = Scenario::from_scene(
        &scene,
        &ScenarioConfig {
            start_frame: 100,
            steps: STEPS,
            ..Default::default()
        },
    )
    .expect("scenario window");
    let cfg = SearchConfig {
        selection: SelectionConfig {
            agents: 8,
            radius: 80.0,
            ..Default::default()
        },
        ..Default::default()
    };
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let mut g = c.benchmark_group("search_m8");
    g.throughput(Throughput::Elements((256 * STEPS * 8) as u64));
    g.sample_size(10);
    for threads in [1, cores] {
        g.bench_function(format!("exhaustive_{threads}_threads"), |b| {
            b.iter(|| {
                black_box(exhaustive(&sc, &ScriptedEgo::Replay, &cfg, threads).expect("search"))
            })
        });
    }
    let no_risk = SearchConfig {
        metrics: MetricsConfig {
            ego_risk: false,
            ..Default::default()
        },
        ..cfg.clone()
    };
    g.bench_function("exhaustive_1_thread_without_ego_risk", |b| {
        b.iter(|| black_box(exhaustive(&sc, &ScriptedEgo::Replay, &no_risk, 1).expect("search")))
    });
    g.finish();
}

criterion_group!(benches, rollouts, collisions, search);
criterion_main!(benches);
