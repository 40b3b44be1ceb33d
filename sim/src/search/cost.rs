//! The critical-scenario cost J of METRICS.md.
//!
//! J(theta, Phi) = w_d * sum_t sum_i L1(ego_t, agent_i_t) - w_a * N_accidents. Both terms are
//! kept separately so results can be re-weighted without re-running the unrolls.

use serde::{Deserialize, Serialize};

use crate::metrics::Metrics;
use crate::rollout::Rollout;

/// Weights of the two cost terms (the paper's values are 1 and 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CostWeights {
    pub distance: f64,
    pub accidents: f64,
}

impl Default for CostWeights {
    fn default() -> Self {
        Self {
            distance: 1.0,
            accidents: 1.0,
        }
    }
}

/// The two terms of J for one unroll.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CostTerms {
    /// Sum over steps 0..=T and DRF agents of the Manhattan distance between ego and agent
    /// centres (m).
    pub distance: f64,
    /// Distinct agents the ego collided with, plus one for an off-road event.
    pub accidents: u32,
}

impl CostTerms {
    /// Computes the terms from an unroll of the DRF agents and its metrics.
    pub fn of(rollout: &Rollout, metrics: &Metrics) -> CostTerms {
        let mut distance = 0.0;
        for (t, ego) in rollout.ego.iter().enumerate() {
            for a in rollout.controlled_at(t) {
                distance += (ego.x - a.position.x).abs() + (ego.y - a.position.y).abs();
            }
        }
        CostTerms {
            distance,
            accidents: metrics.accidents() as u32,
        }
    }

    /// J under the given weights.
    pub fn cost(&self, w: &CostWeights) -> f64 {
        w.distance * self.distance - w.accidents * self.accidents as f64
    }
}
