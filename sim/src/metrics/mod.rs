//! Closed-loop metrics with the semantics of Lyft's l5kit closed-loop evaluator.
//!
//! [`evaluate`] reads one [`Rollout`] against its [`Scenario`] and produces per-frame series
//! (displacement, distance to the reference trajectory, speed difference, collisions), the
//! verdict of every validator with the frame where it first fails, and the l5kit
//! "intervention" view in which only the earliest failure counts, and beside l5kit's collision
//! sides nuPlan's classification of every collision into whether the ego could have avoided it
//! (`at_fault`). Keeping the raw series lets callers re-threshold without re-running;
//! [`Summary`] aggregates many scenarios into the seed paper's Table 1 counts.

mod at_fault;
mod collision;
pub mod stats;
mod summary;

pub use at_fault::{AtFaultConfig, CollisionCategory, Contact, Corridor, classify};
pub use collision::{CollisionEvent, detect_collision};
pub use summary::{CategoryCounts, Summary};

use serde::{Deserialize, Serialize};

use crate::DT;
use crate::drf::{AggressiveDrivingConfig, FieldParams, ego_risk, steering_between};
use crate::rollout::{Rollout, Worlds};
use crate::scenario::Scenario;
use crate::scene::{AgentState, ego_box};

/// Thresholds of the validators (l5kit's defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MetricsConfig {
    /// Displacement from the logged ego position above which imitation fails (m).
    pub max_displacement: f64,
    /// Distance to the logged trajectory above which the ego is "off-road" (m).
    pub max_distance_to_reference: f64,
    /// Fraction of the simulated frames, from the start, checked against the reference.
    pub reference_fraction: f64,
    /// Simulated minus logged speed beyond which the ego is passive / aggressive (m/s).
    pub speed_margin: f64,
    /// How long the speed difference must stay beyond the margin to fail (s).
    pub speed_violation_s: f64,
    /// Compute the ego's DRF perceived risk per frame and the aggressive-driving flag.
    pub ego_risk: bool,
    /// The ego's risk field (DRF.md section 5).
    pub risk_field: FieldParams,
    /// When an unroll counts as aggressive driving.
    pub aggressive_driving: AggressiveDrivingConfig,
    /// nuPlan's at-fault classification of collisions.
    pub at_fault: AtFaultConfig,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        Self {
            max_displacement: 30.0,
            max_distance_to_reference: 4.0,
            reference_fraction: 0.8,
            speed_margin: 5.0,
            speed_violation_s: 2.3,
            ego_risk: true,
            risk_field: FieldParams::ego_default(),
            aggressive_driving: AggressiveDrivingConfig::default(),
            at_fault: AtFaultConfig::default(),
        }
    }
}

/// The validators. The first five can be interventions; the speed validators only report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Validator {
    Displacement,
    DistanceToReference,
    CollisionFront,
    CollisionRear,
    CollisionSide,
    PassiveEgo,
    AggressiveEgo,
}

impl Validator {
    pub const ALL: [Validator; 7] = [
        Validator::Displacement,
        Validator::DistanceToReference,
        Validator::CollisionFront,
        Validator::CollisionRear,
        Validator::CollisionSide,
        Validator::PassiveEgo,
        Validator::AggressiveEgo,
    ];

    /// Whether l5kit's intervention processing considers this validator.
    pub fn is_intervention(&self) -> bool {
        !matches!(self, Validator::PassiveEgo | Validator::AggressiveEgo)
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            Validator::Displacement => "displacement_error_l2",
            Validator::DistanceToReference => "distance_to_reference_trajectory",
            Validator::CollisionFront => "collision_front",
            Validator::CollisionRear => "collision_rear",
            Validator::CollisionSide => "collision_side",
            Validator::PassiveEgo => "passive_ego",
            Validator::AggressiveEgo => "aggressive_ego",
        }
    }
}

/// A validator failing at a frame (step index, 0 = start).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Failure {
    pub validator: Validator,
    pub frame: usize,
}

