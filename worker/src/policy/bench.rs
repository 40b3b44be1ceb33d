//! Benchmarks of the policy on real inputs: planner calls per second (feature building +
//! packing + forward pass, one call = one instance planned) at several batch sizes, useful
//! GFLOP/s of the forward pass (FLOPs on valid points as [`ModelConfig::forward_flops`] counts
//! them) against a plain candle matmul of similar size timed alternately with it, and training
//! iterations per second. Used by `cargo bench -p drfsearch-worker` and callable from the CLI.
//!
//! Times are medians over repetitions: the machines this runs on are shared, and other jobs
//! slow single repetitions down by up to 2x.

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
    /// Instances planned per second (features + forward), from the median batch time.
    pub calls_per_s: f64,
    /// Milliseconds per batch to build and pack the features alone.
    pub features_ms: f64,
    /// Milliseconds per forward pass alone (inputs already packed), median.
    pub forward_ms: f64,
    pub points: usize,
    pub elements: usize,
    /// FLOPs of the forward pass per instance ([`ModelConfig::forward_flops`]).
    pub flops_per_call: f64,
    /// Useful GFLOP/s of the forward pass alone.
    pub gflops: f64,
    /// GFLOP/s of a plain `(points, d) x (d, d)` candle matmul, same threads, timed alternately
    /// with the forward pass.
    pub matmul_gflops: f64,
}

/// Per-call durations of one function.
struct Samples(Vec<f64>);

impl Samples {
    fn push(&mut self, f: &mut dyn FnMut() -> Result<(), Error>) -> Result<(), Error> {
        let start = Instant::now();
        f()?;
        self.0.push(start.elapsed().as_secs_f64());
        Ok(())
    }

    /// The median: other jobs on a shared machine slow some repetitions down by a lot, and
    /// the median is what the code does when it gets the core.
    fn median(mut self) -> f64 {
        self.0.sort_by(f64::total_cmp);
        self.0.get(self.0.len() / 2).copied().unwrap_or(f64::NAN)
    }
}

/// Median seconds per call of `f` (after one warm-up call), over at least `min` and 5 calls.
fn time_it(min: Duration, mut f: impl FnMut() -> Result<(), Error>) -> Result<f64, Error> {
    f()?;
    let mut s = Samples(Vec::new());
    let start = Instant::now();
    while start.elapsed() < min || s.0.len() < 5 {
        s.push(&mut f)?;
    }
    Ok(s.median())
}

/// Median seconds per call of each of `fs`, run in turn (so all see the same machine load) for
/// at least `min` per function in all and 5 rounds.
fn time_alternating(
    min: Duration,
    fs: &mut [&mut dyn FnMut() -> Result<(), Error>],
) -> Result<Vec<f64>, Error> {
    let mut samples: Vec<Samples> = Vec::with_capacity(fs.len());
    for f in fs.iter_mut() {
        f()?;
        samples.push(Samples(Vec::new()));
    }
    let start = Instant::now();
    let mut rounds = 0;
    while start.elapsed() < min * fs.len() as u32 || rounds < 5 {
        for (f, s) in fs.iter_mut().zip(&mut samples) {
            s.push(f)?;
        }
        rounds += 1;
    }
    Ok(samples.into_iter().map(Samples::median).collect())
}

fn pool(threads: usize) -> Result<rayon::ThreadPool, Error> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::InvalidConfig {
            field: "threads",
            reason: e.to_string(),
        })
}

/// GFLOP/s of an `(m, k) x (k, n)` f32 matmul on `threads` threads.
pub fn matmul_gflops(
    m: usize,
    k: usize,
    n: usize,
    threads: usize,
    min: Duration,
) -> Result<f64, Error> {
    let (a, b) = matmul_operands(m, k, n)?;
    let secs = pool(threads)?.install(|| time_it(min, || matmul_once(&a, &b)))?;
    Ok(2.0 * (m * k * n) as f64 / secs / 1e9)
}

fn matmul_operands(m: usize, k: usize, n: usize) -> Result<(Tensor, Tensor), Error> {
    Ok((
        Tensor::ones((m, k), DType::F32, &Device::Cpu)?,
        Tensor::ones((n, k), DType::F32, &Device::Cpu)?,
    ))
}

fn matmul_once(a: &Tensor, b: &Tensor) -> Result<(), Error> {
    let _ = a.matmul(&b.t()?)?;
    Ok(())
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
    let pool = pool(threads)?;
    probe::with_views(&scen, 0, |views: &[StepView<'_>]| {
        let mut out = Vec::new();
        for &b in batches {
            let vs = &views[..b];
            let mut actions = vec![EgoAction::Relative(Default::default()); b];
            let mut fb = FeatureBatch::new(cfg.features);
            for v in vs {
                fb.push(v);
            }
            let inputs = fb.pack(&Device::Cpu)?;
            let (n, d) = (inputs.num_points(), cfg.d_model);
            let (a, w) = matmul_operands(n, d, d)?;
            let mut plan = || {
                policy.plan(vs, &mut actions).map_err(|e| Error::NoData {
                    reason: e.to_string(),
                })
            };
            let mut features = || {
                fb.clear();
                for v in vs {
                    fb.push(v);
                }
                fb.pack(&Device::Cpu)?;
                Ok(())
            };
            let mut forward = || {
                policy.forward(&inputs)?;
                Ok(())
            };
            let mut matmul = || matmul_once(&a, &w);
            let t = pool.install(|| {
                time_alternating(
                    min,
                    &mut [&mut plan, &mut features, &mut forward, &mut matmul],
                )
            })?;
            let &[per_call, features, fwd, mm] = &t[..] else {
                return Err(Error::NoData {
                    reason: format!("{} timings for 4 functions", t.len()),
                });
            };
            let flops = cfg.forward_flops(n, inputs.num_elements(), b);
            out.push(InferenceResult {
                preset,
                head,
                batch: b,
                threads,
                calls_per_s: b as f64 / per_call,
                features_ms: features * 1e3,
                forward_ms: fwd * 1e3,
                points: n,
                elements: inputs.num_elements(),
                flops_per_call: flops / b as f64,
                gflops: flops / fwd / 1e9,
                matmul_gflops: 2.0 * (n * d * d) as f64 / mm / 1e9,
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
