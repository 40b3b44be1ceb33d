//! The resolved search settings of a batch: what every shard of it is unrolled with.
//!
//! Requests leave most fields unset; [`crate::convert::settings`] resolves them (presets,
//! overrides, defaults) into a [`BatchSettings`], which is stored as JSON with the batch so
//! leases and restarts read exactly what was accepted.

use drfsearch_sim::drf::DrfParams;
use drfsearch_sim::metrics::MetricsConfig;
use drfsearch_sim::search::{CostWeights, SelectionConfig};
use serde::{Deserialize, Serialize};

/// Everything a shard of a batch needs besides its scenario and range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchSettings {
    /// M, radius and whether fewer agents are acceptable (`max_agents` = the server's limit).
    pub selection: SelectionConfig,
    /// The behaviour of an agent whose combination bit is set.
    pub aggressive: DrfParams,
    /// The behaviour of an agent whose combination bit is clear.
    pub cautious: DrfParams,
    pub cost_weights: CostWeights,
    pub metrics: MetricsConfig,
    /// Simulated steps per window.
    pub steps: usize,
    /// Logged frames kept before a dataset window.
    pub history: usize,
    /// Logged frames kept after a dataset window.
    pub future: usize,
}
