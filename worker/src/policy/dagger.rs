//! DAgger targets: fine-tuning *in* the critical traffic with the DRF-controlled ego as the
//! expert.
//!
//! A critical window of a batch is driven by the current policy with the pick's DRF agents
//! reacting live (the rest of the traffic on its log). From every `query_every`-th state it
//! reaches before its first contact with anyone, the DRF ego showing the run's behaviour is
//! queried from that very state in the same traffic ([`drfsearch_sim::augment::query_expert`]);
//! the target is its poses at +1, +5 and +10 steps (the spline head) or +1 ..= +10 (waypoints)
//! in the policy's drifted ego frame, exactly the form of the logged targets of
//! [`super::train`]. States after a contact are left out: the expert's answer to an overlap is
//! no lesson.
//!
//! Each window's states share the weight one original window carries in the loss
//! (`sum_{t=K..T} gamma^(t-K)`), so the fraction of critical windows in a batch is also their
//! share of the loss, whatever the window's length.

use drfsearch_sim::augment::{
    CriticalWindow, DrfEgo, NamedBehaviour, first_collision_step, query_expert,
};
use drfsearch_sim::rollout::Rollout;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::policy::checkpoint::DatasetFingerprint;
use crate::policy::error::Error;
use crate::policy::features::FeatureBatch;
use crate::policy::model::{HeadKind, WAYPOINT_STEPS};
use crate::policy::spline::CONTROL_STEPS;
use crate::policy::train::target_from;

/// Steps the expert drives from each queried state: as far as any head's target reaches.
pub const LOOKAHEAD: usize = {
    let s = CONTROL_STEPS[CONTROL_STEPS.len() - 1];
    if s > WAYPOINT_STEPS {
        s
    } else {
        WAYPOINT_STEPS
    }
};

/// How a run queries the expert (stored in the training configuration).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DaggerConfig {
    /// Query every this many steps of a critical window, from step 0 (1 = every state).
    pub query_every: usize,
}

impl Default for DaggerConfig {
    fn default() -> Self {
        Self { query_every: 2 }
    }
}

impl DaggerConfig {
    pub fn validate(&self) -> Result<(), Error> {
        if self.query_every == 0 {
            return Err(Error::InvalidConfig {
                field: "dagger.query_every",
                reason: "must be at least 1".into(),
            });
        }
        Ok(())
    }
}

/// The critical windows a DAgger run drives, and its expert.
#[derive(Debug, Clone)]
pub struct CriticalData {
    pub windows: Vec<CriticalWindow>,
    /// The DRF ego's desired behaviour (its name goes into the manifest).
    pub expert: NamedBehaviour,
    /// The datasets the windows were cut from, recorded in the manifest.
    pub datasets: Vec<DatasetFingerprint>,
}

impl CriticalData {
    /// SHA-256 over every window's identity (scene, start frame, steps, DRF agents and their
    /// parameters) and the expert's parameters, in order: two runs with equal fingerprints
    /// drive the same critical traffic with the same expert (given the same datasets).
    pub fn fingerprint(&self) -> String {
        #[derive(Serialize)]
        struct Identity<'a> {
            scene: usize,
            start_frame: usize,
            steps: usize,
            history: usize,
            future: usize,
            agents: &'a [drfsearch_sim::TrackId],
            params: &'a [drfsearch_sim::drf::DrfParams],
        }
        let mut h = Sha256::new();
        let expert = serde_json::to_vec(&self.expert).unwrap_or_default();
        h.update(&expert);
        for w in &self.windows {
            let id = Identity {
                scene: w.scenario.scene_index,
                start_frame: w.scenario.start_frame,
                steps: w.scenario.steps,
                history: w.scenario.history_len(),
                future: w.scenario.future_len(),
                agents: &w.agents,
                params: &w.params,
            };
            h.update(serde_json::to_vec(&id).unwrap_or_default());
            h.update(b"\n");
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }

    /// Every window can be driven to its end and queried from its last state.
    pub(crate) fn check(&self) -> Result<(), Error> {
        if self.windows.is_empty() {
            return Err(Error::NoData {
                reason: "no critical window for DAgger".into(),
            });
        }
        if let Some(w) = self
            .windows
            .iter()
            .find(|w| w.scenario.future_len() < LOOKAHEAD)
        {
            return Err(Error::NoData {
                reason: format!(
                    "critical window of scene {} at frame {} keeps {} future frames, the expert \
                     looks {LOOKAHEAD} ahead",
                    w.scenario.scene_index,
                    w.scenario.start_frame,
                    w.scenario.future_len()
                ),
            });
        }
        Ok(())
    }
}

