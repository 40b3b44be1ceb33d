//! Closed-loop evaluation on log-replay scenarios: unroll a policy over windows (in batches,
//! one forward pass per step per batch) and aggregate l5kit's metrics into the seed paper's
//! Table 1 counts ([`Summary`]).

use drfsearch_sim::metrics::{self, MetricsConfig, Summary};
use drfsearch_sim::rollout::{self, EgoPolicy, Instance};
use drfsearch_sim::scenario::{Scenario, ScenarioConfig};
use drfsearch_sim::scene::Scene;

use crate::policy::error::Error;

/// Non-overlapping evaluation windows of `steps` steps every `stride` frames (from frame 3 so
/// the policy has its history).
pub fn eval_windows(scene: &Scene, steps: usize, stride: usize) -> Vec<Scenario> {
    let mut out = Vec::new();
    let mut start = 3;
    while start + steps < scene.frames.len() {
        let cfg = ScenarioConfig {
            start_frame: start,
            steps,
            history: 3,
            future: 10,
        };
        if let Ok(s) = Scenario::from_scene(scene, &cfg) {
            out.push(s);
        }
        start += stride.max(1);
    }
    out
}

/// Unrolls `policy` on every scenario with log-replay traffic, `batch` instances at a time, and
/// summarises the metrics.
pub fn evaluate_policy(
    policy: &dyn EgoPolicy,
    scenarios: &[Scenario],
    cfg: &MetricsConfig,
    batch: usize,
) -> Result<Summary, Error> {
    evaluate_policy_with(policy, scenarios, cfg, batch, &mut |_| {})
}

/// [`evaluate_policy`], calling `on_unrolled(n)` after each batch of `n` scenarios: for
/// progress reports.
pub fn evaluate_policy_with(
    policy: &dyn EgoPolicy,
    scenarios: &[Scenario],
    cfg: &MetricsConfig,
    batch: usize,
    on_unrolled: &mut dyn FnMut(usize),
) -> Result<Summary, Error> {
    let mut all = Vec::with_capacity(scenarios.len());
    for chunk in scenarios.chunks(batch.max(1)) {
        let mut inst: Vec<Instance<'_>> = chunk.iter().map(Instance::log_replay).collect();
        let rs = rollout::unroll(&mut inst, policy)?;
        for (s, r) in chunk.iter().zip(&rs) {
            all.push(metrics::evaluate(s, r, cfg));
        }
        on_unrolled(chunk.len());
    }
    Ok(Summary::of(&all))
}
