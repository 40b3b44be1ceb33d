//! `cargo bench -p drfsearch-worker --bench policy`: planner throughput, useful GFLOP/s against a
//! plain matmul, and training iterations per second, on the real Lyft sample scene.
//! `DRFSEARCH_BENCH_THREADS` sets the thread count (default 1); `DRFSEARCH_BENCH_PRESETS`
//! (`urban-driver,small`) and `DRFSEARCH_BENCH_HEADS` (`spline,waypoints`) pick what to run,
//! `DRFSEARCH_BENCH_BATCHES` (`1,32,256`) the batch sizes (an empty list skips a part: empty
//! presets skip the inference measurement). `DRFSEARCH_BENCH_TRAIN` picks the training
//! measurements: `train` (a fresh run) and `fine-tune` (fine-tuning with 40 % augmented windows
//! per batch against none, side by side), both by default, `0` for neither, and
//! `DRFSEARCH_BENCH_TRAIN_PRESETS` (`small,urban-driver`) the architectures they train.

use std::time::{Duration, Instant};

use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::zarr::ZarrDataset;
use drfsearch_worker::policy::bench::{bench_inference, bench_training};
use drfsearch_worker::policy::train::windows_from_scene;
use drfsearch_worker::policy::{
    AugmentedData, Device, HeadKind, ModelConfig, Preset, TrainConfig, Trainer, TrainingData,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = drfsearch_sim::testdata::require_lyft_sample();
    let scene = ZarrDataset::open(&path)?.load_scene(0)?;
    let threads: usize = std::env::var("DRFSEARCH_BENCH_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    let cfg = TrainConfig::default();
    let windows = windows_from_scene(&scene, &cfg, 1);
    let presets: Vec<Preset> = list("DRFSEARCH_BENCH_PRESETS", "urban-driver,small")?;
    if !presets.is_empty() {
        println!(
            "preset        head      batch threads  calls/s  feat ms   fwd ms points elems MFLOP/call GFLOP/s matmul GFLOP/s ratio"
        );
    }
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
    let train: Vec<String> = match std::env::var("DRFSEARCH_BENCH_TRAIN").as_deref() {
        Ok("0") => vec![],
        Ok("1") | Err(_) => vec!["train".into(), "fine-tune".into()],
        Ok(v) => list("DRFSEARCH_BENCH_TRAIN", v)?,
    };
    if let Some(t) = train
        .iter()
        .find(|t| !matches!(t.as_str(), "train" | "fine-tune"))
    {
        return Err(
            format!("DRFSEARCH_BENCH_TRAIN: `{t}` is neither `train` nor `fine-tune`").into(),
        );
    }
    let train_presets: Vec<Preset> = list("DRFSEARCH_BENCH_TRAIN_PRESETS", "small,urban-driver")?;
    for &preset in &train_presets {
        let model = ModelConfig::preset(preset, HeadKind::Spline);
        if train.iter().any(|t| t == "train") {
            let its = bench_training(windows_from_scene(&scene, &cfg, 5), &model, &cfg, 10)?;
            println!(
                "training ({}, spline, batch {}, K {}, T {}): {its:.2} iterations/s",
                preset_name(preset),
                cfg.batch_size,
                cfg.unroll_steps,
                cfg.horizon
            );
        }
        if train.iter().any(|t| t == "fine-tune") {
            bench_fine_tune(&scene, preset, &model, &cfg)?;
        }
    }
    Ok(())
}

fn preset_name(preset: Preset) -> &'static str {
    match preset {
        Preset::UrbanDriver => "urban-driver",
        Preset::Small => "small",
    }
}

/// Fine-tuning iterations per second from a seeded parent checkpoint with 40 % of every batch
/// drawn from augmented windows and with none, alternating the two so drift hits both alike.
/// The augmented pool stands in for `drfsearch augment`'s output: the sample's windows two
/// frames later than the original ones (the cost of an iteration depends on the windows'
/// traffic, not on where they come from).
fn bench_fine_tune(
    scene: &drfsearch_sim::scene::Scene,
    preset: Preset,
    model: &ModelConfig,
    cfg: &TrainConfig,
) -> Result<(), Box<dyn std::error::Error>> {
    let all = windows_from_scene(scene, cfg, 1);
    let original: Vec<Scenario> = all.iter().step_by(5).cloned().collect();
    let augmented: Vec<Scenario> = all.iter().skip(2).step_by(5).cloned().collect();
    let tmp = tempfile::tempdir()?;
    let parent = tmp.path().join("parent");
    Trainer::new(model, cfg, original.clone(), vec![], &Device::Cpu)?.save(&parent)?;
    let mixed_cfg = TrainConfig {
        augmented_fraction: 0.4,
        ..cfg.clone()
    };
    let mut plain = Trainer::fine_tune(&parent, cfg, original.clone(), vec![], &Device::Cpu)?;
    let mixed_data = TrainingData {
        windows: original,
        augmented: Some(AugmentedData {
            windows: augmented,
            ..AugmentedData::default()
        }),
    };
    let mut mixed = Trainer::fine_tune(&parent, &mixed_cfg, mixed_data, vec![], &Device::Cpu)?;
    plain.step()?;
    mixed.step()?;
    let (rounds, per_round) = (10, 2);
    let (mut t_plain, mut t_mixed) = (Duration::ZERO, Duration::ZERO);
    for _ in 0..rounds {
        for (t, spent) in [(&mut plain, &mut t_plain), (&mut mixed, &mut t_mixed)] {
            let start = Instant::now();
            for _ in 0..per_round {
                t.step()?;
            }
            *spent += start.elapsed();
        }
    }
    let n = (rounds * per_round) as f64;
    let (its_plain, its_mixed) = (n / t_plain.as_secs_f64(), n / t_mixed.as_secs_f64());
    println!(
        "fine-tuning ({}, spline, batch {}, K {}, T {}): augmented 0.0: {its_plain:.2} \
         iterations/s, augmented 0.4 ({} of {} windows): {its_mixed:.2} iterations/s ({:+.1} %)",
        preset_name(preset),
        cfg.batch_size,
        cfg.unroll_steps,
        cfg.horizon,
        mixed_cfg.augmented_per_batch(),
        cfg.batch_size,
        100.0 * (its_mixed / its_plain - 1.0)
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
    if v.trim().is_empty() {
        return Ok(vec![]);
    }
    v.split(',')
        .map(|s| s.trim().parse::<T>().map_err(|e| e.into()))
        .collect()
}
