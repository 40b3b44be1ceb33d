//! The DRF ego as an expert queried from the states a policy reaches (DAgger): the policy
//! drives a critical scenario (the pick's DRF agents reacting live, every other agent on its
//! log), and from each state it visits the DRF-controlled ego shows what it would do next, in
//! the same traffic.
//!
//! Replayed demonstrations ([`super::demo`]) show the expert's states only; a policy that
//! drifts from them into states the expert never visited (closer to a braking lead, later to
//! react) has no example there. Querying the expert from the policy's own states is the remedy
//! of DAgger (Ross et al. 2011), and training in the critical traffic itself is what the
//! approaches that do improve their policies (KING, CAT) have in common.
//!
//! A query from step `t` is exact: the window is unrolled again with the ego on the policy's
//! poses up to `t` (the DRF agents react to them exactly as they did, bit for bit, since the
//! traffic is a deterministic function of the ego's poses), then the expert drives `horizon`
//! steps on from there with the same traffic reacting to it. When the policy is the expert
//! itself, every query therefore continues the expert's own unroll (tested).

use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use crate::drf::{BinaryPalette, DrfParams, DrfTraffic, DrfTrafficError, RiskSamples};
use crate::geometry::Pose2;
use crate::ids::TrackId;
use crate::metrics::detect_collision;
use crate::rollout::{
    self, EgoAction, EgoPolicy, Instance, PolicyError, Rollout, RolloutError, Sharing, StepView,
};
use crate::scenario::Scenario;
use crate::scene::{AgentState, ego_box};

use super::ego::DrfEgo;
use super::pick::{CriticalPick, ResolvedPick};

/// A critical scenario ready to be driven: the window the search unrolled, its DRF agents and
/// their parameters under the pick's combination.
#[derive(Debug, Clone, PartialEq)]
pub struct CriticalWindow {
    pub scenario: Scenario,
    pub agents: Vec<TrackId>,
    /// `params[i]` drives `agents[i]`.
    pub params: Vec<DrfParams>,
}

/// Why expert queries could not run.
#[derive(Debug, thiserror::Error)]
pub enum DaggerError {
    #[error("scene {scene} frame {start}: {cause}")]
    Traffic {
        scene: usize,
        start: usize,
        cause: DrfTrafficError,
    },
    #[error("scene {scene} frame {start}: {cause}")]
    Rollout {
        scene: usize,
        start: usize,
        cause: RolloutError,
    },
    #[error(
        "scene {scene} frame {start}: a query from step {step} needs {needed} steps, the window \
         keeps frames for {available}"
    )]
    TooShort {
        scene: usize,
        start: usize,
        step: usize,
        needed: usize,
        available: usize,
    },
    #[error("query steps must be strictly increasing and covered by the driven poses: {0}")]
    Steps(String),
}

impl CriticalWindow {
    /// The pick's window with its agents under `palette` (the search's behaviours).
    pub fn from_pick(pick: &CriticalPick, resolved: ResolvedPick, palette: &BinaryPalette) -> Self {
        let params = palette.assign(pick.combination, resolved.agents.len());
        Self {
            scenario: resolved.scenario,
            agents: resolved.agents,
            params,
        }
    }

    /// The critical traffic of `scenario` (this window, possibly with another step count).
    pub fn traffic(&self, scenario: &Scenario) -> Result<DrfTraffic, DaggerError> {
        DrfTraffic::new(scenario, &self.agents, &self.params).map_err(|cause| {
            DaggerError::Traffic {
                scene: self.scenario.scene_index,
                start: self.scenario.start_frame,
                cause,
            }
        })
    }

    /// The window as a rollout instance: the critical traffic, every other agent on its log.
    pub fn instance(&self) -> Result<Instance<'_>, DaggerError> {
        Ok(Instance::new(&self.scenario, self.traffic(&self.scenario)?))
    }

    /// The most steps the window's frames allow (its own steps plus the kept future).
    pub fn max_steps(&self) -> usize {
        self.scenario.steps + self.scenario.future_len()
    }

    fn rollout_error(&self, cause: RolloutError) -> DaggerError {
        DaggerError::Rollout {
            scene: self.scenario.scene_index,
            start: self.scenario.start_frame,
            cause,
        }
    }
}

/// The first step at which the ego of `rollout` touches any agent of `scenario`.
pub fn first_collision_step(scenario: &Scenario, rollout: &Rollout) -> Option<usize> {
    let mut agents: Vec<AgentState> = Vec::new();
    (0..rollout.ego.len()).find(|&t| {
        agents.clear();
        rollout.for_each_agent(scenario, t, |a, _| agents.push(*a));
        detect_collision(&ego_box(&rollout.ego[t]), &agents, t).is_some()
    })
}

