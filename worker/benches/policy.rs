//! `cargo bench -p drfsearch-worker --bench policy`: planner throughput, useful GFLOP/s against a
//! plain matmul, and training iterations per second, on the real Lyft sample scene.
//! `DRFSEARCH_BENCH_THREADS` sets the thread count (default 1); `DRFSEARCH_BENCH_PRESETS`
//! (`urban-driver,small`) and `DRFSEARCH_BENCH_HEADS` (`spline,waypoints`) pick what to run,
//! `DRFSEARCH_BENCH_BATCHES` (`1,32,256`) the batch sizes (an empty list skips a part: empty
//! presets skip the inference measurement). `DRFSEARCH_BENCH_TRAIN` picks the training
//! measurements: `train` (a fresh run) and `fine-tune` (fine-tuning with 40 % of every batch
//! replayed demonstrations, with 40 % critical windows in DAgger mode, and the control with
//! neither, side by side), both by default, `0` for neither, and
//! `DRFSEARCH_BENCH_TRAIN_PRESETS` (`small,urban-driver`) the architectures they train.

use std::time::{Duration, Instant};

use drfsearch_sim::augment::{BehaviourSet, CriticalPick, CriticalWindow};
use drfsearch_sim::drf::BinaryPalette;
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::search::SelectionConfig;
use drfsearch_sim::zarr::ZarrDataset;
use drfsearch_worker::policy::bench::{bench_inference, bench_training};
use drfsearch_worker::policy::train::windows_from_scene;
use drfsearch_worker::policy::{
    AugmentationMode, AugmentedData, CriticalData, Device, HeadKind, ModelConfig, Preset,
    TrainConfig, Trainer, TrainingData,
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

/// Fine-tuning iterations per second from a seeded parent checkpoint in the three modes side by
/// side, interleaved so that drift in the machine's load hits all alike: the control (original
/// windows only), replayed demonstrations (40 % of every batch from augmented windows) and
/// DAgger (40 % of every batch critical windows of the sample driven by the policy, the DRF ego
/// queried every `DaggerConfig::default().query_every` steps). The demonstrations stand in for
/// `drfsearch augment`'s output: the sample's windows two frames later than the original ones
/// (an iteration's cost depends on the windows' traffic, not on where they come from).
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
    let mixed = |mode| TrainConfig {
        augmented_fraction: 0.4,
        augmentation_mode: mode,
        ..cfg.clone()
    };
    let demos = TrainingData {
        windows: original.clone(),
        augmented: Some(AugmentedData {
            windows: augmented,
            ..AugmentedData::default()
        }),
        critical: None,
    };
    let critical = TrainingData {
        windows: original.clone(),
        augmented: None,
        critical: Some(sample_critical_windows(scene)?),
    };
    let runs: Vec<(&str, TrainConfig, TrainingData)> = vec![
        ("control", cfg.clone(), original.into()),
        (
            "demonstrations",
            mixed(AugmentationMode::Demonstrations),
            demos,
        ),
        ("dagger", mixed(AugmentationMode::Dagger), critical),
    ];
    let mut trainers = Vec::new();
    for (name, c, data) in runs {
        let mut t = Trainer::fine_tune(&parent, &c, data, vec![], &Device::Cpu)?;
        t.step()?;
        trainers.push((name, c, t, Duration::ZERO, 0usize));
    }
    let (rounds, per_round) = (10, 2);
    for _ in 0..rounds {
        for (_, _, t, spent, states) in trainers.iter_mut() {
            let start = Instant::now();
            for _ in 0..per_round {
                *states += t.step()?.states;
            }
            *spent += start.elapsed();
        }
    }
    let n = (rounds * per_round) as f64;
    println!(
        "fine-tuning ({}, spline, batch {}, K {}, T {}) on {}, side by side:",
        preset_name(preset),
        cfg.batch_size,
        cfg.unroll_steps,
        cfg.horizon,
        cpu_model()
    );
    let control_its = n / trainers[0].3.as_secs_f64();
    for (name, c, _, spent, states) in &trainers {
        let its = n / spent.as_secs_f64();
        println!(
            "  {name:<15} {:>2} of {} windows augmented: {its:>5.2} iterations/s ({:+5.1} % vs \
             control), {:.0} states per iteration",
            c.augmented_per_batch(),
            c.batch_size,
            100.0 * (its / control_its - 1.0),
            *states as f64 / n
        );
    }
    Ok(())
}

/// Critical windows of the sample for the DAgger measurement: 40-step windows every 20 frames,
/// their 4 nearest DRF agents alternately aggressive and cautious, the DRF ego as expert.
fn sample_critical_windows(
    scene: &drfsearch_sim::scene::Scene,
) -> Result<CriticalData, Box<dyn std::error::Error>> {
    let selection = SelectionConfig {
        agents: 4,
        allow_fewer: true,
        ..SelectionConfig::default()
    };
    let mut windows = Vec::new();
    for start_frame in (10..190).step_by(20) {
        let pick = CriticalPick {
            scene: 0,
            start_frame,
            steps: 40,
            agents: Vec::new(),
            m: Some(4),
            combination: 0b0101,
        };
        let resolved = pick.resolve(scene, 3, 10, &selection)?;
        windows.push(CriticalWindow::from_pick(
            &pick,
            resolved,
            &BinaryPalette::default(),
        ));
    }
    Ok(CriticalData {
        windows,
        expert: BehaviourSet::builtin().get("drf-only")?,
        datasets: vec![],
    })
}

/// The CPU's model name, as `/proc/cpuinfo` gives it.
fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| "an unknown CPU".into())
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
