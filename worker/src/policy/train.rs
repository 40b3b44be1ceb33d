//! Closed-loop training with offline expert queries (POLICY.md).
//!
//! One iteration: sample `batch_size` scenario windows, unroll the current policy over
//! `horizon + 1` steps without gradient (log-replay traffic), recording the policy's inputs at
//! every step `t` in `unroll_steps..=horizon` together with the expert's target there: the
//! logged future poses at `t + 1, t + 5, t + 10` (spline coefficients) or `t + 1 ..= t + 10`
//! (waypoints), expressed in the ego's *drifted* frame at `t`. Then one differentiable forward
//! pass over all recorded states minimises `sum_t gamma^(t - K) L1(pred_t, target_t)`
//! (normalised by the weights' sum and the output size) with AdamW.
//!
//! Determinism: the windows of iteration `i` come from a ChaCha8 stream `(seed, stream i)`, the
//! weights from a seeded initialisation, and the optimizer is our own AdamW (same update as
//! candle's) whose moments are saved with checkpoints, so a resumed run continues bit-exactly.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Mutex;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use drfsearch_sim::rollout::{self, EgoAction, EgoPolicy, Instance, PolicyError, StepView};
use drfsearch_sim::scenario::{Scenario, ScenarioConfig};
use drfsearch_sim::scene::Scene;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::policy::checkpoint::{self, DatasetFingerprint, Manifest, SaveInfo};
use crate::policy::error::Error;
use crate::policy::features::FeatureBatch;
use crate::policy::model::{HeadKind, Mode, ModelConfig, UrbanDriver, WAYPOINT_STEPS};
use crate::policy::params;
use crate::policy::planner::plan_with;
use crate::policy::spline::{self, CONTROL_STEPS};

/// Logged frames kept before a training window (the policy looks 3 frames back).
pub const WINDOW_HISTORY: usize = 3;
/// Logged frames needed after the last trained state (targets reach 1 s ahead).
pub const WINDOW_FUTURE: usize = 10;

/// The training run's settings (stored in checkpoints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// K: steps unrolled before the loss starts.
    pub unroll_steps: usize,
    /// T: the last step whose state enters the loss.
    pub horizon: usize,
    /// Discount of the loss per step after K.
    pub gamma: f64,
    pub batch_size: usize,
    /// Learning rate at the first iteration.
    pub lr: f64,
    /// Learning rate at the last iteration (linear decay from `lr`; equal = constant).
    pub lr_min: f64,
    pub weight_decay: f64,
    pub seed: u64,
    pub iterations: u64,
    /// Save a checkpoint every this many iterations (0 = only at the end).
    pub checkpoint_every: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            unroll_steps: 12,
            horizon: 20,
            gamma: 0.8,
            batch_size: 6,
            lr: 1e-4,
            lr_min: 1e-5,
            weight_decay: 0.01,
            seed: 0,
            iterations: 1000,
            checkpoint_every: 500,
        }
    }
}

impl TrainConfig {
    pub fn validate(&self) -> Result<(), Error> {
        let bad = |field: &'static str, reason: &str| Error::InvalidConfig {
            field,
            reason: reason.to_string(),
        };
        if self.horizon < self.unroll_steps {
            return Err(bad("horizon", "must be at least unroll_steps"));
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(bad("gamma", "must be in (0, 1]"));
        }
        if self.batch_size == 0 {
            return Err(bad("batch_size", "must be at least 1"));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(bad("lr", "must be positive and finite"));
        }
        if !(self.lr_min.is_finite() && self.lr_min >= 0.0 && self.lr_min <= self.lr) {
            return Err(bad("lr_min", "must be in [0, lr]"));
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return Err(bad("weight_decay", "must be non-negative and finite"));
        }
        Ok(())
    }

    /// The learning rate of iteration `i` (0-based).
    pub fn lr_at(&self, i: u64) -> f64 {
        let f = if self.iterations > 1 {
            (i as f64 / (self.iterations - 1) as f64).min(1.0)
        } else {
            0.0
        };
        self.lr + (self.lr_min - self.lr) * f
    }

    /// Simulated steps per window: states `0..=horizon` are visited.
    pub fn window_steps(&self) -> usize {
        self.horizon + 1
    }
}

/// Every training window of `scene` for `cfg`, starting every `stride` frames, with enough
/// history and future for features and targets.
pub fn windows_from_scene(scene: &Scene, cfg: &TrainConfig, stride: usize) -> Vec<Scenario> {
    let steps = cfg.window_steps();
    let n = scene.frames.len();
    let mut out = Vec::new();
    let mut start = WINDOW_HISTORY;
    while start + steps + WINDOW_FUTURE < n {
        let sc = ScenarioConfig {
            start_frame: start,
            steps,
            history: WINDOW_HISTORY,
            future: WINDOW_FUTURE,
        };
        if let Ok(s) = Scenario::from_scene(scene, &sc) {
            out.push(s);
        }
        start += stride.max(1);
    }
    out
}

