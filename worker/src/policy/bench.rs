//! Benchmarks of the policy on real inputs: planner calls per second (feature building +
//! packing + forward pass, one call = one instance planned) at several batch sizes, useful
//! GFLOP/s of the forward pass (FLOPs on valid points as [`ModelConfig::forward_flops`] counts
//! them) against a plain candle matmul of similar size measured in the same run, and training
//! iterations per second. Used by `cargo bench -p drfsearch-worker` and callable from the CLI.

use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use drfsearch_sim::rollout::{EgoAction, EgoPolicy, StepView};
use drfsearch_sim::scenario::Scenario;

use crate::policy::error::Error;
use crate::policy::features::FeatureBatch;
use crate::policy::model::{HeadKind, ModelConfig, Preset, UrbanDriver};
use crate::policy::planner::{IlPolicy, InferenceOptions};
use crate::policy::train::{TrainConfig, Trainer};
use crate::policy::{params, probe};

/// One inference measurement.
#[derive(Debug, Clone, PartialEq)]
pub struct InferenceResult {
    pub preset: Preset,
    pub head: HeadKind,
    pub batch: usize,
    pub threads: usize,
    /// Instances planned per second (features + forward).
    pub calls_per_s: f64,
    /// Milliseconds per forward pass alone (inputs already packed).
    pub forward_ms: f64,
    pub points: usize,
    pub elements: usize,
    /// Useful GFLOP/s of the forward pass alone.
    pub gflops: f64,
    /// GFLOP/s of a plain `(points, d) x (d, d)` candle matmul, same threads, same run.
    pub matmul_gflops: f64,
}

/// Runs `f` repeatedly for at least `min` (after one warm-up call); returns seconds per call.
fn time_it(min: Duration, mut f: impl FnMut() -> Result<(), Error>) -> Result<f64, Error> {
    f()?;
    let start = Instant::now();
    let mut n = 0u32;
    while start.elapsed() < min || n < 3 {
        f()?;
        n += 1;
    }
    Ok(start.elapsed().as_secs_f64() / n as f64)
}

/// GFLOP/s of an `(m, k) x (k, n)` f32 matmul on `threads` threads.
pub fn matmul_gflops(
    m: usize,
    k: usize,
    n: usize,
    threads: usize,
    min: Duration,
) -> Result<f64, Error> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::InvalidConfig {
            field: "threads",
            reason: e.to_string(),
        })?;
    let a = Tensor::ones((m, k), DType::F32, &Device::Cpu)?;
    let b = Tensor::ones((n, k), DType::F32, &Device::Cpu)?;
    let secs = pool.install(|| {
        time_it(min, || {
            let _ = a.matmul(&b.t()?)?;
            Ok(())
        })
    })?;
    Ok(2.0 * (m * k * n) as f64 / secs / 1e9)
}

/// Planner throughput of a randomly initialised `preset` at each batch size, on the views of
/// `windows` at step 0 (cycled to fill the largest batch).
pub fn bench_inference(
    windows: &[Scenario],
    preset: Preset,
    head: HeadKind,
    batches: &[usize],
    threads: usize,
    min: Duration,
) -> Result<Vec<InferenceResult>, Error> {
    let max = batches.iter().copied().max().unwrap_or(1);
    let scen: Vec<Scenario> = windows.iter().cycle().take(max).cloned().collect();
    let cfg = ModelConfig::preset(preset, head);
    let varmap = VarMap::new();
    let model = UrbanDriver::new(
        &cfg,
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
    )?;
    params::init_deterministic(&varmap, 0)?;
    let opts = InferenceOptions {
        threads,
        device: Device::Cpu,
    };
    let policy = IlPolicy::from_model(model, &opts)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::InvalidConfig {
            field: "threads",
            reason: e.to_string(),
        })?;
    probe::with_views(&scen, 0, |views: &[StepView<'_>]| {
        let mut out = Vec::new();
        for &b in batches {
            let vs = &views[..b];
            let mut actions = vec![EgoAction::Relative(Default::default()); b];
            let per_call = time_it(min, || {
                policy.plan(vs, &mut actions).map_err(|e| Error::NoData {
                    reason: e.to_string(),
                })
            })?;
            let mut fb = FeatureBatch::new(cfg.features);
            for v in vs {
                fb.push(v);
            }
            let inputs = fb.pack(&Device::Cpu)?;
            let fwd = pool.install(|| {
                time_it(min, || {
                    policy.forward(&inputs)?;
                    Ok(())
                })
            })?;
            let flops = cfg.forward_flops(inputs.num_points(), inputs.num_elements(), b);
            let mm = matmul_gflops(inputs.num_points(), cfg.d_model, cfg.d_model, threads, min)?;
            out.push(InferenceResult {
                preset,
                head,
                batch: b,
                threads,
                calls_per_s: b as f64 / per_call,
                forward_ms: fwd * 1e3,
                points: inputs.num_points(),
                elements: inputs.num_elements(),
                gflops: flops / fwd / 1e9,
                matmul_gflops: mm,
            });
        }
        Ok(out)
    })?
}

/// Training iterations per second of `model` with `cfg` on `windows`.
pub fn bench_training(
    windows: Vec<Scenario>,
    model: &ModelConfig,
    cfg: &TrainConfig,
    iterations: u64,
) -> Result<f64, Error> {
    let mut t = Trainer::new(model, cfg, windows, vec![], &Device::Cpu)?;
    t.step()?;
    let start = Instant::now();
    for _ in 0..iterations.max(1) {
        t.step()?;
    }
    Ok(iterations.max(1) as f64 / start.elapsed().as_secs_f64())
}
