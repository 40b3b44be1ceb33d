//! The closed-loop rollout engine.
//!
//! A batch of instances (a scenario plus the traffic model that drives some of its agents) is
//! stepped in lockstep: at every step the engine shows the policy one [`StepView`] per live
//! instance and gets one [`EgoAction`] each (one batched forward pass for a neural policy), lets
//! each traffic model move its agents from the same state, and advances. Agents that no model
//! controls replay their log. The engine records the ego's poses and the controlled agents'
//! states; everything else about the unroll can be read back from the scenario, which is what
//! [`crate::metrics`] does.
//!
//! Updates are simultaneous: both the ego and the agents see the state at step `t` when they
//! decide step `t + 1`, so the order of instances or agents never changes a result.

pub mod policy;
pub mod traffic;

pub use policy::{EgoAction, EgoPolicy, PolicyError, ScriptedEgo};
pub use traffic::{LogReplay, TrafficModel};

use serde::{Deserialize, Serialize};

use crate::DT;
use crate::geometry::Pose2;
use crate::ids::TrackId;
use crate::scenario::Scenario;
use crate::scene::AgentState;

/// What a policy or traffic model sees of one instance at one step.
#[derive(Debug, Clone, Copy)]
pub struct StepView<'a> {
    pub scenario: &'a Scenario,
    /// The current step, `0..steps`.
    pub step: usize,
    /// Simulated ego poses for steps `0..=step`.
    pub ego: &'a [Pose2],
    /// Every agent at this step in dataset order, controlled ones at their simulated state.
    pub agents: &'a [AgentState],
    /// Tracks whose states are simulated.
    pub controlled: &'a [TrackId],
    /// Simulated states of the controlled tracks for steps `0..=step`, `controlled.len()` per
    /// step.
    controlled_history: &'a [AgentState],
}

impl<'a> StepView<'a> {
    /// The ego's current pose.
    #[inline]
    pub fn ego_pose(&self) -> Pose2 {
        self.ego[self.step]
    }

    /// The ego's pose `k` steps ago; before step 0 the logged history (clamped to what the
    /// scenario kept).
    pub fn ego_past(&self, k: usize) -> Pose2 {
        let t = self.step as isize - k as isize;
        if t >= 0 {
            self.ego[t as usize]
        } else {
            self.scenario.logged_ego(t)
        }
    }

    /// The ego's current speed (m/s) from its last displacement; at step 0 the logged speed.
    pub fn ego_speed(&self) -> f64 {
        if self.step == 0 {
            self.scenario.frame(0).ego_speed
        } else {
            (self.ego[self.step].position() - self.ego[self.step - 1].position()).norm() / DT
        }
    }

    /// Visits every agent present `k` steps ago, in dataset order, controlled tracks at their
    /// simulated states. Before step 0 everything is logged. Nothing is visited when the
    /// scenario did not keep that frame.
    pub fn for_each_agent_past(&self, k: usize, mut f: impl FnMut(&AgentState)) {
        if k == 0 {
            self.agents.iter().for_each(f);
            return;
        }
        let t = self.step as isize - k as isize;
        let Some(frame) = self.scenario.logged(t) else {
            return;
        };
        if t < 0 || self.controlled.is_empty() {
            frame.agents.iter().for_each(f);
            return;
        }
        let m = self.controlled.len();
        let sim = &self.controlled_history[t as usize * m..(t as usize + 1) * m];
        for_each_merged(&frame.agents, self.controlled, sim, |a, _| f(a));
    }
}

/// Visits the agents of a logged frame in dataset order with the controlled tracks at their
/// simulated states (`sim[i]` is the state of `controlled[i]`), then any controlled track the
/// frame lacks. The one place that decides what "every agent at this step" means.
fn for_each_merged(
    logged: &[AgentState],
    controlled: &[TrackId],
    sim: &[AgentState],
    mut f: impl FnMut(&AgentState, bool),
) {
    if controlled.is_empty() {
        logged.iter().for_each(|a| f(a, false));
        return;
    }
    let mut found = 0;
    for a in logged {
        match controlled.iter().position(|id| *id == a.track_id) {
            Some(i) => {
                found += 1;
                f(&sim[i], true)
            }
            None => f(a, false),
        }
    }
    // Selection only controls tracks present in every frame, so this is the rare path.
    if found < controlled.len() {
        for (id, s) in controlled.iter().zip(sim) {
            if !logged.iter().any(|a| a.track_id == *id) {
                f(s, true);
            }
        }
    }
}

/// One instance of a batch: a scenario and the model that drives its non-replayed agents.
pub struct Instance<'a> {
    pub scenario: &'a Scenario,
    pub traffic: Box<dyn TrafficModel + 'a>,
}

impl std::fmt::Debug for Instance<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Instance")
            .field("scene", &self.scenario.scene_index)
            .field("start_frame", &self.scenario.start_frame)
            .field("controlled", &self.traffic.controlled())
            .finish()
    }
}

impl<'a> Instance<'a> {
    pub fn new(scenario: &'a Scenario, traffic: impl TrafficModel + 'a) -> Self {
        Self {
            scenario,
            traffic: Box::new(traffic),
        }
    }

    /// The scenario with every agent replaying its log.
    pub fn log_replay(scenario: &'a Scenario) -> Self {
        Self::new(scenario, LogReplay)
    }
}