/// The expert's target for the state `view` (in its drifted ego frame), appended to `out`.
pub fn expert_target(head: HeadKind, view: &StepView<'_>, out: &mut Vec<f32>) {
    let here = view.ego_pose();
    let at = |k: usize| here.relative(&view.scenario.logged_ego((view.step + k) as isize));
    match head {
        HeadKind::Spline => {
            let c = spline::poses_to_coeffs(&CONTROL_STEPS.map(at));
            out.extend(c.iter().map(|&v| v as f32));
        }
        HeadKind::Waypoints => {
            for k in 1..=WAYPOINT_STEPS {
                let p = at(k);
                out.extend([p.x as f32, p.y as f32, p.yaw as f32]);
            }
        }
    }
}

/// AdamW with inspectable state (candle's keeps its moments private), same update rule.
#[derive(Debug)]
pub struct AdamW {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    step_t: u64,
    vars: Vec<(String, Var, Var, Var)>,
}

impl AdamW {
    pub fn new(vars: Vec<(String, Var)>, lr: f64, weight_decay: f64) -> Result<Self, Error> {
        let vars = vars
            .into_iter()
            .map(|(n, v)| {
                let m = Var::zeros(v.shape(), v.dtype(), v.device())?;
                let s = Var::zeros(v.shape(), v.dtype(), v.device())?;
                Ok((n, v, m, s))
            })
            .collect::<Result<Vec<_>, Error>>()?;
        Ok(Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
            step_t: 0,
            vars,
        })
    }

    pub fn step(&mut self, grads: &candle_core::backprop::GradStore) -> Result<(), Error> {
        self.step_t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let scale_m = 1.0 / (1.0 - b1.powi(self.step_t as i32));
        let scale_v = 1.0 / (1.0 - b2.powi(self.step_t as i32));
        for (_, theta, m, v) in &self.vars {
            let Some(g) = grads.get(theta) else { continue };
            let next_m = ((m.as_tensor() * b1)? + (g * (1.0 - b1))?)?;
            let next_v = ((v.as_tensor() * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let m_hat = (&next_m * scale_m)?;
            let v_hat = (&next_v * scale_v)?;
            let decayed = (theta.as_tensor() * (1.0 - self.lr * self.weight_decay))?;
            let adjusted = (m_hat / (v_hat.sqrt()? + self.eps)?)?;
            let next = (decayed - (adjusted * self.lr)?)?;
            m.set(&next_m)?;
            v.set(&next_v)?;
            theta.set(&next)?;
        }
        Ok(())
    }

    /// Moments as `m.<name>` / `v.<name>` tensors, plus the step count as `step` (f64 bits).
    pub fn state(&self) -> Result<BTreeMap<String, Tensor>, Error> {
        let mut out = BTreeMap::new();
        for (n, _, m, v) in &self.vars {
            out.insert(format!("m.{n}"), m.as_tensor().detach());
            out.insert(format!("v.{n}"), v.as_tensor().detach());
        }
        out.insert(
            "step".to_string(),
            Tensor::new(&[self.step_t as f64], &Device::Cpu)?,
        );
        Ok(out)
    }

    pub fn load_state(
        &mut self,
        state: &std::collections::HashMap<String, Tensor>,
    ) -> Result<(), Error> {
        let missing = |n: &str| Error::Weights {
            path: checkpoint::OPTIMIZER_FILE.into(),
            reason: format!("missing tensor `{n}`"),
        };
        for (n, _, m, v) in &self.vars {
            let mk = format!("m.{n}");
            let vk = format!("v.{n}");
            m.set(state.get(&mk).ok_or_else(|| missing(&mk))?)?;
            v.set(state.get(&vk).ok_or_else(|| missing(&vk))?)?;
        }
        let step = state.get("step").ok_or_else(|| missing("step"))?;
        self.step_t = step.to_vec1::<f64>()?.first().copied().unwrap_or(0.0) as u64;
        Ok(())
    }
}

/// The unroll-time policy: plans with the current weights and records the training states.
struct Recorder<'a> {
    model: &'a UrbanDriver,
    device: &'a Device,
    from_step: usize,
    gamma: f64,
    scratch: Mutex<FeatureBatch>,
    record: Mutex<Recorded>,
}

struct Recorded {
    batch: FeatureBatch,
    targets: Vec<f32>,
    weights: Vec<f32>,
}

