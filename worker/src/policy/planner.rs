//! Frozen batched inference: [`IlPolicy`] plans a whole batch of rollout instances with one
//! forward pass. With one thread (the default) each caller's pass runs on one thread, so a
//! search that unrolls shards on several threads runs that many passes at once: the policy
//! holds no lock while it plans (each caller takes a feature buffer of its own) and its GEMMs
//! stay on that thread ([`crate::policy::folded`]): the caller's rayon pool thread, or a
//! one-thread pool kept for the calling thread ([`on_one_thread`], through which a worker runs
//! its shards). With more threads the pass runs on a rayon pool of its own of that size, for a
//! single caller with big batches. On the CPU the forward pass avoids candle's large
//! element-wise ops, which would fan out to candle's own global pool (sized by
//! `CANDLE_NUM_THREADS`, not by this setting).

use std::path::Path;
use std::sync::Mutex;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use drfsearch_sim::geometry::Pose2;
use drfsearch_sim::rollout::{EgoAction, EgoPolicy, PlanTiming, PolicyError, StepView};

use crate::policy::checkpoint::{self, Manifest};
use crate::policy::error::Error;
use crate::policy::features::{FeatureBatch, ModelInputs};
use crate::policy::folded::FoldedWeights;
use crate::policy::kernels::{self, Kernels};
use crate::policy::model::{HeadKind, Mode, ModelConfig, UrbanDriver};
use crate::policy::spline::{self, NUM_COEFFS};

thread_local! {
    /// The calling thread's own one-thread rayon pool ([`on_one_thread`]); `None` if it cannot
    /// be built (then the work runs on the caller's thread, its products on the global pool).
    static ONE_THREAD: Option<rayon::ThreadPool> = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .thread_name(|_| "il-search".to_string())
        .build()
        .ok();
}

/// Runs `f` so that the products of the one-thread policies it calls stay on one thread: on
/// the caller's rayon pool if it is on one (a search's threads), else on a one-thread rayon pool
/// kept for the calling thread, with the caller's kernels. candle's CPU matmul splits every
/// product over the current rayon pool, and off any pool that is rayon's global one, sized to
/// the machine and shared by every caller: a worker's shard, run on a blocking thread, would
/// send its products there, and two workers' searches would queue on it. Run a whole unroll
/// through this (a worker's shard, the in-process reference): one hand-off, and the unroll's
/// data stays in one core's caches; a forward pass called off any pool goes through it on its
/// own (a hand-off per pass, tens of them per scene). candle still asks gemm for its
/// multi-thread path, which on a one-thread pool runs its parts in turn; gemm's single-thread
/// path, which only `RAYON_NUM_THREADS=1` reaches through candle, was not reliably faster in
/// the measurements of docs/BENCHMARKS.md.
pub fn on_one_thread<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        return f();
    }
    ONE_THREAD.with(|pool| match pool {
        Some(pool) => install(pool, f),
        None => f(),
    })
}

/// `f` on `pool`, whose threads compute with the caller's kernels (see `kernels::with_kernels`).
fn install<R: Send>(pool: &rayon::ThreadPool, f: impl FnOnce() -> R + Send) -> R {
    match Kernels::current() {
        Ok(k) => pool.install(|| kernels::scoped(k, f)),
        Err(_) => pool.install(f),
    }
}

/// Turns one instance's network outputs into the next pose in its ego frame: the spline at
/// u = 0.1 (one step), or the first waypoint.
pub fn next_pose(head: HeadKind, out: &[f32]) -> Pose2 {
    match head {
        HeadKind::Spline => {
            let mut c = [0f64; NUM_COEFFS];
            for (c, &o) in c.iter_mut().zip(out) {
                *c = o as f64;
            }
            spline::eval(&c, 0.1)
        }
        HeadKind::Waypoints => Pose2::new(out[0] as f64, out[1] as f64, out[2] as f64),
    }
}

