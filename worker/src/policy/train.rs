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
//! Augmented demonstrations (POLICY.md, "Data augmentation with DRF"): a second pool of windows,
//! cut the same way from the datasets `drfsearch augment` writes, supplies
//! `round(augmented_fraction * batch_size)` windows of every batch ([`sample_batch`]).
//!
//! Determinism: the windows of iteration `i` come from a ChaCha8 stream `(seed, stream i)`, the
//! weights from a seeded initialisation, and the optimizer is our own AdamW (same update as
//! candle's) whose moments are saved with checkpoints, so a resumed run continues bit-exactly.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Mutex;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use drfsearch_sim::rollout::{
    self, EgoAction, EgoPolicy, Instance, PlanTiming, PolicyError, StepView,
};
use drfsearch_sim::scenario::{Scenario, ScenarioConfig};
use drfsearch_sim::scene::Scene;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::policy::checkpoint::{self, AugmentationInfo, DatasetFingerprint, Manifest, SaveInfo};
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
    /// Share of every batch drawn from the augmented demonstrations, in [0, 1]; the count is
    /// `round(augmented_fraction * batch_size)` windows (see [`sample_batch`]). 0 (the default,
    /// and what manifests written before augmentation existed read as) samples the original
    /// windows alone, exactly as before.
    #[serde(default)]
    pub augmented_fraction: f64,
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
            augmented_fraction: 0.0,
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
        if !(self.augmented_fraction.is_finite() && (0.0..=1.0).contains(&self.augmented_fraction))
        {
            return Err(bad("augmented_fraction", "must be in [0, 1]"));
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

    /// Augmented windows per batch: `round(augmented_fraction * batch_size)`, halves away from 0.
    pub fn augmented_per_batch(&self) -> usize {
        ((self.augmented_fraction * self.batch_size as f64).round() as usize).min(self.batch_size)
    }
}

/// One window of a batch: an index into the original or into the augmented windows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Pick {
    Original(usize),
    Augmented(usize),
}

