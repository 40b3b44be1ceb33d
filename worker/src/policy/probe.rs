//! Access to real [`StepView`]s outside the engine (they borrow its internal state): unroll
//! windows with log-replay ego and traffic up to a step and hand that step's batch of views to
//! a closure. Used by benchmarks and tests to build inputs from real scenes.

use std::sync::Mutex;

use drfsearch_sim::rollout::{self, EgoAction, EgoPolicy, Instance, PolicyError, StepView};
use drfsearch_sim::scenario::Scenario;

use crate::policy::error::Error;

struct Probe<F, R> {
    step: usize,
    f: Mutex<Option<F>>,
    out: Mutex<Option<R>>,
}

impl<F, R> EgoPolicy for Probe<F, R>
where
    F: FnOnce(&[StepView<'_>]) -> R + Send,
    R: Send,
{
    fn name(&self) -> String {
        "probe".to_string()
    }

    fn plan(&self, batch: &[StepView<'_>], actions: &mut [EgoAction]) -> Result<(), PolicyError> {
        if batch.first().is_some_and(|v| v.step == self.step) {
            let f = self.f.lock().unwrap_or_else(|e| e.into_inner()).take();
            if let Some(f) = f {
                let r = f(batch);
                *self.out.lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
            }
        }
        for (v, a) in batch.iter().zip(actions.iter_mut()) {
            *a = EgoAction::Absolute(v.scenario.logged_ego(v.step as isize + 1));
        }
        Ok(())
    }
}

/// Calls `f` with the views of every scenario at `step` (the ego and traffic replaying the log
/// until then). Every scenario must have more than `step` steps.
pub fn with_views<F, R>(scenarios: &[Scenario], step: usize, f: F) -> Result<R, Error>
where
    F: FnOnce(&[StepView<'_>]) -> R + Send,
    R: Send,
{
    if let Some(s) = scenarios.iter().find(|s| s.steps <= step) {
        return Err(Error::NoData {
            reason: format!(
                "window of scene {} at frame {} has {} steps, step {step} was asked for",
                s.scene_index, s.start_frame, s.steps
            ),
        });
    }
    let short: Vec<Scenario> = scenarios.iter().map(|s| s.with_steps(step + 1)).collect();
    let mut instances: Vec<Instance<'_>> = short.iter().map(Instance::log_replay).collect();
    let probe = Probe {
        step,
        f: Mutex::new(Some(f)),
        out: Mutex::new(None),
    };
    rollout::unroll(&mut instances, &probe)?;
    probe
        .out
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .ok_or_else(|| Error::NoData {
            reason: "no scenario reached the probed step".to_string(),
        })
}
