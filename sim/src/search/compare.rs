//! One combination of one window unrolled with two policies, a "before" (the parent) and an
//! "after" (its retrained child), and how telling the pair is as an illustration of what the
//! retraining changed: `drfsearch cycle` renders the most telling of a round's critical
//! scenarios side by side.

use super::{SearchConfig, SearchError, unroll_combination};
use crate::TrackId;
use crate::metrics::evaluate;
use crate::rollout::{EgoPolicy, Rollout};
use crate::scenario::Scenario;

/// A combination unrolled with both policies.
#[derive(Debug, Clone)]
pub struct BeforeAfter {
    pub combination: u64,
    pub before: Rollout,
    pub after: Rollout,
    /// Whether each rollout has a collision (validator verdicts with `cfg.metrics`).
    pub crashed: (bool, bool),
}

impl BeforeAfter {
    /// Unrolls `combination` of `scenario` (DRF `agents`) with `before` and with `after`.
    pub fn unroll(
        scenario: &Scenario,
        agents: &[TrackId],
        cfg: &SearchConfig,
        combination: u64,
        before: &dyn EgoPolicy,
        after: &dyn EgoPolicy,
    ) -> Result<Self, SearchError> {
        let before = unroll_combination(scenario, agents, cfg, before, combination)?;
        let after = unroll_combination(scenario, agents, cfg, after, combination)?;
        let crashed = |r: &Rollout| {
            evaluate(scenario, r, &cfg.metrics)
                .collisions
                .iter()
                .any(Option::is_some)
        };
        Ok(Self {
            combination,
            crashed: (crashed(&before), crashed(&after)),
            before,
            after,
        })
    }

    /// How well the pair shows the retraining: 3 when the parent crashes and the child does
    /// not, 2 when both crash, 1 otherwise (ties keep the earlier scenario).
    pub fn telling(&self) -> u8 {
        match self.crashed {
            (true, false) => 3,
            (true, true) => 2,
            _ => 1,
        }
    }
}
