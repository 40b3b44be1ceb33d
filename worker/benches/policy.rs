//! `cargo bench -p drfsearch-worker --bench policy`: planner throughput, useful GFLOP/s against a
//! plain matmul, and training iterations per second, on the real Lyft sample scene.
//! `DRFSEARCH_BENCH_THREADS` sets the thread count (default 1).

use std::time::Duration;

use drfsearch_sim::zarr::ZarrDataset;
use drfsearch_worker::policy::bench::{bench_inference, bench_training};
use drfsearch_worker::policy::train::windows_from_scene;
use drfsearch_worker::policy::{HeadKind, ModelConfig, Preset, TrainConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = drfsearch_sim::testdata::require_lyft_sample();
    let scene = ZarrDataset::open(&path)?.load_scene(0)?;
    let threads: usize = std::env::var("DRFSEARCH_BENCH_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    let cfg = TrainConfig::default();
    let windows = windows_from_scene(&scene, &cfg, 1);
    println!(
        "preset        head     batch threads  calls/s  fwd ms  points elems  GFLOP/s matmul GFLOP/s  ratio"
    );
    for preset in [Preset::UrbanDriver, Preset::Small] {
        for head in [HeadKind::Spline, HeadKind::Waypoints] {
            let rs = bench_inference(
                &windows,
                preset,
                head,
                &[1, 32, 256],
                threads,
                Duration::from_millis(700),
            )?;
            for r in &rs {
                println!(
                    "{:<13} {:<9} {:>4} {:>7} {:>8.0} {:>7.2} {:>7} {:>5} {:>8.1} {:>14.1} {:>6.0}%",
                    format!("{:?}", r.preset),
                    r.head.as_str(),
                    r.batch,
                    r.threads,
                    r.calls_per_s,
                    r.forward_ms,
                    r.points,
                    r.elements,
                    r.gflops,
                    r.matmul_gflops,
                    100.0 * r.gflops / r.matmul_gflops
                );
            }
            let speedup = rs[2].calls_per_s / rs[0].calls_per_s;
            println!("  batch 256 vs batch 1 per-call throughput: {speedup:.1}x");
        }
    }
    let its = bench_training(
        windows_from_scene(&scene, &cfg, 5),
        &ModelConfig::preset(Preset::Small, HeadKind::Spline),
        &cfg,
        10,
    )?;
    println!(
        "training (small, spline, batch {}, K {}, T {}): {its:.2} iterations/s",
        cfg.batch_size, cfg.unroll_steps, cfg.horizon
    );
    Ok(())
}