/// The steps of `rollout` (a policy's unroll of `window`) the expert is queried from: every
/// `every`-th state from step 0 while the ego touches nobody.
pub fn query_steps(window: &CriticalWindow, rollout: &Rollout, every: usize) -> Vec<usize> {
    let end = first_collision_step(&window.scenario, rollout)
        .unwrap_or(rollout.steps)
        .min(rollout.steps);
    (0..end).step_by(every.max(1)).collect()
}

/// What [`label_states`] appends to.
#[derive(Debug)]
pub(crate) struct Labelled<'a> {
    pub batch: &'a mut FeatureBatch,
    pub targets: &'a mut Vec<f32>,
    pub weights: &'a mut Vec<f32>,
}

/// Queries `expert` from the states of `window` the policy reached in `rollout` and appends each
/// state's features, target and weight (`window_weight` shared equally); returns the number of
/// states labelled.
pub(crate) fn label_states(
    head: HeadKind,
    window: &CriticalWindow,
    rollout: &Rollout,
    expert: &DrfEgo,
    cfg: &DaggerConfig,
    window_weight: f32,
    out: Labelled<'_>,
) -> Result<usize, Error> {
    let at = query_steps(window, rollout, cfg.query_every);
    if at.is_empty() {
        return Ok(0);
    }
    let Labelled {
        batch,
        targets,
        weights,
    } = out;
    let queries = query_expert(window, &rollout.ego, &at, expert, LOOKAHEAD, |_, view| {
        batch.push(view)
    })?;
    let w = window_weight / at.len() as f32;
    for q in &queries {
        target_from(head, &q.from, |k| q.poses[k - 1], targets);
        weights.push(w);
    }
    Ok(queries.len())
}

#[cfg(test)]
pub(crate) mod tests {
    use drfsearch_sim::augment::{BehaviourSet, CriticalPick};
    use drfsearch_sim::drf::BinaryPalette;
    use drfsearch_sim::rollout::{self, StepView};
    use drfsearch_sim::search::SelectionConfig;
    use drfsearch_sim::zarr::ZarrDataset;

    use super::*;
    use crate::policy::features::FeatureConfig;

    pub(crate) fn expert() -> DrfEgo {
        DrfEgo::new(BehaviourSet::builtin().get("drf-only").expect("builtin")).expect("valid")
    }

    /// Windows of the real sample at a few starts, M = 3, under a mixed combination.
    pub(crate) fn sample_windows() -> Vec<CriticalWindow> {
        let path = drfsearch_sim::testdata::require_lyft_sample();
        let scene = ZarrDataset::open(&path)
            .and_then(|d| d.load_scene(0))
            .expect("sample scene");
        let sel = SelectionConfig {
            agents: 3,
            allow_fewer: true,
            ..SelectionConfig::default()
        };
        [10, 60, 110]
            .into_iter()
            .map(|start_frame| {
                let pick = CriticalPick {
                    scene: 0,
                    start_frame,
                    steps: 40,
                    agents: Vec::new(),
                    m: Some(3),
                    combination: 0b101,
                };
                let resolved = pick.resolve(&scene, 3, 10, &sel).expect("pick");
                CriticalWindow::from_pick(&pick, resolved, &BinaryPalette::default())
            })
            .collect()
    }