/// Runs `model` on `views` and writes one action per view. `batch` is scratch space; `folded`
/// (frozen weights of `model`) selects the folded inference path. Adds the time spent building
/// and packing the inputs and in the forward pass (to the outputs on the host) to `timing`.
pub(crate) fn plan_with(
    model: &UrbanDriver,
    folded: Option<&FoldedWeights>,
    device: &Device,
    batch: &mut FeatureBatch,
    views: &[StepView<'_>],
    actions: &mut [EgoAction],
    timing: &mut PlanTiming,
) -> Result<(), Error> {
    if views.is_empty() {
        return Ok(());
    }
    let began = Instant::now();
    let inputs = batch.pack_views(views, device)?;
    let packed = Instant::now();
    timing.features += packed - began;
    let out = match folded {
        Some(f) => model.forward_folded(&inputs, f)?,
        None => model.forward(&inputs, Mode::Infer)?,
    }
    .detach();
    let out: Vec<f32> = out.flatten_all()?.to_vec1()?;
    timing.forward += packed.elapsed();
    let k = model.config().head.outputs();
    for (i, a) in actions.iter_mut().enumerate() {
        *a = EgoAction::Relative(next_pose(model.config().head, &out[i * k..(i + 1) * k]));
    }
    Ok(())
}

/// Options for a frozen policy.
#[derive(Debug, Clone)]
pub struct InferenceOptions {
    /// CPU threads for the forward pass (1 = single-threaded). 0 = rayon's default.
    pub threads: usize,
    pub device: Device,
}

impl Default for InferenceOptions {
    fn default() -> Self {
        Self {
            threads: 1,
            device: Device::Cpu,
        }
    }
}

/// A frozen imitation-learning policy.
#[derive(Debug)]
pub struct IlPolicy {
    name: String,
    model: UrbanDriver,
    /// The model's weights folded for inference (they never change: the policy is frozen).
    folded: FoldedWeights,
    device: Device,
    /// A pool of its own for more than one thread; `None`: the caller's thread.
    pool: Option<rayon::ThreadPool>,
    /// Idle feature buffers: a caller takes one (or makes one) and puts it back, so callers
    /// on different threads never wait for each other.
    batches: Mutex<Vec<FeatureBatch>>,
    manifest: Option<Manifest>,
}

impl IlPolicy {
    /// Loads and verifies a checkpoint folder's manifest and weights (the optimizer state, if
    /// any, is not read).
    pub fn load(dir: &Path, opts: &InferenceOptions) -> Result<Self, Error> {
        let loaded = checkpoint::load_weights(dir, None, &opts.device)?;
        let cfg = loaded.manifest.model;
        let vb = VarBuilder::from_tensors(loaded.weights, DType::F32, &opts.device);
        let model = UrbanDriver::new(&cfg, vb).map_err(|e| Error::Weights {
            path: dir.join(checkpoint::WEIGHTS_FILE),
            reason: e.to_string(),
        })?;
        let mut p = Self::from_model(model, opts)?;
        p.name = format!("il-{}:{}", cfg.head.as_str(), loaded.manifest.version);
        p.manifest = Some(loaded.manifest);
        Ok(p)
    }

    /// Wraps a model built elsewhere.
    pub fn from_model(model: UrbanDriver, opts: &InferenceOptions) -> Result<Self, Error> {
        let pool = match opts.threads {
            1 => None,
            n => Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .thread_name(|i| format!("il-policy-{i}"))
                    .build()
                    .map_err(|e| Error::InvalidConfig {
                        field: "threads",
                        reason: e.to_string(),
                    })?,
            ),
        };
        let cfg: ModelConfig = *model.config();
        let folded = FoldedWeights::new(&model)?;
        Ok(Self {
            folded,
            name: format!("il-{}", cfg.head.as_str()),
            batches: Mutex::new(Vec::new()),
            model,
            device: opts.device.clone(),
            pool,
            manifest: None,
        })
    }

    pub fn model(&self) -> &UrbanDriver {
        &self.model
    }

    /// The forward pass on packed inputs (the folded path), on the caller's thread pool.
    pub fn forward(&self, inputs: &ModelInputs) -> Result<Tensor, Error> {
        self.model.forward_folded(inputs, &self.folded)
    }

    /// The verified manifest, for loaded checkpoints.
    pub fn manifest(&self) -> Option<&Manifest> {
        self.manifest.as_ref()
    }

    /// Raw network outputs for `views`, `(views.len(), outputs)` row-major.
    pub fn predict(&self, views: &[StepView<'_>]) -> Result<Vec<f32>, Error> {
        self.run(|batch| {
            let inputs = batch.pack_views(views, &self.device)?;
            let out = self.model.forward_folded(&inputs, &self.folded)?;
            Ok(out.flatten_all()?.to_vec1()?)
        })
    }

    /// Runs `f` with a feature buffer of its own, on the policy's pool if it has one.
    fn run<R: Send>(
        &self,
        f: impl FnOnce(&mut FeatureBatch) -> Result<R, Error> + Send,
    ) -> Result<R, Error> {
        let taken = self.batches.lock().unwrap_or_else(|e| e.into_inner()).pop();
        let mut batch = taken.unwrap_or_else(|| FeatureBatch::new(self.model.config().features));
        let out = match &self.pool {
            Some(pool) => install(pool, || f(&mut batch)),
            None => on_one_thread(|| f(&mut batch)),
        };
        self.batches
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(batch);
        out
    }
}

impl EgoPolicy for IlPolicy {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn plan(&self, views: &[StepView<'_>], actions: &mut [EgoAction]) -> Result<(), PolicyError> {
        self.plan_timed(views, actions, &mut PlanTiming::default())
    }

    fn plan_timed(
        &self,
        views: &[StepView<'_>],
        actions: &mut [EgoAction],
        timing: &mut PlanTiming,
    ) -> Result<(), PolicyError> {
        self.run(|batch| {
            plan_with(
                &self.model,
                Some(&self.folded),
                &self.device,
                batch,
                views,
                actions,
                timing,
            )
        })
        .map_err(|e| PolicyError {
            policy: self.name.clone(),
            cause: Box::new(e),
        })
    }
}

/// The constant-speed baseline: keeps the heading and the current speed (logged at step 0).
#[derive(Debug, Clone, Copy, Default)]
pub struct ConstantSpeed;

impl EgoPolicy for ConstantSpeed {
    fn name(&self) -> String {
        "constant-speed".to_string()
    }

    fn plan(&self, views: &[StepView<'_>], actions: &mut [EgoAction]) -> Result<(), PolicyError> {
        for (v, a) in views.iter().zip(actions.iter_mut()) {
            *a = EgoAction::Relative(Pose2::new(v.ego_speed() * drfsearch_sim::DT, 0.0, 0.0));
        }
        Ok(())
    }
}
