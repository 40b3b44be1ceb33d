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
//! Augmented data supplies `round(share * batch_size)` windows of every batch ([`sample_batch`]),
//! the share rising linearly from none to `augmented_fraction` over the first `augmented_ramp`
//! iterations (all of it from the start without a ramp). It comes in one of two modes
//! ([`AugmentationMode`]):
//! - replayed demonstrations (POLICY.md, "Data augmentation with DRF"): a second pool of
//!   windows, cut the same way from the datasets `drfsearch augment` writes, trained exactly
//!   like the original ones (log replay, logged targets);
//! - DAgger: critical windows the policy drives in their critical traffic, labelled by the
//!   DRF-controlled ego queried from every state it reaches ([`super::dagger`]).
//!
//! Determinism: the windows of iteration `i` come from a ChaCha8 stream `(seed, stream i)`, the
//! weights from a seeded initialisation, and the optimizer is our own AdamW (same update as
//! candle's) whose moments are saved with checkpoints, so a resumed run continues bit-exactly.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Mutex;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use drfsearch_sim::augment::DrfEgo;
use drfsearch_sim::geometry::Pose2;
use drfsearch_sim::rollout::{
    self, EgoAction, EgoPolicy, Instance, PlanTiming, PolicyError, StepView,
};
use drfsearch_sim::scenario::{Scenario, ScenarioConfig};
use drfsearch_sim::scene::Scene;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::policy::checkpoint::{
    self, AugmentationInfo, CriticalInfo, DatasetFingerprint, Manifest, SaveInfo,
};
use crate::policy::dagger::{self, CriticalData, DaggerConfig, Labelled};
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
    /// Share of every batch drawn from the augmented data (replayed demonstrations or, in
    /// DAgger mode, critical windows), in [0, 1]; the count is
    /// `round(augmented_fraction * batch_size)` windows (see [`sample_batch`]). 0 (the default,
    /// and what manifests written before augmentation existed read as) samples the original
    /// windows alone, exactly as before.
    #[serde(default)]
    pub augmented_fraction: f64,
    /// What the augmented share is made of.
    #[serde(default)]
    pub augmentation_mode: AugmentationMode,
    /// Iterations over which the augmented share rises linearly from none to
    /// `augmented_fraction` (as CAT ramps its adversarial share); 0: the whole share from the
    /// first iteration. At most `iterations`.
    #[serde(default)]
    pub augmented_ramp: u64,
    /// How DAgger queries its expert (DAgger mode only).
    #[serde(default)]
    pub dagger: DaggerConfig,
}

/// Where the augmented windows of a batch come from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AugmentationMode {
    /// Demonstrations of the DRF ego written by `drfsearch augment`, replayed like the logs.
    #[default]
    Demonstrations,
    /// Critical windows driven by the policy, the DRF ego queried from its states.
    Dagger,
}

impl AugmentationMode {
    pub fn as_str(&self) -> &'static str {
        match self {
            AugmentationMode::Demonstrations => "demonstrations",
            AugmentationMode::Dagger => "dagger",
        }
    }
}

impl std::fmt::Display for AugmentationMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for AugmentationMode {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "demonstrations" => Ok(AugmentationMode::Demonstrations),
            "dagger" => Ok(AugmentationMode::Dagger),
            other => Err(format!(
                "unknown augmentation mode `{other}`: expected `demonstrations` or `dagger`"
            )),
        }
    }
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
            augmentation_mode: AugmentationMode::Demonstrations,
            augmented_ramp: 0,
            dagger: DaggerConfig::default(),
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
        if self.augmented_ramp > self.iterations {
            return Err(Error::InvalidConfig {
                field: "augmented_ramp",
                reason: format!(
                    "{} iterations is longer than the run ({} iterations)",
                    self.augmented_ramp, self.iterations
                ),
            });
        }
        if self.augmented_ramp > 0 && self.augmented_fraction == 0.0 {
            return Err(bad(
                "augmented_ramp",
                "ramps the augmented share up to augmented_fraction, which is 0",
            ));
        }
        self.dagger.validate()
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

    /// Augmented windows per batch once any ramp is over: `round(augmented_fraction *
    /// batch_size)`, halves away from 0.
    pub fn augmented_per_batch(&self) -> usize {
        self.windows_of(self.augmented_fraction)
    }

    /// The augmented share of iteration `i` (0-based): `augmented_fraction`, times
    /// `i / augmented_ramp` while the ramp lasts.
    pub fn augmented_fraction_at(&self, i: u64) -> f64 {
        if self.augmented_ramp == 0 {
            self.augmented_fraction
        } else {
            self.augmented_fraction * (i as f64 / self.augmented_ramp as f64).min(1.0)
        }
    }

    /// Augmented windows of iteration `i`'s batch ([`TrainConfig::augmented_fraction_at`]).
    pub fn augmented_per_batch_at(&self, i: u64) -> usize {
        self.windows_of(self.augmented_fraction_at(i))
    }

    fn windows_of(&self, fraction: f64) -> usize {
        ((fraction * self.batch_size as f64).round() as usize).min(self.batch_size)
    }

    /// The weight one original window carries in the loss: `sum_{t=K..=T} gamma^(t - K)`.
    pub fn window_weight(&self) -> f64 {
        (0..=self.horizon - self.unroll_steps)
            .map(|j| self.gamma.powi(j as i32))
            .sum()
    }
}