/// What the expert did from one visited state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExpertQuery {
    /// The step queried from.
    pub step: usize,
    /// The policy's pose there (the drifted frame the targets are expressed in).
    pub from: Pose2,
    /// The expert's poses at steps `step + 1 ..= step + horizon` (world frame).
    pub poses: Vec<Pose2>,
}

/// The policy of the query unrolls: instance `k` replays `driven` up to step `at[k]`, shows
/// that state to `on_state`, then lets the expert drive.
struct ReplayThenExpert<'a, F> {
    driven: &'a [Pose2],
    at: &'a [usize],
    expert: &'a DrfEgo,
    on_state: Mutex<F>,
}

impl<F: FnMut(usize, &StepView<'_>) + Send> EgoPolicy for ReplayThenExpert<'_, F> {
    fn name(&self) -> String {
        format!("replay-then-{}", EgoPolicy::name(self.expert))
    }

    fn plan(&self, batch: &[StepView<'_>], actions: &mut [EgoAction]) -> Result<(), PolicyError> {
        let mut samples = RiskSamples::new();
        let mut on_state = self.on_state.lock().unwrap_or_else(|e| e.into_inner());
        for (view, action) in batch.iter().zip(actions.iter_mut()) {
            // Unrolled without sharing, so the world's instance is the instance itself.
            let k = view.world.instance;
            let t = self.at[k];
            *action = if view.step < t {
                EgoAction::Absolute(self.driven[view.step + 1])
            } else {
                if view.step == t {
                    on_state(k, view);
                }
                EgoAction::Absolute(self.expert.step(view, &mut samples).pose)
            };
        }
        Ok(())
    }
}

/// Queries `expert` from the states of `window` that the poses `driven` (a policy's ego poses
/// from step 0, as its unroll in the window's critical traffic recorded them) reach at each
/// step of `at` (strictly increasing, each below `driven.len()`): the expert's next `horizon`
/// poses from there, in the same traffic. `on_state(k, view)` sees the state of query `k` as
/// the policy saw it (the same bits), in query order, before the expert moves.
///
/// All queries of the window run as one batched unroll of `at.len()` instances.
pub fn query_expert(
    window: &CriticalWindow,
    driven: &[Pose2],
    at: &[usize],
    expert: &DrfEgo,
    horizon: usize,
    on_state: impl FnMut(usize, &StepView<'_>) + Send,
) -> Result<Vec<ExpertQuery>, DaggerError> {
    if let Some(w) = at.windows(2).find(|w| w[0] >= w[1]) {
        return Err(DaggerError::Steps(format!("{} then {}", w[0], w[1])));
    }
    if let Some(&t) = at.iter().find(|&&t| t >= driven.len()) {
        return Err(DaggerError::Steps(format!(
            "step {t} with {} driven poses",
            driven.len()
        )));
    }
    let sc = &window.scenario;
    let scenarios: Vec<Scenario> = at
        .iter()
        .map(|&t| {
            let needed = t + horizon;
            if needed > window.max_steps() {
                return Err(DaggerError::TooShort {
                    scene: sc.scene_index,
                    start: sc.start_frame,
                    step: t,
                    needed,
                    available: window.max_steps(),
                });
            }
            Ok(sc.with_steps(needed))
        })
        .collect::<Result<_, _>>()?;
    let mut instances = scenarios
        .iter()
        .map(|s| Ok(Instance::new(s, window.traffic(s)?)))
        .collect::<Result<Vec<_>, DaggerError>>()?;
    let policy = ReplayThenExpert {
        driven,
        at,
        expert,
        on_state: Mutex::new(on_state),
    };
    let unrolled = rollout::unroll_with(&mut instances, &policy, Sharing::Off)
        .map_err(|e| window.rollout_error(e))?;
    Ok(unrolled
        .rollouts
        .into_iter()
        .zip(at)
        .map(|(r, &t)| ExpertQuery {
            step: t,
            from: r.ego[t],
            poses: r.ego[t + 1..=t + horizon].to_vec(),
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::augment::BehaviourSet;
    use crate::scenario::ScenarioConfig;
    use crate::scene::Scene;
    use crate::search::{SelectionConfig, select_agents};
    use crate::synth::{SynthConfig, generate_scene};

    fn synthetic_scene(seed: u64) -> Scene {
        let cfg = SynthConfig {
            num_scenes: 1,
            seed,
            frames_per_scene: 80,
            ..SynthConfig::default()
        };
        let c = generate_scene(&cfg, 0).expect("synth scene");
        Scene::from_records(0, &c.scenes[0], &c.frames, &c.agents, 0).expect("scene")
    }

    /// A 40-step window of a synthetic scene with its 4 nearest agents, aggressive and
    /// cautious in turn.
    fn window(seed: u64, combination: u64) -> CriticalWindow {
        let scene = synthetic_scene(seed);
        let scenario = Scenario::from_scene(
            &scene,
            &ScenarioConfig {
                start_frame: 10,
                steps: 40,
                history: 3,
                future: 10,
            },
        )
        .expect("window");
        let sel = SelectionConfig {
            agents: 4,
            allow_fewer: true,
            ..SelectionConfig::default()
        };
        let agents = select_agents(&scenario, &sel).expect("agents");
        assert!(!agents.is_empty(), "the scene has DRF candidates");
        let params = BinaryPalette::default().assign(combination, agents.len());
        CriticalWindow {
            scenario,
            agents,
            params,
        }
    }

    fn expert() -> DrfEgo {
        DrfEgo::new(BehaviourSet::builtin().get("drf-only").expect("builtin")).expect("valid")
    }

    #[test]
    fn queries_continue_the_experts_own_unroll_when_the_policy_is_the_expert() {
        let expert = expert();
        for (seed, combination) in [(3, 0b0101), (8, 0b1111), (21, 0)] {
            let w = window(seed, combination);
            let own = rollout::unroll(&mut [w.instance().expect("instance")], &expert)
                .expect("unroll")
                .remove(0);
            let at: Vec<usize> = (0..own.steps).collect();
            let mut seen = Vec::new();
            let queries = query_expert(&w, &own.ego, &at, &expert, 10, |k, v| {
                seen.push((k, v.step, v.ego_pose(), v.agents.to_vec()))
            })
            .expect("queries");
            assert_eq!(queries.len(), at.len());
            for (q, &t) in queries.iter().zip(&at) {
                assert_eq!(q.step, t);
                assert_eq!(q.from, own.ego[t]);
                for (k, p) in q.poses.iter().enumerate() {
                    let s = t + 1 + k;
                    if s <= own.steps {
                        assert_eq!(*p, own.ego[s], "seed {seed}: query {t}, step {s}");
                    }
                }
            }
            // The states shown are the expert's own, in query order, with its traffic.
            assert_eq!(seen.len(), at.len());
            for (i, (k, step, pose, agents)) in seen.iter().enumerate() {
                assert_eq!((*k, *step), (i, at[i]));
                assert_eq!(*pose, own.ego[*step]);
                let mut logged = Vec::new();
                own.for_each_agent(&w.scenario, *step, |a, _| logged.push(*a));
                assert_eq!(*agents, logged, "step {step}");
            }
        }
    }

    #[test]
    fn a_drifted_policy_is_answered_from_its_own_state() {
        let expert = expert();
        let w = window(3, 0b0011);
        // A policy that stops dead: the expert's answers start where the ego stands and
        // move along the logged path.
        let stopped = rollout::unroll(
            &mut [w.instance().expect("instance")],
            &rollout::ScriptedEgo::Stop,
        )
        .expect("unroll")
        .remove(0);
        let queries =
            query_expert(&w, &stopped.ego, &[5, 20], &expert, 10, |_, _| {}).expect("queries");
        for q in &queries {
            assert_eq!(q.from, stopped.ego[q.step]);
            assert_eq!(q.poses.len(), 10);
            let moved = (q.poses[9].position() - q.from.position()).norm();
            assert!(moved > 0.5 && moved < 25.0, "step {}: {moved} m", q.step);
        }
        // Nobody is touched in log replay; a car that stops dead in traffic is hit from behind.
        let replayed = rollout::unroll(
            &mut [Instance::log_replay(&w.scenario)],
            &rollout::ScriptedEgo::Replay,
        )
        .expect("unroll")
        .remove(0);
        assert_eq!(first_collision_step(&w.scenario, &replayed), None);
        // Bad steps are refused before anything runs.
        assert!(matches!(
            query_expert(&w, &stopped.ego, &[5, 5], &expert, 10, |_, _| {}),
            Err(DaggerError::Steps(_))
        ));
        assert!(matches!(
            query_expert(&w, &stopped.ego, &[41], &expert, 10, |_, _| {}),
            Err(DaggerError::Steps(_))
        ));
        assert!(matches!(
            query_expert(&w, &stopped.ego, &[40], &expert, 11, |_, _| {}),
            Err(DaggerError::TooShort {
                step: 40,
                needed: 51,
                available: 50,
                ..
            })
        ));
    }
}