/// Everything measured about one unroll.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub steps: usize,
    /// Per frame `0..=steps`: the first agent (dataset order) hitting the ego, if any.
    pub collisions: Vec<Option<CollisionEvent>>,
    /// Per frame `0..=steps`: distance between simulated and logged ego positions (m).
    pub displacement_error: Vec<f64>,
    /// For the first `reference_fraction` of the frames: minimum distance from the simulated
    /// ego to any logged ego position of the window (m).
    pub distance_to_reference: Vec<f64>,
    /// Per frame `0..=steps`: simulated minus logged ego speed (m/s); 0 at frame 0.
    pub speed_difference: Vec<f64>,
    /// Every validator that fails, with the frame where it first does, in [`Validator`] order.
    pub failures: Vec<Failure>,
    /// The l5kit intervention: the earliest failing intervention validator (ties in
    /// [`Validator`] order); the other failures are reset.
    pub intervention: Option<Failure>,
    /// Distance the ego drove over the whole unroll (m).
    pub driven_distance: f64,
    /// Distance driven before the intervention, or the whole distance without one (m).
    pub driven_distance_before_intervention: f64,
    /// Per frame `0..=steps`: the ego's DRF perceived risk, when computed (empty otherwise).
    pub ego_risk: Vec<f64>,
    /// Whether the ego's risk marks this unroll as aggressive driving (false when not computed).
    pub aggressive_driving: bool,
    /// Every other track the ego's box met, once, classified at its first contact (nuPlan's
    /// rule), in frame order (dataset order within a frame).
    #[serde(default)]
    pub contacts: Vec<Contact>,
}

impl Metrics {
    /// The first collision of each kind, in frame order.
    pub fn first_collision(&self, kind: crate::geometry::CollisionKind) -> Option<&CollisionEvent> {
        self.collisions.iter().flatten().find(|c| c.kind == kind)
    }

    /// The first collision of any kind.
    pub fn first_any_collision(&self) -> Option<&CollisionEvent> {
        self.collisions.iter().flatten().next()
    }

    /// Whether some collision is the ego's fault (nuPlan's `no_ego_at_fault_collisions` fails).
    pub fn at_fault(&self) -> bool {
        self.contacts.iter().any(Contact::at_fault)
    }

    /// How many tracks the ego collided with by its fault (nuPlan's
    /// `number_of_all_at_fault_collisions`).
    pub fn at_fault_collisions(&self) -> usize {
        self.contacts.iter().filter(|c| c.at_fault()).count()
    }

    /// Whether some collision falls in `category`.
    pub fn has_category(&self, category: CollisionCategory) -> bool {
        self.contacts.iter().any(|c| c.category == category)
    }

    /// Whether a validator fails in the raw (not intervention-processed) view.
    pub fn fails(&self, v: Validator) -> bool {
        self.failures.iter().any(|f| f.validator == v)
    }

    /// The failures that remain after intervention processing: the intervention itself plus
    /// the speed validators, which l5kit does not reset.
    pub fn processed_failures(&self) -> Vec<Failure> {
        let mut out: Vec<Failure> = self.intervention.into_iter().collect();
        out.extend(
            self.failures
                .iter()
                .filter(|f| !f.validator.is_intervention())
                .copied(),
        );
        out
    }

    /// Number of accidents for the search cost: one per distinct agent the ego collided with
    /// (a replayed agent that drives through the ego sweeps several collision kinds but is one
    /// accident), plus one if the ego went off-road.
    pub fn accidents(&self) -> usize {
        let mut hit: Vec<crate::ids::TrackId> = self
            .collisions
            .iter()
            .flatten()
            .map(|c| c.track_id)
            .collect();
        hit.sort_unstable();
        hit.dedup();
        hit.len() + usize::from(self.fails(Validator::DistanceToReference))
    }

    pub fn max_displacement(&self) -> f64 {
        self.displacement_error.iter().copied().fold(0.0, f64::max)
    }

    pub fn mean_displacement(&self) -> f64 {
        if self.displacement_error.is_empty() {
            0.0
        } else {
            self.displacement_error.iter().sum::<f64>() / self.displacement_error.len() as f64
        }
    }

    pub fn max_distance_to_reference(&self) -> f64 {
        self.distance_to_reference
            .iter()
            .copied()
            .fold(0.0, f64::max)
    }
}

/// Frames needed for a speed violation of `seconds` (2.3 s -> 23 frames at 10 Hz).
fn violation_frames(seconds: f64) -> usize {
    ((seconds / DT).round() as usize).max(1)
}

