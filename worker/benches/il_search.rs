//! `cargo bench -p drfsearch-worker --bench il_search`: the exhaustive search against an IL ego,
//! plain against exact state sharing, side by side in one run, with ratios.
//!
//! - the sample window of docs/BENCHMARKS.md (start frame 100, radius 80, M = 8, 40 steps: 256
//!   combinations, 10 240 combination steps) with 1 and 2 threads;
//! - 20 synthetic windows (10 seeded scenes, frames 5 and 40, M = 6, 40 steps), 1 thread.
//!
//! Every configuration runs `DRFSEARCH_BENCH_REPS` times (default 3), the configurations taking
//! turns, and the medians are printed: distinct worlds stepped against combination steps, wall
//! time, the time in forward passes (the search's own, as its profile measures them), wall /
//! forward, and speed-ups. Each pair's outcomes are compared bit for bit. The ego is
//! `DRFSEARCH_BENCH_CHECKPOINT` (a checkpoint folder) or else a seeded `urban-driver`
//! (`DRFSEARCH_BENCH_PRESET=small` for the small one). `DRFSEARCH_BENCH_SYNTHETIC=0` runs the
//! sample window only.

use std::time::Duration;

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use drfsearch_sim::rollout::{EgoPolicy, Sharing};
use drfsearch_sim::scenario::{Scenario, ScenarioConfig};
use drfsearch_sim::scene::Scene;
use drfsearch_sim::search::{SearchConfig, SearchProfile, SelectionConfig, exhaustive_profiled};
use drfsearch_sim::synth::{SynthConfig, generate_scene};
use drfsearch_sim::zarr::ZarrDataset;
use drfsearch_worker::policy::bench::matmul_gflops;
use drfsearch_worker::policy::features::FeatureBatch;
use drfsearch_worker::policy::{
    HeadKind, IlPolicy, InferenceOptions, ModelConfig, Preset, UrbanDriver, params, probe,
};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn main() -> Result<()> {
    let reps: usize = env_or("DRFSEARCH_BENCH_REPS", 3);
    let policy = load_policy(1)?;
    // The same weights with a forward pass of two threads (a pool of its own).
    let policy2 = load_policy(2)?;
    println!("ego {}; {}", policy.name(), cpu_model());
    let path = drfsearch_sim::testdata::require_lyft_sample();
    let sample = ZarrDataset::open(&path)?.load_scene(0)?;
    let window = Scenario::from_scene(&sample, &cfg_window(100))?;

    let m8 = |sharing, batch| config(8, 80.0, batch, sharing);
    let runs: Vec<(&str, Vec<Scenario>, SearchConfig, usize)> = vec![
        (
            "sample M=8, plain, 1 thread",
            vec![window.clone()],
            m8(Sharing::Off, 64),
            1,
        ),
        (
            "sample M=8, shared, 1 thread",
            vec![window.clone()],
            m8(Sharing::Exact, 256),
            1,
        ),
        (
            "sample M=8, plain, 2 threads",
            vec![window.clone()],
            m8(Sharing::Off, 64),
            2,
        ),
        (
            "sample M=8, shared, 2 threads",
            vec![window.clone()],
            m8(Sharing::Exact, 256),
            2,
        ),
        (
            "sample M=8, shared, 2 GEMM threads",
            vec![window.clone()],
            m8(Sharing::Exact, 256),
            1,
        ),
        (
            "20 synthetic M=6, plain, 1 thread",
            synthetic()?,
            config(6, 60.0, 64, Sharing::Off),
            1,
        ),
        (
            "20 synthetic M=6, shared, 1 thread",
            synthetic()?,
            config(6, 60.0, 256, Sharing::Exact),
            1,
        ),
    ];
    // DRFSEARCH_BENCH_SYNTHETIC=0 leaves the synthetic windows out (a shorter run).
    let runs: Vec<_> = if env_or("DRFSEARCH_BENCH_SYNTHETIC", 1) == 0 {
        runs.into_iter().take(5).collect()
    } else {
        runs
    };
    let mut samples: Vec<Vec<(SearchProfile, String)>> = vec![Vec::new(); runs.len()];
    for _ in 0..reps {
        for (k, (name, windows, cfg, threads)) in runs.iter().enumerate() {
            let ego = if name.contains("GEMM threads") {
                &policy2
            } else {
                &policy
            };
            let mut total = SearchProfile::default();
            let mut outcomes = String::new();
            for sc in windows {
                let (o, p) = exhaustive_profiled(sc, ego, cfg, *threads)?;
                total.add(&p);
                total.wall_s += p.wall_s;
                outcomes.push_str(&format!("{o:?}"));
            }
            samples[k].push((total, outcomes));
        }
    }
    println!(
        "{:<36} {:>9} {:>9} {:>8} {:>8} {:>8} {:>7} {:>8}",
        "search", "worlds", "of", "wall s", "fwd s", "fwd/call", "wall/fwd", "traffic"
    );
    let mut medians = Vec::new();
    for ((name, ..), s) in runs.iter().zip(&samples) {
        let mut walls: Vec<(f64, usize)> = s.iter().map(|(p, _)| p.wall_s).zip(0..).collect();
        walls.sort_by(|a, b| a.0.total_cmp(&b.0));
        let p = &s[walls[walls.len() / 2].1].0;
        let u = &p.unroll;
        println!(
            "{:<36} {:>9} {:>9} {:>8.3} {:>8.3} {:>7.0}us {:>8.2} {:>8.3}",
            name,
            u.worlds_stepped,
            u.instance_steps,
            p.wall_s,
            u.forward_s,
            1e6 * u.forward_s / u.worlds_stepped.max(1) as f64,
            p.wall_s / u.forward_s.max(1e-9),
            u.traffic_s,
        );
        medians.push(*p);
    }
    for (a, b) in [(0, 1), (2, 3), (1, 4), (5, 6)]
        .into_iter()
        .filter(|&(_, b)| b < runs.len())
    {
        assert_eq!(
            samples[a][0].1, samples[b][0].1,
            "{} vs {}: results differ",
            runs[a].0, runs[b].0
        );
        println!(
            "{} -> {}: {:.1}x fewer worlds, {:.2}x faster",
            runs[a].0,
            runs[b].0,
            medians[a].unroll.worlds_stepped as f64
                / medians[b].unroll.worlds_stepped.max(1) as f64,
            medians[a].wall_s / medians[b].wall_s
        );
    }
    for (a, b) in [(0, 2), (1, 3), (1, 4)] {
        println!(
            "{} -> 2 threads: {:.2}x",
            runs[a].0,
            medians[a].wall_s / medians[b].wall_s
        );
    }
    // How far the shared search is from the matmul rate: its forward passes' FLOPs at the rate
    // of a plain (rows, d) x (d, d) product on this core.
    let cfg = policy.model().config();
    let gflops = matmul_gflops(
        1024,
        cfg.d_model,
        cfg.d_model,
        1,
        Duration::from_millis(500),
    )?;
    // FLOPs of one call on this window's inputs (its log replay at step 0).
    let (points, elements) = probe::with_views(std::slice::from_ref(&window), 0, |views| {
        let mut fb = FeatureBatch::new(cfg.features);
        fb.push(&views[0]);
        fb.pack(&Device::Cpu)
            .map(|i| (i.num_points(), i.num_elements()))
    })??;
    let flops = cfg.forward_flops(points, elements, 1) * medians[1].unroll.worlds_stepped as f64;
    println!(
        "shared, 1 thread: {:.2} GFLOP in forward passes ({} calls); at the {:.0} GFLOP/s of a \
         plain matmul that is {:.3} s against {:.3} s measured ({:.1}x)",
        flops / 1e9,
        medians[1].unroll.worlds_stepped,
        gflops,
        flops / (gflops * 1e9),
        medians[1].unroll.forward_s,
        medians[1].unroll.forward_s / (flops / (gflops * 1e9))
    );
    Ok(())
}

