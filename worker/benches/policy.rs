//! `cargo bench -p drfsearch-worker --bench policy`: planner throughput, useful GFLOP/s against a
//! plain matmul, and training iterations per second, on the real Lyft sample scene.
//! `DRFSEARCH_BENCH_THREADS` sets the thread count (default 1); `DRFSEARCH_BENCH_PRESETS`
//! (`urban-driver,small`) and `DRFSEARCH_BENCH_HEADS` (`spline,waypoints`) pick what to run,
//! `DRFSEARCH_BENCH_BATCHES` (`1,32,256`) the batch sizes, and `DRFSEARCH_BENCH_TRAIN=0` skips
//! the training measurement.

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
        "preset        head      batch threads  calls/s  feat ms   fwd ms points elems MFLOP/call GFLOP/s matmul GFLOP/s ratio"
    );
    let presets: Vec<Preset> = list("DRFSEARCH_BENCH_PRESETS", "urban-driver,small")?;
    let heads: Vec<HeadKind> = list("DRFSEARCH_BENCH_HEADS", "spline,waypoints")?;
    let batches: Vec<usize> = list("DRFSEARCH_BENCH_BATCHES", "1,32,256")?;
    for &preset in &presets {
        for &head in &heads {
            let rs = bench_inference(
                &windows,
                preset,
                head,
                &batches,
                threads,
                Duration::from_millis(1000),
            )?;
            for r in &rs {
                println!(
                    "{:<13} {:<9} {:>5} {:>7} {:>8.0} {:>8.2} {:>8.2} {:>6} {:>5} {:>10.1} {:>7.1} {:>14.1} {:>4.0}%",
                    format!("{:?}", r.preset),
                    r.head.as_str(),
                    r.batch,
                    r.threads,
                    r.calls_per_s,
                    r.features_ms,
                    r.forward_ms,
                    r.points,
                    r.elements,
                    r.flops_per_call / 1e6,
                    r.gflops,
                    r.matmul_gflops,
                    100.0 * r.gflops / r.matmul_gflops
                );
            }
            if let (Some(first), Some(last)) = (rs.first(), rs.last())
                && rs.len() > 1
            {
                println!(
                    "  batch {} vs batch {} per-call throughput: {:.1}x (forward {:.1} vs {:.1} GFLOP/s)",
                    last.batch,
                    first.batch,
                    last.calls_per_s / first.calls_per_s,
                    last.gflops,
                    first.gflops
                );
            }
        }
    }
    if std::env::var("DRFSEARCH_BENCH_TRAIN").is_ok_and(|v| v == "0") {
        return Ok(());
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

/// The comma-separated values of environment variable `var`, or of `default` when unset.
fn list<T>(var: &str, default: &str) -> Result<Vec<T>, Box<dyn std::error::Error>>
where
    T: std::str::FromStr,
    T::Err: std::error::Error + 'static,
{
    let v = std::env::var(var).unwrap_or_else(|_| default.to_string());
    v.split(',')
        .map(|s| s.trim().parse::<T>().map_err(|e| e.into()))
        .collect()
}