/// First frame at which `bad` has held for `need` consecutive frames.
fn first_sustained(series: &[f64], need: usize, bad: impl Fn(f64) -> bool) -> Option<usize> {
    let mut run = 0;
    for (i, &v) in series.iter().enumerate() {
        run = if bad(v) { run + 1 } else { 0 };
        if run >= need {
            return Some(i);
        }
    }
    None
}

/// Measures one unroll against its scenario.
pub fn evaluate(scenario: &Scenario, rollout: &Rollout, cfg: &MetricsConfig) -> Metrics {
    let steps = rollout.steps.min(rollout.ego.len().saturating_sub(1));
    let mut others = Vec::new();
    evaluate_from(
        scenario,
        rollout,
        cfg,
        &mut |t| frame_contacts(scenario, rollout, t),
        &mut |t| ego_risk_at(scenario, rollout, steps, t, &cfg.risk_field, &mut others),
    )
}

/// [`evaluate`] of every rollout of one unroll of `scenario`, each frame's collision and ego
/// risk computed once per distinct world ([`Worlds`]): instances that shared their world up to
/// frame `t` (or `t + 1`, which the risk's steering reads) share that frame's value, so the
/// results are [`evaluate`]'s bits for each rollout.
pub fn evaluate_unroll(
    scenario: &Scenario,
    rollouts: &[Rollout],
    worlds: &Worlds,
    cfg: &MetricsConfig,
) -> Vec<Metrics> {
    let n = rollouts.len();
    let frames = rollouts.iter().map(|r| r.ego.len()).max().unwrap_or(0);
    let mut hits: Vec<Option<Vec<AgentState>>> = vec![None; frames * n];
    let mut risks: Vec<Option<f64>> = vec![None; frames * n];
    let mut others = Vec::new();
    rollouts
        .iter()
        .enumerate()
        .map(|(i, rollout)| {
            let steps = rollout.steps.min(rollout.ego.len().saturating_sub(1));
            evaluate_from(
                scenario,
                rollout,
                cfg,
                &mut |t| {
                    let w = worlds.at(t, i);
                    hits[t * n + w]
                        .get_or_insert_with(|| frame_contacts(scenario, &rollouts[w], t))
                        .clone()
                },
                &mut |t| {
                    // Frame t's risk reads the pose at t + 1 (the steering) except at the end.
                    let f = if t < steps { t + 1 } else { t };
                    let w = worlds.at(f, i);
                    *risks[t * n + w].get_or_insert_with(|| {
                        ego_risk_at(
                            scenario,
                            &rollouts[w],
                            steps,
                            t,
                            &cfg.risk_field,
                            &mut others,
                        )
                    })
                },
            )
        })
        .collect()
}

/// The agents (dataset order) whose boxes meet the ego's at frame `t`; the first is l5kit's
/// collision.
fn frame_contacts(scenario: &Scenario, rollout: &Rollout, t: usize) -> Vec<AgentState> {
    let ego = ego_box(&rollout.ego[t]);
    let mut hit = Vec::new();
    rollout.for_each_agent(scenario, t, |a, _| {
        if collision::touches(&ego, a) {
            hit.push(*a);
        }
    });
    hit
}