fn cfg_window(start_frame: usize) -> ScenarioConfig {
    ScenarioConfig {
        start_frame,
        steps: 40,
        ..ScenarioConfig::default()
    }
}

fn config(agents: usize, radius: f64, batch: usize, sharing: Sharing) -> SearchConfig {
    SearchConfig {
        selection: SelectionConfig {
            agents,
            radius,
            allow_fewer: true,
            ..SelectionConfig::default()
        },
        batch,
        sharing,
        ..SearchConfig::default()
    }
}

fn synthetic() -> Result<Vec<Scenario>> {
    let synth = SynthConfig {
        num_scenes: 10,
        seed: 1,
        frames_per_scene: 100,
        ..SynthConfig::default()
    };
    let mut out = Vec::new();
    for index in 0..10 {
        let c = generate_scene(&synth, index)?;
        let scene = Scene::from_records(index, &c.scenes[0], &c.frames, &c.agents, 0)?;
        for start in [5, 40] {
            out.push(Scenario::from_scene(&scene, &cfg_window(start))?);
        }
    }
    Ok(out)
}

fn load_policy(threads: usize) -> Result<IlPolicy> {
    let opts = InferenceOptions {
        threads,
        ..InferenceOptions::default()
    };
    if let Ok(dir) = std::env::var("DRFSEARCH_BENCH_CHECKPOINT") {
        return Ok(IlPolicy::load(std::path::Path::new(&dir), &opts)?);
    }
    let preset = match std::env::var("DRFSEARCH_BENCH_PRESET").as_deref() {
        Ok("small") => Preset::Small,
        _ => Preset::UrbanDriver,
    };
    let cfg = ModelConfig::preset(preset, HeadKind::Spline);
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = UrbanDriver::new(&cfg, vb)?;
    params::init_deterministic(&varmap, 7)?;
    Ok(IlPolicy::from_model(model, &opts)?)
}

fn env_or<T: std::str::FromStr>(var: &str, default: T) -> T {
    std::env::var(var)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".to_string())
}
