//! The exhaustive critical-scenario search.
//!
//! For a scenario, M agents (see [`selection`]) each get one of two DRF behaviours; combination
//! index `j` in `0..2^M` gives agent `i` the aggressive behaviour when bit `i` of `j` is set.
//! [`run_shard`] unrolls a range of combinations as one batch against an ego policy (so a neural
//! policy runs one batched forward pass per step for the whole shard) and scores each with
//! [`CostTerms`]; [`exhaustive`] runs every combination on a thread pool and picks the critical
//! one (argmin J, ties to the lowest index). The distributed workers call the same
//! [`run_shard`], so a distributed search equals the in-process one bit for bit.

pub mod cost;
pub mod selection;
pub mod windows;

pub use cost::{CostTerms, CostWeights};
pub use selection::{SelectionConfig, SelectionError, select_agents};

use std::ops::Range;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::drf::{BinaryPalette, DrfTraffic, DrfTrafficError, ParamsError};
use crate::ids::TrackId;
use crate::metrics::{Metrics, MetricsConfig, evaluate};
use crate::rollout::{EgoPolicy, Instance, RolloutError, unroll};
use crate::scenario::Scenario;

/// Everything a search needs besides the scenario and the policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SearchConfig {
    pub selection: SelectionConfig,
    /// Bit clear / bit set behaviours (cautious / aggressive by default).
    pub palette: BinaryPalette,
    pub weights: CostWeights,
    pub metrics: MetricsConfig,
    /// Combinations unrolled together in one batch (one policy call per step for all of them).
    pub batch: usize,
}

impl Default for SearchConfig {
    fn default() -> Self {
        Self {
            selection: SelectionConfig::default(),
            palette: BinaryPalette::default(),
            weights: CostWeights::default(),
            metrics: MetricsConfig::default(),
            batch: 64,
        }
    }
}

/// The outcome of one combination.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CombinationResult {
    /// Combination index: bit i set = agent i aggressive.
    pub index: u64,
    pub terms: CostTerms,
    /// J under the search's weights.
    pub cost: f64,
    pub metrics: Metrics,
}

/// Every combination of one scenario and the critical pick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SearchOutcome {
    /// The DRF agents, nearest first: bit i of a combination belongs to `agents[i]`.
    pub agents: Vec<TrackId>,
    /// One result per combination, in index order.
    pub results: Vec<CombinationResult>,
    /// Index of the critical combination (argmin J, ties to the lowest index).
    pub critical: u64,
}

impl SearchOutcome {
    pub fn critical_result(&self) -> &CombinationResult {
        &self.results[self.critical as usize]
    }
}

/// Why a search could not run.
#[derive(Debug, thiserror::Error)]
pub enum SearchError {
    #[error(transparent)]
    Selection(#[from] SelectionError),
    #[error("palette: {0}")]
    Palette(ParamsError),
    #[error("combination range {start}..{end} is not within 0..{total} (2^{agents})")]
    Range {
        start: u64,
        end: u64,
        total: u64,
        agents: usize,
    },
    #[error("batch must be at least 1")]
    Batch,
    #[error(transparent)]
    Drf(#[from] DrfTrafficError),
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    #[error("building the thread pool: {0}")]
    ThreadPool(String),
}

// By hand rather than `#[from]`, which would also make the error its `source()`: the
// message already states it.
impl From<ParamsError> for SearchError {
    fn from(e: ParamsError) -> Self {
        Self::Palette(e)
    }
}

/// The critical combination: argmin of the cost, ties to the lowest index.
pub fn critical_pick(results: &[CombinationResult]) -> Option<u64> {
    results
        .iter()
        .min_by(|a, b| a.cost.total_cmp(&b.cost).then(a.index.cmp(&b.index)))
        .map(|r| r.index)
}

/// Unrolls the combinations in `range` for the given DRF agents, in batches of `cfg.batch`,
/// and scores each. Results come back in index order and do not depend on how the range is
/// split, so shards run anywhere combine into the same answer.
pub fn run_shard(
    scenario: &Scenario,
    agents: &[TrackId],
    cfg: &SearchConfig,
    policy: &dyn EgoPolicy,
    range: Range<u64>,
) -> Result<Vec<CombinationResult>, SearchError> {
    let total = 1u64 << agents.len();
    if range.start > range.end || range.end > total {
        return Err(SearchError::Range {
            start: range.start,
            end: range.end,
            total,
            agents: agents.len(),
        });
    }
    if cfg.batch == 0 {
        return Err(SearchError::Batch);
    }
    cfg.palette.clear.validate()?;
    cfg.palette.set.validate()?;
    let mut out = Vec::with_capacity((range.end - range.start) as usize);
    let mut lo = range.start;
    while lo < range.end {
        let hi = (lo + cfg.batch as u64).min(range.end);
        let mut instances = Vec::with_capacity((hi - lo) as usize);
        for j in lo..hi {
            instances.push(Instance::new(
                scenario,
                DrfTraffic::new(scenario, agents, &cfg.palette.assign(j, agents.len()))?,
            ));
        }
        let rollouts = unroll(&mut instances, policy)?;
        for (j, r) in (lo..hi).zip(&rollouts) {
            let metrics = evaluate(scenario, r, &cfg.metrics);
            let terms = CostTerms::of(r, &metrics);
            out.push(CombinationResult {
                index: j,
                cost: terms.cost(&cfg.weights),
                terms,
                metrics,
            });
        }
        lo = hi;
    }
    Ok(out)
}

/// Unrolls all 2^M combinations of the scenario on `threads` threads (0 = all cores) and picks
/// the critical one. The result is identical for any thread count.
pub fn exhaustive(
    scenario: &Scenario,
    policy: &dyn EgoPolicy,
    cfg: &SearchConfig,
    threads: usize,
) -> Result<SearchOutcome, SearchError> {
    let agents = select_agents(scenario, &cfg.selection)?;
    let total = 1u64 << agents.len();
    let batch = cfg.batch.max(1) as u64;
    let chunks: Vec<Range<u64>> = (0..total.div_ceil(batch))
        .map(|k| k * batch..((k + 1) * batch).min(total))
        .collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| SearchError::ThreadPool(e.to_string()))?;
    let parts: Vec<Result<Vec<CombinationResult>, SearchError>> = pool.install(|| {
        chunks
            .into_par_iter()
            .map(|r| run_shard(scenario, &agents, cfg, policy, r))
            .collect()
    });
    let mut results = Vec::with_capacity(total as usize);
    for p in parts {
        results.extend(p?);
    }
    let critical = critical_pick(&results).unwrap_or(0);
    Ok(SearchOutcome {
        agents,
        results,
        critical,
    })
}

/// Unrolls one combination and returns its full record (for rendering or inspection).
pub fn unroll_combination(
    scenario: &Scenario,
    agents: &[TrackId],
    cfg: &SearchConfig,
    policy: &dyn EgoPolicy,
    combination: u64,
) -> Result<crate::rollout::Rollout, SearchError> {
    let total = 1u64 << agents.len();
    if combination >= total {
        return Err(SearchError::Range {
            start: combination,
            end: combination + 1,
            total,
            agents: agents.len(),
        });
    }
    let mut inst = [Instance::new(
        scenario,
        DrfTraffic::new(
            scenario,
            agents,
            &cfg.palette.assign(combination, agents.len()),
        )?,
    )];
    Ok(unroll(&mut inst, policy)?.remove(0))
}