    /// The expert's own unroll as the scenario's log: a window whose logged ego is the expert,
    /// so the logged targets of [`expert_target`] are the expert's poses.
    struct Logged<'a> {
        rollout: &'a Rollout,
        head: HeadKind,
        targets: std::sync::Mutex<Vec<(usize, Vec<f32>)>>,
        features: std::sync::Mutex<FeatureBatch>,
    }

    impl drfsearch_sim::rollout::EgoPolicy for Logged<'_> {
        fn name(&self) -> String {
            "expert-replay".into()
        }

        fn plan(
            &self,
            views: &[StepView<'_>],
            actions: &mut [drfsearch_sim::rollout::EgoAction],
        ) -> Result<(), drfsearch_sim::rollout::PolicyError> {
            let mut t = self.targets.lock().expect("lock");
            for (v, a) in views.iter().zip(actions.iter_mut()) {
                // Targets from the expert's own future poses, as the logged targets are read.
                let here = v.ego_pose();
                let mut out = Vec::new();
                target_from(
                    self.head,
                    &here,
                    |k| {
                        let s = (v.step + k).min(self.rollout.steps);
                        self.rollout.ego[s]
                    },
                    &mut out,
                );
                t.push((v.step, out));
                self.features.lock().expect("lock").push(v);
                *a = drfsearch_sim::rollout::EgoAction::Absolute(self.rollout.ego[v.step + 1]);
            }
            Ok(())
        }
    }

    #[test]
    fn dagger_targets_equal_the_drf_egos_own_unroll_when_the_policy_follows_it_exactly() {
        let expert = expert();
        for head in [HeadKind::Spline, HeadKind::Waypoints] {
            for w in sample_windows() {
                // The policy that follows the expert exactly is the expert itself.
                let own = rollout::unroll(&mut [w.instance().expect("instance")], &expert)
                    .expect("unroll")
                    .remove(0);
                let mut batch = FeatureBatch::new(FeatureConfig::default());
                let (mut targets, mut weights) = (Vec::new(), Vec::new());
                let cfg = DaggerConfig { query_every: 1 };
                let n = label_states(
                    head,
                    &w,
                    &own,
                    &expert,
                    &cfg,
                    4.0,
                    Labelled {
                        batch: &mut batch,
                        targets: &mut targets,
                        weights: &mut weights,
                    },
                )
                .expect("labels");
                // The expert never touches anyone here, so every state is labelled.
                assert_eq!(first_collision_step(&w.scenario, &own), None);
                assert_eq!(n, own.steps);
                assert_eq!(batch.len(), n);
                assert!((weights.iter().sum::<f32>() - 4.0).abs() < 1e-5);
                // The expert's own unroll, read the way logged targets are.
                let replay = Logged {
                    rollout: &own,
                    head,
                    targets: Default::default(),
                    features: std::sync::Mutex::new(FeatureBatch::new(FeatureConfig::default())),
                };
                rollout::unroll(&mut [w.instance().expect("instance")], &replay).expect("replay");
                // The states labelled are the expert's own states, input for input.
                let seen = replay.features.into_inner().expect("features");
                assert_eq!(seen.len(), batch.len());
                let slots = FeatureConfig::default().slots();
                for b in 0..batch.len() {
                    for slot in 0..slots {
                        assert!(
                            batch
                                .element_points(b, slot)
                                .eq(seen.element_points(b, slot)),
                            "state {b} slot {slot}"
                        );
                    }
                }
                let expected = replay.targets.into_inner().expect("targets");
                let k = head.outputs();
                for (t, want) in expected {
                    // Targets reaching past the window's end are the expert's look-ahead,
                    // which its own unroll does not have.
                    if t + LOOKAHEAD > own.steps {
                        continue;
                    }
                    assert_eq!(
                        &targets[t * k..(t + 1) * k],
                        &want[..],
                        "{head:?} scene {} frame {} step {t}",
                        w.scenario.scene_index,
                        w.scenario.start_frame
                    );
                }
            }
        }
    }

    #[test]
    fn query_steps_stop_at_the_first_contact() {
        let w = &sample_windows()[1];
        // A policy that stops dead in traffic is hit from behind at some step.
        let stopped = rollout::unroll(
            &mut [w.instance().expect("instance")],
            &rollout::ScriptedEgo::Stop,
        )
        .expect("unroll")
        .remove(0);
        let hit = first_collision_step(&w.scenario, &stopped).expect("hit from behind");
        assert!(hit > 0 && hit < stopped.steps, "{hit}");
        let expected: Vec<usize> = (0..hit).step_by(2).collect();
        assert_eq!(query_steps(w, &stopped, 2), expected);
        // The expert itself touches nobody: every state, to the last planned one.
        let own = rollout::unroll(&mut [w.instance().expect("instance")], &expert())
            .expect("unroll")
            .remove(0);
        assert_eq!(query_steps(w, &own, 1), (0..own.steps).collect::<Vec<_>>());
    }
}