impl EgoPolicy for Recorder<'_> {
    fn name(&self) -> String {
        "trainer".to_string()
    }

    fn plan(&self, views: &[StepView<'_>], actions: &mut [EgoAction]) -> Result<(), PolicyError> {
        let mut scratch = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        plan_with(self.model, None, self.device, &mut scratch, views, actions).map_err(|e| {
            PolicyError {
                policy: self.name(),
                source: Box::new(e),
            }
        })?;
        let head = self.model.config().head;
        let mut rec = self.record.lock().unwrap_or_else(|e| e.into_inner());
        for v in views.iter().filter(|v| v.step >= self.from_step) {
            rec.batch.push(v);
            expert_target(head, v, &mut rec.targets);
            rec.weights
                .push(self.gamma.powi((v.step - self.from_step) as i32) as f32);
        }
        Ok(())
    }
}

/// Statistics of one iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    pub iteration: u64,
    /// The weighted L1 loss before the update.
    pub loss: f64,
    /// States in the loss.
    pub states: usize,
}

/// A training run in progress.
pub struct Trainer {
    model_cfg: ModelConfig,
    cfg: TrainConfig,
    device: Device,
    varmap: VarMap,
    model: UrbanDriver,
    opt: AdamW,
    iteration: u64,
    windows: Vec<Scenario>,
    datasets: Vec<DatasetFingerprint>,
    parent: Option<String>,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("model", &self.model_cfg)
            .field("config", &self.cfg)
            .field("iteration", &self.iteration)
            .field("windows", &self.windows.len())
            .field("parent", &self.parent)
            .finish()
    }
}

impl Trainer {
    /// A fresh run with weights initialised from `cfg.seed`.
    pub fn new(
        model_cfg: &ModelConfig,
        cfg: &TrainConfig,
        windows: Vec<Scenario>,
        datasets: Vec<DatasetFingerprint>,
        device: &Device,
    ) -> Result<Self, Error> {
        model_cfg.validate()?;
        cfg.validate()?;
        if windows.is_empty() {
            return Err(Error::NoData {
                reason: "no scenario window is long enough".to_string(),
            });
        }
        if let Some(w) = windows.iter().find(|w| w.steps < cfg.window_steps()) {
            return Err(Error::NoData {
                reason: format!(
                    "window of scene {} at frame {} has {} steps, training needs {}",
                    w.scene_index,
                    w.start_frame,
                    w.steps,
                    cfg.window_steps()
                ),
            });
        }
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let model = UrbanDriver::new(model_cfg, vb)?;
        params::init_deterministic(&varmap, cfg.seed)?;
        let opt = AdamW::new(params::sorted_vars(&varmap), cfg.lr, cfg.weight_decay)?;
        Ok(Self {
            model_cfg: *model_cfg,
            cfg: cfg.clone(),
            device: device.clone(),
            varmap,
            model,
            opt,
            iteration: 0,
            windows,
            datasets,
            parent: None,
        })
    }

    /// Continues the run saved in `dir` (weights, optimizer moments and iteration count);
    /// `cfg` may change the number of iterations and checkpoint period, nothing else.
    pub fn resume(
        dir: &Path,
        cfg: Option<&TrainConfig>,
        windows: Vec<Scenario>,
        datasets: Vec<DatasetFingerprint>,
        device: &Device,
    ) -> Result<Self, Error> {
        let loaded = checkpoint::load(dir, None, device)?;
        let m = &loaded.manifest;
        let mismatch = |reason: String| Error::Mismatch {
            path: dir.join(checkpoint::MANIFEST_FILE),
            reason,
        };
        let saved = m
            .training
            .clone()
            .ok_or_else(|| mismatch("the checkpoint has no training configuration".into()))?;
        let mut run = saved.clone();
        if let Some(c) = cfg {
            let mut cmp = c.clone();
            cmp.iterations = saved.iterations;
            cmp.checkpoint_every = saved.checkpoint_every;
            cmp.lr_min = saved.lr_min;
            if cmp != saved {
                return Err(mismatch(format!(
                    "training configuration {c:?} differs from the checkpoint's {saved:?} \
                     (only iterations, lr_min and checkpoint_every may change on resume)"
                )));
            }
            run.iterations = c.iterations;
            run.checkpoint_every = c.checkpoint_every;
            run.lr_min = c.lr_min;
        }
        let mut t = Trainer::new(&m.model, &run, windows, datasets, device)?;
        for (name, var) in params::sorted_vars(&t.varmap) {
            let w = loaded.weights.get(&name).ok_or_else(|| Error::Weights {
                path: dir.join(checkpoint::WEIGHTS_FILE),
                reason: format!("missing tensor `{name}`"),
            })?;
            var.set(w).map_err(|e| Error::Weights {
                path: dir.join(checkpoint::WEIGHTS_FILE),
                reason: format!("`{name}`: {e}"),
            })?;
        }
        match &loaded.optimizer {
            Some(state) => t.opt.load_state(state)?,
            None => tracing::warn!(
                checkpoint = %dir.display(),
                "no optimizer state saved: AdamW restarts with zero moments (resume is not exact)"
            ),
        }
        t.iteration = m.iteration;
        t.parent = Some(m.version.clone());
        Ok(t)
    }