/// One window of a batch: an index into the original or into the augmented windows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Pick {
    Original(usize),
    Augmented(usize),
}

/// The windows of iteration `iteration` given pools of `original` and `augmented` windows: a
/// pure function of `cfg.seed`, `cfg.batch_size`, `cfg.augmented_fraction`,
/// `cfg.augmented_ramp` and its arguments.
///
/// With no augmented window in the batch ([`TrainConfig::augmented_per_batch_at`] is 0, or the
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
        cfg.augmented_per_batch_at(iteration)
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

/// The expert's target for the state `view` (in its drifted ego frame), appended to `out`: the
/// logged future poses.
pub fn expert_target(head: HeadKind, view: &StepView<'_>, out: &mut Vec<f32>) {
    target_from(
        head,
        &view.ego_pose(),
        |k| view.scenario.logged_ego((view.step + k) as isize),
        out,
    );
}

/// The target for a state at pose `here` whose expert is at `future(k)` (world frame) `k`
/// steps later, in the frame of `here`, appended to `out`.
pub fn target_from(
    head: HeadKind,
    here: &Pose2,
    future: impl Fn(usize) -> Pose2,
    out: &mut Vec<f32>,
) {
    let at = |k: usize| here.relative(&future(k));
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

/// The unroll-time policy: plans with the current weights and records the training states of
/// the log-replay instances (those below `replayed`: the unroll plans without sharing, so a
/// view's world names its instance).
struct Recorder<'a> {
    model: &'a UrbanDriver,
    device: &'a Device,
    replayed: usize,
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
        let recorded = views
            .iter()
            .filter(|v| v.world.instance < self.replayed && v.step >= self.from_step);
        for v in recorded {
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
    /// Of `states`: those of critical windows labelled by the DRF ego (DAgger mode).
    pub critical_states: usize,
    /// The weighted L1 loss of the critical states alone (0 without any).
    pub critical_loss: f64,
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
/// At most one of `augmented` (replayed-demonstration mode) and `critical` (DAgger mode) is
/// given, the one [`TrainConfig::augmentation_mode`] names.
#[derive(Debug, Clone, Default)]
pub struct TrainingData {
    /// Windows of the original (logged) demonstrations.
    pub windows: Vec<Scenario>,
    pub augmented: Option<AugmentedData>,
    pub critical: Option<CriticalData>,
}

impl From<Vec<Scenario>> for TrainingData {
    fn from(windows: Vec<Scenario>) -> Self {
        Self {
            windows,
            augmented: None,
            critical: None,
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
    /// Present exactly when `cfg.augmented_fraction > 0` in replayed-demonstration mode.
    augmented: Option<AugmentedData>,
    /// Present exactly when `cfg.augmented_fraction > 0` in DAgger mode, with its expert.
    critical: Option<(CriticalData, DrfEgo)>,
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
            .field(
                "critical_windows",
                &self.critical.as_ref().map(|(c, _)| c.windows.len()),
            )
            .field("parent", &self.parent)
            .finish()
    }
}

impl Trainer {
    /// A fresh run with weights initialised from `cfg.seed`. `data` holds augmented windows (in
    /// replayed-demonstration mode) or critical windows (in DAgger mode) exactly when
    /// `cfg.augmented_fraction > 0`.
    pub fn new(
        model_cfg: &ModelConfig,
        cfg: &TrainConfig,
        data: impl Into<TrainingData>,
        datasets: Vec<DatasetFingerprint>,
        device: &Device,
    ) -> Result<Self, Error> {
        model_cfg.validate()?;
        cfg.validate()?;
        let TrainingData {
            windows,
            augmented,
            critical,
        } = data.into();
        check_windows(&windows, cfg, "original")?;
        let augmented = augmented.filter(|a| !a.windows.is_empty());
        let critical = critical.filter(|c| !c.windows.is_empty());
        let unusable = |reason: String| Error::InvalidConfig {
            field: "augmented_fraction",
            reason,
        };
        let wrong_mode = |given: &str| Error::InvalidConfig {
            field: "augmentation_mode",
            reason: format!("is {} but {given} were given", cfg.augmentation_mode),
        };
        let pool = match (cfg.augmentation_mode, &augmented, &critical) {
            (AugmentationMode::Demonstrations, _, Some(_)) => {
                return Err(wrong_mode("critical windows"));
            }
            (AugmentationMode::Dagger, Some(_), _) => {
                return Err(wrong_mode("augmented demonstrations"));
            }
            (_, Some(a), _) => Some(("augmented", a.windows.len())),
            (_, _, Some(c)) => Some(("critical", c.windows.len())),
            (_, None, None) => None,
        };
        match pool {
            Some((kind, n)) if cfg.augmented_per_batch() == 0 => {
                return Err(unusable(format!(
                    "{} of a batch of {} draws none of the {n} {kind} windows given",
                    cfg.augmented_fraction, cfg.batch_size,
                )));
            }
            None if cfg.augmented_fraction > 0.0 => {
                return Err(unusable(format!(
                    "is {} but no {} window was given",
                    cfg.augmented_fraction,
                    match cfg.augmentation_mode {
                        AugmentationMode::Demonstrations => "augmented",
                        AugmentationMode::Dagger => "critical",
                    }
                )));
            }
            _ => {}
        }
        if let Some(a) = &augmented {
            check_windows(&a.windows, cfg, "augmented")?;
        }
        let critical = match critical {
            None => None,
            Some(c) => {
                c.check()?;
                let expert = DrfEgo::new(c.expert.clone()).map_err(|e| Error::InvalidConfig {
                    field: "expert",
                    reason: format!("behaviour `{}`: {e}", c.expert.name),
                })?;
                Some((c, expert))
            }
        };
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
            critical,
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

    /// The critical windows, when the run fine-tunes in them (DAgger mode).
    pub fn critical(&self) -> Option<&CriticalData> {
        self.critical.as_ref().map(|(c, _)| c)
    }

    /// What the manifest records about the augmented data: mode, fraction, ramp, datasets,
    /// behaviour, and for DAgger the critical windows' count and fingerprint.
    pub fn augmentation(&self) -> Option<AugmentationInfo> {
        let info = |datasets: &[DatasetFingerprint], behaviour: Option<String>| AugmentationInfo {
            datasets: datasets.to_vec(),
            behaviour,
            fraction: self.cfg.augmented_fraction,
            mode: self.cfg.augmentation_mode,
            ramp: self.cfg.augmented_ramp,
            critical: None,
        };
        if let Some(a) = &self.augmented {
            return Some(info(&a.datasets, a.behaviour.clone()));
        }
        self.critical.as_ref().map(|(c, _)| AugmentationInfo {
            critical: Some(CriticalInfo {
                windows: c.windows.len(),
                sha256: c.fingerprint(),
                query_every: self.cfg.dagger.query_every,
            }),
            ..info(&c.datasets, Some(c.expert.name.clone()))
        })
    }

    /// The windows of iteration `i` (see [`sample_batch`]); augmented picks index the critical
    /// windows in DAgger mode.
    pub fn sample(&self, i: u64) -> Vec<Pick> {
        let augmented = match (&self.augmented, &self.critical) {
            (Some(a), _) => a.windows.len(),
            (None, Some((c, _))) => c.windows.len(),
            (None, None) => 0,
        };
        sample_batch(&self.cfg, i, self.windows.len(), augmented)
    }

    /// Runs one iteration: the batch's log-replay windows (original ones and replayed
    /// demonstrations) and critical windows (DAgger) unrolled together with the current
    /// weights, then one update on every recorded state.
    pub fn step(&mut self) -> Result<StepStats, Error> {
        let picks = self.sample(self.iteration);
        let steps = self.cfg.window_steps();
        let head = self.model_cfg.head;
        let augmented: &[Scenario] = self.augmented.as_ref().map_or(&[], |a| &a.windows);
        let mut replayed: Vec<Scenario> = Vec::with_capacity(picks.len());
        let mut critical = Vec::new();
        for &p in &picks {
            match (p, &self.critical) {
                (Pick::Original(i), _) => replayed.push(self.windows[i].with_steps(steps)),
                (Pick::Augmented(i), Some((c, _))) => critical.push(&c.windows[i]),
                (Pick::Augmented(i), None) => replayed.push(augmented[i].with_steps(steps)),
            }
        }
        let mut instances: Vec<Instance<'_>> = replayed.iter().map(Instance::log_replay).collect();
        for w in &critical {
            instances.push(w.instance()?);
        }
        let recorder = Recorder {
            model: &self.model,
            device: &self.device,
            replayed: replayed.len(),
            from_step: self.cfg.unroll_steps,
            gamma: self.cfg.gamma,
            scratch: Mutex::new(FeatureBatch::new(self.model_cfg.features)),
            record: Mutex::new(Recorded {
                batch: FeatureBatch::new(self.model_cfg.features),
                targets: Vec::new(),
                weights: Vec::new(),
            }),
        };
        let rollouts = rollout::unroll(&mut instances, &recorder)?;
        let mut rec = recorder
            .record
            .into_inner()
            .unwrap_or_else(|e| e.into_inner());
        let first_critical = rec.batch.len();
        if let Some((_, expert)) = &self.critical {
            let window_weight = self.cfg.window_weight() as f32;
            for (w, r) in critical.iter().zip(&rollouts[replayed.len()..]) {
                dagger::label_states(
                    head,
                    w,
                    r,
                    expert,
                    &self.cfg.dagger,
                    window_weight,
                    Labelled {
                        batch: &mut rec.batch,
                        targets: &mut rec.targets,
                        weights: &mut rec.weights,
                    },
                )?;
            }
        }
        let states = rec.batch.len();
        let critical_states = states - first_critical;
        self.opt.lr = self.cfg.lr_at(self.iteration);
        self.iteration += 1;
        if states == 0 {
            // Every critical window collided at once and nothing else was drawn: no update.
            tracing::warn!(
                iteration = self.iteration,
                "no state to train on: step skipped"
            );
            return Ok(StepStats {
                iteration: self.iteration,
                loss: 0.0,
                states,
                critical_states,
                critical_loss: 0.0,
            });
        }
        let k = head.outputs();
        let inputs = rec.batch.pack(&self.device)?;
        let pred = self.model.forward(&inputs, Mode::Train)?;
        let target = Tensor::from_slice(&rec.targets, (states, k), &self.device)?;
        let w = Tensor::from_slice(&rec.weights, (states, 1), &self.device)?;
        let norm: f64 = rec.weights.iter().map(|&v| v as f64).sum::<f64>() * k as f64;
        let per_state = (pred - target)?.abs()?.broadcast_mul(&w)?;
        let loss = (per_state.sum_all()? / norm)?;
        let value = loss.to_scalar::<f32>()? as f64;
        let critical_loss = if critical_states > 0 {
            let part = per_state.narrow(0, first_critical, critical_states)?;
            let norm: f64 = rec.weights[first_critical..]
                .iter()
                .map(|&v| v as f64)
                .sum::<f64>()
                * k as f64;
            part.sum_all()?.to_scalar::<f32>()? as f64 / norm
        } else {
            0.0
        };
        let grads = loss.backward()?;
        self.opt.step(&grads)?;
        tracing::debug!(
            iteration = self.iteration,
            loss = value,
            states,
            critical_states,
            critical_loss,
            "training step"
        );
        Ok(StepStats {
            iteration: self.iteration,
            loss: value,
            states,
            critical_states,
            critical_loss,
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
            s.fraction == g.fraction
                && s.mode == g.mode
                && s.ramp == g.ramp
                && s.critical == g.critical
                && s.behaviour == g.behaviour
                && content(s) == content(g)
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
    fn a_ramp_raises_the_augmented_share_over_its_iterations() {
        let cfg = TrainConfig {
            augmented_ramp: 40,
            iterations: 100,
            ..with_fraction(3, 8, 0.5)
        };
        let share = |i: u64| {
            sample_batch(&cfg, i, 50, 20)
                .iter()
                .filter(|p| matches!(p, Pick::Augmented(_)))
                .count()
        };
        assert_eq!(share(0), 0, "no augmented window at the start");
        assert_eq!(cfg.augmented_per_batch_at(20), 2, "half way: 0.25 of 8");
        assert_eq!(share(20), 2);
        let counts: Vec<usize> = (0..100).map(share).collect();
        assert!(counts.windows(2).all(|w| w[0] <= w[1]), "{counts:?}");
        assert!(counts[40..].iter().all(|&n| n == 4), "{counts:?}");
        // Without a ramp the share is the fraction's from the first iteration, as before.
        let flat = with_fraction(3, 8, 0.5);
        for i in 0..10 {
            assert_eq!(flat.augmented_per_batch_at(i), 4);
            let ramped_later = TrainConfig {
                augmented_ramp: 1,
                iterations: 100,
                ..flat.clone()
            };
            if i >= 1 {
                assert_eq!(
                    sample_batch(&ramped_later, i, 50, 20),
                    sample_batch(&flat, i, 50, 20)
                );
            }
        }
    }

    #[test]
    fn a_ramp_longer_than_the_run_or_without_a_share_is_rejected() {
        let field = |cfg: &TrainConfig| match cfg.validate() {
            Err(Error::InvalidConfig { field, reason }) => (field, reason),
            other => panic!("expected InvalidConfig, got {other:?}"),
        };
        let long = TrainConfig {
            augmented_ramp: 101,
            iterations: 100,
            ..with_fraction(0, 6, 0.4)
        };
        let (f, reason) = field(&long);
        assert_eq!(f, "augmented_ramp");
        assert!(reason.contains("longer than the run"), "{reason}");
        let whole_run = TrainConfig {
            augmented_ramp: 100,
            ..long.clone()
        };
        assert!(whole_run.validate().is_ok());
        let no_share = TrainConfig {
            augmented_ramp: 10,
            iterations: 100,
            ..with_fraction(0, 6, 0.0)
        };
        assert_eq!(field(&no_share).0, "augmented_ramp");
        let never = TrainConfig {
            dagger: DaggerConfig { query_every: 0 },
            ..TrainConfig::default()
        };
        assert_eq!(field(&never).0, "dagger.query_every");
    }

    fn critical_data() -> CriticalData {
        CriticalData {
            windows: crate::policy::dagger::tests::sample_windows(),
            expert: drfsearch_sim::augment::BehaviourSet::builtin()
                .get("drf-only")
                .expect("builtin"),
            datasets: vec![DatasetFingerprint {
                name: "sample".to_string(),
                sha256: "b".repeat(64),
                scenes: 1,
            }],
        }
    }

    fn dagger(fraction: f64, iterations: u64, ramp: u64) -> TrainConfig {
        TrainConfig {
            augmentation_mode: AugmentationMode::Dagger,
            augmented_ramp: ramp,
            ..quick(fraction, iterations)
        }
    }

    #[test]
    fn dagger_fine_tuning_twice_gives_the_same_weights_and_resumes_exactly() {
        let tmp = tempfile::tempdir().expect("tmp");
        let model = ModelConfig::preset(Preset::Small, HeadKind::Spline);
        let cpu = Device::Cpu;
        let cfg = dagger(0.5, 3, 1);
        let (original, _) = split_windows(&cfg);
        let parent_dir = tmp.path().join("parent");
        Trainer::new(&model, &quick(0.0, 1), original.clone(), vec![], &cpu)
            .expect("parent")
            .save(&parent_dir)
            .expect("save parent");
        let data = || TrainingData {
            windows: original.clone(),
            augmented: None,
            critical: Some(critical_data()),
        };
        let critical_states = std::cell::Cell::new(0);
        let run = |cfg: &TrainConfig, data: TrainingData, out: &str| -> Manifest {
            let mut t =
                Trainer::fine_tune(&parent_dir, cfg, data, vec![], &cpu).expect("fine-tune");
            while t.iteration() < cfg.iterations {
                let s = t.step().expect("step");
                assert!(s.loss.is_finite() && s.critical_loss.is_finite());
                critical_states.set(critical_states.get() + s.critical_states);
            }
            t.save(&tmp.path().join(out)).expect("save")
        };
        let a = run(&cfg, data(), "a");
        let b = run(&cfg, data(), "b");
        assert_eq!(
            a.weights_sha256, b.weights_sha256,
            "same inputs, same weights"
        );
        assert!(
            critical_states.get() > 0,
            "the critical windows were trained on"
        );
        let info = a.augmentation.clone().expect("augmentation recorded");
        assert_eq!(info.mode, AugmentationMode::Dagger);
        assert_eq!((info.fraction, info.ramp), (0.5, 1));
        assert_eq!(info.behaviour.as_deref(), Some("drf-only"));
        let critical = info.critical.expect("critical windows recorded");
        assert_eq!(critical.windows, 3);
        assert_eq!(critical.sha256, critical_data().fingerprint());
        assert_eq!(
            a.training.as_ref().map(|t| t.augmentation_mode),
            Some(AugmentationMode::Dagger)
        );
        // The critical windows do enter the batches.
        let plain = run(&quick(0.0, 3), original.clone().into(), "plain");
        assert_ne!(plain.weights_sha256, a.weights_sha256);

        // Two iterations, then a resume: the same weights; other critical windows are refused.
        let mut t = Trainer::fine_tune(&parent_dir, &cfg, data(), vec![], &cpu).expect("ft");
        t.step().expect("step");
        t.step().expect("step");
        let half = tmp.path().join("half");
        t.save(&half).expect("save");
        let mut r = Trainer::resume(&half, Some(&cfg), data(), vec![], &cpu).expect("resume");
        r.step().expect("step");
        let resumed = r.save(&tmp.path().join("resumed")).expect("save");
        assert_eq!(resumed.weights_sha256, a.weights_sha256, "resume is exact");
        let mut fewer = critical_data();
        fewer.windows.pop();
        let other = TrainingData {
            critical: Some(fewer),
            ..data()
        };
        let err =
            Trainer::resume(&half, Some(&cfg), other, vec![], &cpu).expect_err("other windows");
        assert!(matches!(err, Error::Mismatch { .. }), "{err}");
    }

    #[test]
    fn the_mode_must_match_the_data_given() {
        let model = ModelConfig::preset(Preset::Small, HeadKind::Spline);
        let cpu = Device::Cpu;
        let (original, augmented) = split_windows(&quick(0.5, 1));
        let field_of = |r: Result<Trainer, Error>| match r {
            Err(Error::InvalidConfig { field, .. }) => field,
            Err(other) => panic!("expected InvalidConfig, got {other}"),
            Ok(_) => panic!("expected an error"),
        };
        let critical = TrainingData {
            windows: original.clone(),
            augmented: None,
            critical: Some(critical_data()),
        };
        // Critical windows in replayed-demonstration mode, demonstrations in DAgger mode.
        assert_eq!(
            field_of(Trainer::new(
                &model,
                &quick(0.5, 1),
                critical.clone(),
                vec![],
                &cpu
            )),
            "augmentation_mode"
        );
        let demos = TrainingData {
            windows: original.clone(),
            augmented: Some(augmented_data(augmented, "assertive")),
            critical: None,
        };
        assert_eq!(
            field_of(Trainer::new(
                &model,
                &dagger(0.5, 1, 0),
                demos,
                vec![],
                &cpu
            )),
            "augmentation_mode"
        );
        // DAgger with no critical window, and critical windows a fraction of 0 would ignore.
        assert_eq!(
            field_of(Trainer::new(
                &model,
                &dagger(0.5, 1, 0),
                original,
                vec![],
                &cpu
            )),
            "augmented_fraction"
        );
        assert_eq!(
            field_of(Trainer::new(
                &model,
                &dagger(0.0, 1, 0),
                critical,
                vec![],
                &cpu
            )),
            "augmented_fraction"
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
            critical: None,
        };
        let err = Trainer::new(&model, &quick(0.5, 1), empty, vec![], &cpu)
            .expect_err("empty augmented pool");
        assert_eq!(field_of(err), "augmented_fraction");
        // Augmented windows that a fraction of 0 would silently ignore.
        let unused = TrainingData {
            windows: original,
            augmented: Some(augmented_data(augmented, "assertive")),
            critical: None,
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
            ..TrainConfig::default()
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
            critical: None,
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
                mode: AugmentationMode::Demonstrations,
                ramp: 0,
                critical: None,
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