/// [`evaluate`] with the agents touching the ego at each frame from `contacts_at` and the ego's
/// risk at each frame from `risk_at` (the latter only when `cfg.ego_risk`).
fn evaluate_from(
    scenario: &Scenario,
    rollout: &Rollout,
    cfg: &MetricsConfig,
    contacts_at: &mut dyn FnMut(usize) -> Vec<AgentState>,
    risk_at: &mut dyn FnMut(usize) -> f64,
) -> Metrics {
    let steps = rollout.steps.min(rollout.ego.len().saturating_sub(1));
    let n = steps + 1;
    let logged: Vec<_> = (0..n).map(|t| scenario.frame(t).ego).collect();

    let touching: Vec<Vec<AgentState>> = (0..n).map(&mut *contacts_at).collect();
    let collisions: Vec<Option<CollisionEvent>> = touching
        .iter()
        .enumerate()
        .map(|(t, agents)| {
            agents
                .first()
                .map(|a| collision::event_of(&ego_box(&rollout.ego[t]), a, t))
        })
        .collect();
    let contacts = at_fault::contacts(scenario, &rollout.ego[..n], &touching, &cfg.at_fault);

    let displacement_error: Vec<f64> = (0..n)
        .map(|t| (rollout.ego[t].position() - logged[t].position()).norm())
        .collect();

    let ref_frames = ((n as f64) * cfg.reference_fraction) as usize;
    let distance_to_reference: Vec<f64> = (0..ref_frames.min(n))
        .map(|t| {
            let p = rollout.ego[t].position();
            logged
                .iter()
                .map(|l| (l.position() - p).norm_squared())
                .fold(f64::INFINITY, f64::min)
                .sqrt()
        })
        .collect();

    let mut speed_difference = vec![0.0; n];
    for t in 1..n {
        let sim = (rollout.ego[t].position() - rollout.ego[t - 1].position()).norm() / DT;
        let log = (logged[t].position() - logged[t - 1].position()).norm() / DT;
        speed_difference[t] = sim - log;
    }

    let mut failures = Vec::new();
    let mut push = |validator, frame: Option<usize>| {
        if let Some(frame) = frame {
            failures.push(Failure { validator, frame });
        }
    };
    push(
        Validator::Displacement,
        displacement_error
            .iter()
            .position(|&d| d > cfg.max_displacement),
    );
    push(
        Validator::DistanceToReference,
        distance_to_reference
            .iter()
            .position(|&d| d > cfg.max_distance_to_reference),
    );
    for (v, kind) in [
        (
            Validator::CollisionFront,
            crate::geometry::CollisionKind::Front,
        ),
        (
            Validator::CollisionRear,
            crate::geometry::CollisionKind::Rear,
        ),
        (
            Validator::CollisionSide,
            crate::geometry::CollisionKind::Side,
        ),
    ] {
        push(
            v,
            collisions
                .iter()
                .position(|c| c.is_some_and(|c| c.kind == kind)),
        );
    }
    let need = violation_frames(cfg.speed_violation_s);
    push(
        Validator::PassiveEgo,
        first_sustained(&speed_difference, need, |d| d < -cfg.speed_margin),
    );
    push(
        Validator::AggressiveEgo,
        first_sustained(&speed_difference, need, |d| d > cfg.speed_margin),
    );

    // Earliest frame wins; `min_by_key` keeps the first of equal keys, i.e. Validator order.
    let intervention = failures
        .iter()
        .filter(|f| f.validator.is_intervention())
        .min_by_key(|f| f.frame)
        .copied();

    let step_len = |t: usize| (rollout.ego[t].position() - rollout.ego[t - 1].position()).norm();
    let driven_distance: f64 = (1..n).map(step_len).sum();
    let driven_distance_before_intervention = match intervention {
        Some(f) => (1..=f.frame.min(steps)).map(step_len).sum(),
        None => driven_distance,
    };

    let (ego_risk, aggressive_driving) = if cfg.ego_risk {
        let risks: Vec<f64> = (0..=steps).map(&mut *risk_at).collect();
        // Frame 0 is the logged start state: only simulated frames vote.
        let flag = cfg
            .aggressive_driving
            .is_aggressive(risks.iter().skip(1).copied());
        (risks, flag)
    } else {
        (Vec::new(), false)
    };

    Metrics {
        steps,
        collisions,
        displacement_error,
        distance_to_reference,
        speed_difference,
        failures,
        intervention,
        driven_distance,
        driven_distance_before_intervention,
        ego_risk,
        aggressive_driving,
        contacts,
    }
}

/// The ego's perceived risk at frame `t` of `0..=steps`: speed from the last displacement (the
/// logged speed at frame 0), steering from the arc to the next pose (the previous one at the
/// last frame). `others` is scratch space.
fn ego_risk_at(
    scenario: &Scenario,
    rollout: &Rollout,
    steps: usize,
    t: usize,
    field: &FieldParams,
    others: &mut Vec<AgentState>,
) -> f64 {
    let ego = &rollout.ego;
    let speed = if t == 0 {
        scenario.frame(0).ego_speed
    } else {
        (ego[t].position() - ego[t - 1].position()).norm() / DT
    };
    let steering = if t < steps {
        steering_between(&ego[t], &ego[t + 1], field.wheelbase)
    } else if t > 0 {
        steering_between(&ego[t - 1], &ego[t], field.wheelbase)
    } else {
        0.0
    };
    others.clear();
    rollout.for_each_agent(scenario, t, |a, _| others.push(*a));
    ego_risk(ego[t], speed, steering, others.iter(), field)
}

#[cfg(test)]
mod tests;