/// The windows of iteration `iteration` given pools of `original` and `augmented` windows: a
/// pure function of `cfg.seed`, `cfg.batch_size`, `cfg.augmented_fraction` and its arguments.
///
/// With no augmented window in the batch ([`TrainConfig::augmented_per_batch`] is 0, or the
/// augmented pool is empty) this is the sampling of runs before augmentation existed: every
/// original window in order when the batch covers them all, otherwise `batch_size` draws with
/// replacement from the ChaCha8 stream `(seed, stream iteration)`. Otherwise the batch is always
/// `batch_size` draws with replacement from that stream: first the `batch_size - n` original
/// ones, then the `n` augmented ones, so the share is exact whatever the pools' sizes.
pub fn sample_batch(
    cfg: &TrainConfig,
    iteration: u64,
    original: usize,
    augmented: usize,
) -> Vec<Pick> {
    let n_aug = if augmented == 0 {
        0
    } else {
        cfg.augmented_per_batch()
    };
    if n_aug == 0 && cfg.batch_size >= original {
        return (0..original).map(Pick::Original).collect();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    rng.set_stream(iteration);
    let n_orig = if original == 0 {
        0
    } else {
        cfg.batch_size - n_aug
    };
    let mut picks: Vec<Pick> = (0..n_orig)
        .map(|_| Pick::Original(rng.random_range(0..original)))
        .collect();
    picks.extend((0..n_aug).map(|_| Pick::Augmented(rng.random_range(0..augmented))));
    picks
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
        plan_with(
            self.model,
            None,
            self.device,
            &mut scratch,
            views,
            actions,
            &mut PlanTiming::default(),
        )
        .map_err(|e| PolicyError {
            policy: self.name(),
            cause: Box::new(e),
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

/// Augmented demonstrations: windows cut with [`windows_from_scene`] from the datasets
/// `drfsearch augment` writes, mixed into every batch at [`TrainConfig::augmented_fraction`].
#[derive(Debug, Clone, Default)]
pub struct AugmentedData {
    pub windows: Vec<Scenario>,
    /// The augmented datasets, recorded in the manifest.
    pub datasets: Vec<DatasetFingerprint>,
    /// The DRF behaviour that produced them (see [`checkpoint::augmentation_behaviours`]).
    pub behaviour: Option<String>,
}

/// What a run samples its batches from. A `Vec<Scenario>` converts into original windows alone.
#[derive(Debug, Clone, Default)]
pub struct TrainingData {
    /// Windows of the original (logged) demonstrations.
    pub windows: Vec<Scenario>,
    pub augmented: Option<AugmentedData>,
}

impl From<Vec<Scenario>> for TrainingData {
    fn from(windows: Vec<Scenario>) -> Self {
        Self {
            windows,
            augmented: None,
        }
    }
}

/// Every window of `windows` has the steps `cfg` trains on; `pool` names them in the error.
fn check_windows(windows: &[Scenario], cfg: &TrainConfig, pool: &str) -> Result<(), Error> {
    if windows.is_empty() {
        return Err(Error::NoData {
            reason: format!("no {pool} scenario window is long enough"),
        });
    }
    if let Some(w) = windows.iter().find(|w| w.steps < cfg.window_steps()) {
        return Err(Error::NoData {
            reason: format!(
                "{pool} window of scene {} at frame {} has {} steps, training needs {}",
                w.scene_index,
                w.start_frame,
                w.steps,
                cfg.window_steps()
            ),
        });
    }
    Ok(())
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
    /// Present exactly when `cfg.augmented_fraction > 0`.
    augmented: Option<AugmentedData>,
    parent: Option<String>,
    round: Option<String>,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("model", &self.model_cfg)
            .field("config", &self.cfg)
            .field("iteration", &self.iteration)
            .field("windows", &self.windows.len())
            .field(
                "augmented_windows",
                &self.augmented.as_ref().map(|a| a.windows.len()),
            )
            .field("parent", &self.parent)
            .finish()
    }
}

impl Trainer {
    /// A fresh run with weights initialised from `cfg.seed`. `data` holds augmented windows
    /// exactly when `cfg.augmented_fraction > 0`.
    pub fn new(
        model_cfg: &ModelConfig,
        cfg: &TrainConfig,
        data: impl Into<TrainingData>,
        datasets: Vec<DatasetFingerprint>,
        device: &Device,
    ) -> Result<Self, Error> {
        model_cfg.validate()?;
        cfg.validate()?;
        let TrainingData { windows, augmented } = data.into();
        check_windows(&windows, cfg, "original")?;
        let augmented = augmented.filter(|a| !a.windows.is_empty());
        let unusable = |reason: String| Error::InvalidConfig {
            field: "augmented_fraction",
            reason,
        };
        match &augmented {
            Some(a) if cfg.augmented_per_batch() > 0 => {
                check_windows(&a.windows, cfg, "augmented")?
            }
            Some(a) => {
                return Err(unusable(format!(
                    "{} of a batch of {} draws none of the {} augmented windows given",
                    cfg.augmented_fraction,
                    cfg.batch_size,
                    a.windows.len()
                )));
            }
            None if cfg.augmented_fraction > 0.0 => {
                return Err(unusable(format!(
                    "is {} but no augmented window was given",
                    cfg.augmented_fraction
                )));
            }
            None => {}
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
            augmented,
            parent: None,
            round: None,
        })
    }

    /// Continues the run saved in `dir` (weights, optimizer moments and iteration count);
    /// `cfg` may change the number of iterations and checkpoint period, nothing else. The
    /// augmented data must be the checkpoint's: same fraction, dataset fingerprints (SHA-256 and
    /// scene count; the path may change) and behaviour.
    pub fn resume(
        dir: &Path,
        cfg: Option<&TrainConfig>,
        data: impl Into<TrainingData>,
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
        let mut t = Trainer::new(&m.model, &run, data, datasets, device)?;
        let given = t.augmentation();
        if !same_augmentation(m.augmentation.as_ref(), given.as_ref()) {
            return Err(mismatch(format!(
                "augmentation {given:?} differs from the checkpoint's {:?}",
                m.augmentation
            )));
        }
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
        data: impl Into<TrainingData>,
        datasets: Vec<DatasetFingerprint>,
        device: &Device,
    ) -> Result<Self, Error> {
        // A new optimizer: the parent's moments are not needed.
        let loaded = checkpoint::load_weights(dir, None, device)?;
        let mut t = Trainer::new(&loaded.manifest.model, cfg, data, datasets, device)?;
        for (name, var) in params::sorted_vars(&t.varmap) {
            if let Some(w) = loaded.weights.get(&name) {
                var.set(w)?;
            }
        }
        t.parent = Some(loaded.manifest.version.clone());
        Ok(t)
    }

    /// Records the coordinator's training round in the checkpoints this run saves.
    pub fn set_round(&mut self, round: impl Into<String>) {
        self.round = Some(round.into());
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

    /// The original windows.
    pub fn windows(&self) -> &[Scenario] {
        &self.windows
    }

    /// The augmented demonstrations, when the run mixes them in.
    pub fn augmented(&self) -> Option<&AugmentedData> {
        self.augmented.as_ref()
    }

    /// What the manifest records about the augmented demonstrations.
    pub fn augmentation(&self) -> Option<AugmentationInfo> {
        self.augmented.as_ref().map(|a| AugmentationInfo {
            datasets: a.datasets.clone(),
            behaviour: a.behaviour.clone(),
            fraction: self.cfg.augmented_fraction,
        })
    }

    /// The windows of iteration `i` (see [`sample_batch`]).
    pub fn sample(&self, i: u64) -> Vec<Pick> {
        let augmented = self.augmented.as_ref().map_or(0, |a| a.windows.len());
        sample_batch(&self.cfg, i, self.windows.len(), augmented)
    }

    /// Runs one iteration.
    pub fn step(&mut self) -> Result<StepStats, Error> {
        let picks = self.sample(self.iteration);
        let steps = self.cfg.window_steps();
        let augmented: &[Scenario] = self.augmented.as_ref().map_or(&[], |a| &a.windows);
        let scenarios: Vec<Scenario> = picks
            .iter()
            .map(|&p| match p {
                Pick::Original(i) => self.windows[i].with_steps(steps),
                Pick::Augmented(i) => augmented[i].with_steps(steps),
            })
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
        checkpoint::save_with_augmentation(
            dir,
            &weights,
            Some(&opt),
            &SaveInfo {
                model: &self.model_cfg,
                training: Some(&self.cfg),
                iteration: self.iteration,
                datasets: &self.datasets,
                parent: self.parent.as_deref(),
                round: self.round.as_deref(),
            },
            self.augmentation().as_ref(),
        )
    }
}

/// Whether a checkpoint's augmentation and a resumed run's are the same data: equal fraction and
/// behaviour, and the same datasets by content (SHA-256 and scene count), wherever they now lie.
fn same_augmentation(saved: Option<&AugmentationInfo>, given: Option<&AugmentationInfo>) -> bool {
    let content = |a: &AugmentationInfo| -> Vec<(String, usize)> {
        a.datasets
            .iter()
            .map(|d| (d.sha256.clone(), d.scenes))
            .collect()
    };
    match (saved, given) {
        (None, None) => true,
        (Some(s), Some(g)) => {
            s.fraction == g.fraction && s.behaviour == g.behaviour && content(s) == content(g)
        }
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use drfsearch_sim::zarr::ZarrDataset;

    use super::*;
    use crate::policy::model::Preset;

    /// The sampling of runs before augmentation existed, verbatim.
    fn sample_before_augmentation(cfg: &TrainConfig, i: u64, n: usize) -> Vec<usize> {
        if cfg.batch_size >= n {
            return (0..n).collect();
        }
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        rng.set_stream(i);
        (0..cfg.batch_size)
            .map(|_| rng.random_range(0..n))
            .collect()
    }

    fn with_fraction(seed: u64, batch_size: usize, augmented_fraction: f64) -> TrainConfig {
        TrainConfig {
            seed,
            batch_size,
            augmented_fraction,
            ..TrainConfig::default()
        }
    }

    #[test]
    fn sample_batch_without_augmented_windows_is_the_old_sampling_bit_for_bit() {
        for seed in [0, 1, 77] {
            for batch in [1, 4, 6, 10] {
                // 0.05 of 6 rounds to no augmented window at all: the old sampling too.
                for fraction in [0.0, 0.05] {
                    let cfg = with_fraction(seed, batch, fraction);
                    for n in [1, 5, 6, 40] {
                        for i in 0..20 {
                            let old: Vec<Pick> = sample_before_augmentation(&cfg, i, n)
                                .into_iter()
                                .map(Pick::Original)
                                .collect();
                            let aug = if fraction == 0.0 { 7 } else { 0 };
                            assert_eq!(sample_batch(&cfg, i, n, aug), old, "{cfg:?} n {n} i {i}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn sample_batch_draws_the_fraction_from_the_augmented_pool_deterministically() {
        let counts = |picks: &[Pick]| {
            let aug = picks
                .iter()
                .filter(|p| matches!(p, Pick::Augmented(_)))
                .count();
            (picks.len() - aug, aug)
        };
        for (fraction, batch, expected_aug) in [
            (0.5, 6, 3),
            (0.4, 6, 2),  // 2.4 rounds down
            (0.25, 6, 2), // 1.5 rounds away from zero
            (1.0, 6, 6),
            (0.4, 1, 0), // 0.4 rounds to none: old sampling
            (0.5, 1, 1),
        ] {
            let cfg = with_fraction(9, batch, fraction);
            assert_eq!(cfg.augmented_per_batch(), expected_aug, "{cfg:?}");
            // Pools smaller than the batch too: with augmented windows in the batch every draw is
            // with replacement, so the share stays exact.
            for (original, augmented) in [(40, 13), (2, 1)] {
                for i in 0..50 {
                    let picks = sample_batch(&cfg, i, original, augmented);
                    if expected_aug > 0 || batch < original {
                        assert_eq!(counts(&picks), (batch - expected_aug, expected_aug));
                    }
                    assert!(picks.iter().all(|p| match *p {
                        Pick::Original(k) => k < original,
                        Pick::Augmented(k) => k < augmented,
                    }));
                    assert_eq!(picks, sample_batch(&cfg, i, original, augmented), "seeded");
                }
            }
        }
        // The seed and the iteration pick the stream.
        let cfg = with_fraction(9, 6, 0.5);
        let batches = |cfg: &TrainConfig| -> Vec<Vec<Pick>> {
            (0..10).map(|i| sample_batch(cfg, i, 40, 13)).collect()
        };
        let a = batches(&cfg);
        assert_ne!(a[0], a[1], "iterations draw different windows");
        assert_ne!(
            a,
            batches(&with_fraction(10, 6, 0.5)),
            "seeds draw different windows"
        );
        // The original part is the old sampling's first draws, from the same stream.
        let old = sample_before_augmentation(&cfg, 4, 40);
        let new = sample_batch(&cfg, 4, 40, 13);
        assert_eq!(
            &new[..3],
            &old[..3]
                .iter()
                .map(|&k| Pick::Original(k))
                .collect::<Vec<_>>()[..]
        );
    }

    #[test]
    fn an_invalid_augmented_fraction_is_rejected_naming_the_field() {
        let field_of = |e: Error| match e {
            Error::InvalidConfig { field, .. } => field,
            other => panic!("expected InvalidConfig, got {other}"),
        };
        for bad in [-0.1, 1.5, f64::NAN, f64::INFINITY] {
            let cfg = with_fraction(0, 6, bad);
            let err = cfg.validate().expect_err("rejected");
            assert!(err.to_string().contains("augmented_fraction"), "{err}");
            assert_eq!(field_of(err), "augmented_fraction");
        }
        let (original, augmented) = split_windows(&quick(0.5, 1));
        let model = ModelConfig::preset(Preset::Small, HeadKind::Spline);
        let cpu = Device::Cpu;
        // A share of nothing: no augmented windows for a fraction above 0.
        let err = Trainer::new(&model, &quick(0.5, 1), original.clone(), vec![], &cpu)
            .expect_err("no augmented pool");
        assert_eq!(field_of(err), "augmented_fraction");
        let empty = TrainingData {
            windows: original.clone(),
            augmented: Some(AugmentedData::default()),
        };
        let err = Trainer::new(&model, &quick(0.5, 1), empty, vec![], &cpu)
            .expect_err("empty augmented pool");
        assert_eq!(field_of(err), "augmented_fraction");
        // Augmented windows that a fraction of 0 would silently ignore.
        let unused = TrainingData {
            windows: original,
            augmented: Some(augmented_data(augmented, "assertive")),
        };
        let err = Trainer::new(&model, &quick(0.0, 1), unused.clone(), vec![], &cpu)
            .expect_err("unused augmented pool");
        assert_eq!(field_of(err), "augmented_fraction");
        // 0.1 of a batch of 4 rounds to none: as unused.
        let err = Trainer::new(&model, &quick(0.1, 1), unused, vec![], &cpu)
            .expect_err("a fraction that rounds to no window");
        assert_eq!(field_of(err), "augmented_fraction");
    }

    /// A fast configuration: short unrolls, a batch of 4.
    fn quick(augmented_fraction: f64, iterations: u64) -> TrainConfig {
        TrainConfig {
            unroll_steps: 3,
            horizon: 8,
            gamma: 0.8,
            batch_size: 4,
            lr: 1e-3,
            lr_min: 1e-3,
            weight_decay: 0.0,
            seed: 5,
            iterations,
            checkpoint_every: 0,
            augmented_fraction,
        }
    }

    /// Windows of the real sample every 10 frames, alternately original and augmented (a
    /// stand-in for `drfsearch augment`'s output: only the pools' difference matters here).
    fn split_windows(cfg: &TrainConfig) -> (Vec<Scenario>, Vec<Scenario>) {
        let path = drfsearch_sim::testdata::require_lyft_sample();
        let scene = ZarrDataset::open(&path)
            .and_then(|d| d.load_scene(0))
            .expect("sample scene");
        let all = windows_from_scene(&scene, cfg, 10);
        let (even, odd): (Vec<_>, Vec<_>) =
            all.into_iter().enumerate().partition(|(i, _)| i % 2 == 0);
        let strip = |v: Vec<(usize, Scenario)>| v.into_iter().map(|(_, w)| w).collect::<Vec<_>>();
        (strip(even), strip(odd))
    }

    fn augmented_data(windows: Vec<Scenario>, behaviour: &str) -> AugmentedData {
        AugmentedData {
            windows,
            datasets: vec![DatasetFingerprint {
                name: "aug.zarr".to_string(),
                sha256: "a".repeat(64),
                scenes: 1,
            }],
            behaviour: Some(behaviour.to_string()),
        }
    }

    #[test]
    fn fine_tuning_on_a_mix_is_deterministic_and_resumes_exactly() {
        let tmp = tempfile::tempdir().expect("tmp");
        let model = ModelConfig::preset(Preset::Small, HeadKind::Spline);
        let cpu = Device::Cpu;
        let cfg = quick(0.5, 3);
        let (original, augmented) = split_windows(&cfg);
        assert!(original.len() > cfg.batch_size && augmented.len() > cfg.batch_size);
        let parent_dir = tmp.path().join("parent");
        let parent = Trainer::new(&model, &quick(0.0, 1), original.clone(), vec![], &cpu)
            .expect("parent")
            .save(&parent_dir)
            .expect("save parent");
        let data = |behaviour: &str| TrainingData {
            windows: original.clone(),
            augmented: Some(augmented_data(augmented.clone(), behaviour)),
        };
        let run = |cfg: &TrainConfig, data: TrainingData, out: &str| -> Manifest {
            let mut t =
                Trainer::fine_tune(&parent_dir, cfg, data, vec![], &cpu).expect("fine-tune");
            while t.iteration() < cfg.iterations {
                t.step().expect("step");
            }
            t.save(&tmp.path().join(out)).expect("save")
        };

        let a = run(&cfg, data("assertive"), "a");
        let b = run(&cfg, data("assertive"), "b");
        assert_eq!(
            a.weights_sha256, b.weights_sha256,
            "same inputs, same weights"
        );
        assert_eq!(a.parent.as_deref(), Some(parent.version.as_str()));
        assert_eq!(
            a.augmentation,
            Some(AugmentationInfo {
                datasets: augmented_data(vec![], "").datasets,
                behaviour: Some("assertive".to_string()),
                fraction: 0.5,
            })
        );
        // The augmented windows do enter the batches: without them the weights differ.
        let plain = run(&quick(0.0, 3), original.clone().into(), "plain");
        assert_ne!(plain.weights_sha256, a.weights_sha256);
        assert_eq!(plain.augmentation, None);

        // Two iterations, then a resume with the same augmented data: the same weights.
        let mut t = Trainer::fine_tune(&parent_dir, &cfg, data("assertive"), vec![], &cpu)
            .expect("fine-tune");
        t.step().expect("step");
        t.step().expect("step");
        let half = tmp.path().join("half");
        t.save(&half).expect("save");
        let mut r =
            Trainer::resume(&half, Some(&cfg), data("assertive"), vec![], &cpu).expect("resume");
        r.step().expect("step");
        let resumed = r.save(&tmp.path().join("resumed")).expect("save");
        assert_eq!(resumed.weights_sha256, a.weights_sha256, "resume is exact");
        // A resume must mix in the same augmented data at the same fraction.
        let err = Trainer::resume(&half, Some(&cfg), data("cautious"), vec![], &cpu)
            .expect_err("other behaviour");
        assert!(matches!(err, Error::Mismatch { .. }), "{err}");
        let err = Trainer::resume(&half, None, original.clone(), vec![], &cpu)
            .expect_err("no augmented data");
        assert!(err.to_string().contains("augmented_fraction"), "{err}");
        let err = Trainer::resume(
            &half,
            Some(&quick(0.25, 3)),
            data("assertive"),
            vec![],
            &cpu,
        )
        .expect_err("other fraction");
        assert!(matches!(err, Error::Mismatch { .. }), "{err}");
    }
}