/// The record of one unroll.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rollout {
    pub scene_index: usize,
    pub start_frame: usize,
    pub steps: usize,
    /// Ego poses for steps `0..=steps` (step 0 is the logged start pose).
    pub ego: Vec<Pose2>,
    /// Tracks whose states were simulated.
    pub controlled: Vec<TrackId>,
    /// Their states, `controlled.len()` per step for steps `0..=steps`.
    pub controlled_states: Vec<AgentState>,
}

impl Rollout {
    /// The controlled agents' states at step `t`.
    pub fn controlled_at(&self, t: usize) -> &[AgentState] {
        let m = self.controlled.len();
        &self.controlled_states[t * m..(t + 1) * m]
    }

    /// Visits every agent at step `t` in dataset order, controlled tracks at their simulated
    /// states (tracks missing from the logged frame are visited last).
    pub fn for_each_agent(&self, scenario: &Scenario, t: usize, f: impl FnMut(&AgentState, bool)) {
        for_each_merged(
            &scenario.frame(t).agents,
            &self.controlled,
            self.controlled_at(t),
            f,
        );
    }
}

/// Why an unroll could not run.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("scene {scene}: controlled track {track} is not in the start frame {frame}")]
    MissingTrack {
        scene: usize,
        frame: usize,
        track: TrackId,
    },
    #[error("scene {scene}: the ego policy produced a non-finite pose at step {step}")]
    NonFiniteEgo { scene: usize, step: usize },
}

/// Per-instance working state of the engine.
struct Live {
    ego: Vec<Pose2>,
    controlled: Vec<TrackId>,
    history: Vec<AgentState>,
    merged: Vec<AgentState>,
}

/// Unrolls every instance to the end of its scenario against `policy`, in lockstep, and
/// returns one [`Rollout`] per instance in input order.
pub fn unroll(
    instances: &mut [Instance<'_>],
    policy: &dyn EgoPolicy,
) -> Result<Vec<Rollout>, RolloutError> {
    let mut live = Vec::with_capacity(instances.len());
    for inst in instances.iter() {
        let sc = inst.scenario;
        let controlled = inst.traffic.controlled().to_vec();
        let start = sc.frame(0);
        let mut history = Vec::with_capacity((sc.steps + 1) * controlled.len());
        for id in &controlled {
            let a = start.agents.iter().find(|a| a.track_id == *id).ok_or(
                RolloutError::MissingTrack {
                    scene: sc.scene_index,
                    frame: sc.start_frame,
                    track: *id,
                },
            )?;
            history.push(*a);
        }
        let mut ego = Vec::with_capacity(sc.steps + 1);
        ego.push(start.ego);
        live.push(Live {
            ego,
            controlled,
            history,
            merged: Vec::new(),
        });
    }
    // Scratch buffers for the controlled agents' next states, reused every step.
    let mut nexts: Vec<Vec<AgentState>> = live
        .iter()
        .map(|l| Vec::with_capacity(l.controlled.len()))
        .collect();
    let max_steps = instances
        .iter()
        .map(|i| i.scenario.steps)
        .max()
        .unwrap_or(0);
    let mut actions: Vec<EgoAction> = Vec::with_capacity(instances.len());
    let mut active: Vec<usize> = Vec::with_capacity(instances.len());
    for t in 0..max_steps {
        active.clear();
        active.extend((0..instances.len()).filter(|&i| t < instances[i].scenario.steps));
        // Merge the controlled agents' current states into this step's logged frame.
        for &i in &active {
            let l = &mut live[i];
            let m = l.controlled.len();
            if m == 0 {
                continue;
            }
            let frame = instances[i].scenario.frame(t);
            let Live {
                controlled,
                history,
                merged,
                ..
            } = l;
            merged.clear();
            for_each_merged(
                &frame.agents,
                controlled,
                &history[t * m..(t + 1) * m],
                |a, _| merged.push(*a),
            );
        }
        let views: Vec<StepView<'_>> = active
            .iter()
            .map(|&i| {
                let l = &live[i];
                let sc = instances[i].scenario;
                StepView {
                    scenario: sc,
                    step: t,
                    ego: &l.ego,
                    agents: if l.controlled.is_empty() {
                        &sc.frame(t).agents
                    } else {
                        &l.merged
                    },
                    controlled: &l.controlled,
                    controlled_history: &l.history,
                }
            })
            .collect();
        actions.clear();
        actions.resize(views.len(), EgoAction::Relative(Pose2::default()));
        policy.plan(&views, &mut actions)?;
        // Traffic models decide from the same state the policy saw.
        for (v, &i) in views.iter().zip(&active) {
            let l = &live[i];
            let m = l.controlled.len();
            if m > 0 {
                let cur = &l.history[t * m..(t + 1) * m];
                let next = &mut nexts[i];
                next.clear();
                next.extend_from_slice(cur);
                instances[i].traffic.step(v, cur, next);
            }
        }
        drop(views);
        for (&i, action) in active.iter().zip(&actions) {
            let l = &mut live[i];
            let cur = l.ego[t];
            let pose = match action {
                EgoAction::Relative(d) => cur.compose(d),
                EgoAction::Absolute(p) => *p,
            };
            if !pose.is_finite() {
                return Err(RolloutError::NonFiniteEgo {
                    scene: instances[i].scenario.scene_index,
                    step: t,
                });
            }
            l.ego.push(pose);
            l.history.extend_from_slice(&nexts[i]);
        }
    }
    Ok(instances
        .iter()
        .zip(live)
        .map(|(inst, l)| Rollout {
            scene_index: inst.scenario.scene_index,
            start_frame: inst.scenario.start_frame,
            steps: inst.scenario.steps,
            ego: l.ego,
            controlled: l.controlled,
            controlled_states: l.history,
        })
        .collect())
}