    /// Starts a new run (new optimizer, iteration 0) from a checkpoint's weights; the new
    /// checkpoints record it as their parent.
    pub fn fine_tune(
        dir: &Path,
        cfg: &TrainConfig,
        windows: Vec<Scenario>,
        datasets: Vec<DatasetFingerprint>,
        device: &Device,
    ) -> Result<Self, Error> {
        let loaded = checkpoint::load(dir, None, device)?;
        let mut t = Trainer::new(&loaded.manifest.model, cfg, windows, datasets, device)?;
        for (name, var) in params::sorted_vars(&t.varmap) {
            if let Some(w) = loaded.weights.get(&name) {
                var.set(w)?;
            }
        }
        t.parent = Some(loaded.manifest.version.clone());
        Ok(t)
    }

    pub fn model(&self) -> &UrbanDriver {
        &self.model
    }

    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    pub fn iteration(&self) -> u64 {
        self.iteration
    }

    pub fn windows(&self) -> &[Scenario] {
        &self.windows
    }

    /// The windows of iteration `i`: all of them in order when the batch covers them all,
    /// otherwise a seeded sample with replacement.
    fn sample(&self, i: u64) -> Vec<usize> {
        let n = self.windows.len();
        if self.cfg.batch_size >= n {
            return (0..n).collect();
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed);
        rng.set_stream(i);
        (0..self.cfg.batch_size)
            .map(|_| rng.random_range(0..n))
            .collect()
    }

    /// Runs one iteration.
    pub fn step(&mut self) -> Result<StepStats, Error> {
        let picks = self.sample(self.iteration);
        let steps = self.cfg.window_steps();
        let scenarios: Vec<Scenario> = picks
            .iter()
            .map(|&i| self.windows[i].with_steps(steps))
            .collect();
        let mut instances: Vec<Instance<'_>> = scenarios.iter().map(Instance::log_replay).collect();
        let recorder = Recorder {
            model: &self.model,
            device: &self.device,
            from_step: self.cfg.unroll_steps,
            gamma: self.cfg.gamma,
            scratch: Mutex::new(FeatureBatch::new(self.model_cfg.features)),
            record: Mutex::new(Recorded {
                batch: FeatureBatch::new(self.model_cfg.features),
                targets: Vec::new(),
                weights: Vec::new(),
            }),
        };
        rollout::unroll(&mut instances, &recorder)?;
        let mut rec = recorder
            .record
            .into_inner()
            .unwrap_or_else(|e| e.into_inner());
        let states = rec.batch.len();
        let k = self.model_cfg.head.outputs();
        let inputs = rec.batch.pack(&self.device)?;
        let pred = self.model.forward(&inputs, Mode::Train)?;
        let target = Tensor::from_slice(&rec.targets, (states, k), &self.device)?;
        let w = Tensor::from_slice(&rec.weights, (states, 1), &self.device)?;
        let norm: f64 = rec.weights.iter().map(|&v| v as f64).sum::<f64>() * k as f64;
        let loss = ((pred - target)?.abs()?.broadcast_mul(&w)?.sum_all()? / norm)?;
        let value = loss.to_scalar::<f32>()? as f64;
        let grads = loss.backward()?;
        self.opt.lr = self.cfg.lr_at(self.iteration);
        self.opt.step(&grads)?;
        self.iteration += 1;
        tracing::debug!(
            iteration = self.iteration,
            loss = value,
            states,
            "training step"
        );
        Ok(StepStats {
            iteration: self.iteration,
            loss: value,
            states,
        })
    }

    /// Writes a checkpoint (weights, optimizer moments, manifest) into `dir`.
    pub fn save(&self, dir: &Path) -> Result<Manifest, Error> {
        let weights = params::named_tensors(&self.varmap);
        let opt = self.opt.state()?;
        checkpoint::save(
            dir,
            &weights,
            Some(&opt),
            &SaveInfo {
                model: &self.model_cfg,
                training: Some(&self.cfg),
                iteration: self.iteration,
                datasets: &self.datasets,
                parent: self.parent.as_deref(),
            },
        )
    }
}
