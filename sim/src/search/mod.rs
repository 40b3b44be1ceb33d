//! The exhaustive critical-scenario search.
//!
//! For a scenario, M agents (see [`selection`]) each get one of two DRF behaviours; combination
//! index `j` in `0..2^M` gives agent `i` the aggressive behaviour when bit `i` of `j` is set.
//! [`run_shard`] unrolls a range of combinations as one batch against an ego policy (so a neural
//! policy runs one batched forward pass per step for the whole shard) and scores each with
//! [`CostTerms`]; [`exhaustive`] runs every combination on a thread pool and picks the critical
//! one (argmin J, ties to the lowest index). The distributed workers call the same
//! [`run_shard`], so a distributed search equals the in-process one bit for bit.

pub mod compare;
pub mod cost;
pub mod report;
pub mod selection;
pub mod single;
pub mod windows;

#[cfg(test)]
mod sharing_tests;

pub use cost::{CostTerms, CostWeights};
pub use selection::{SelectionConfig, SelectionError, select_agents};

use std::ops::Range;
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::drf::{BinaryPalette, DrfTraffic, DrfTrafficError, ParamsError, SharedDecisions};
use crate::ids::TrackId;
use crate::metrics::{Metrics, MetricsConfig, evaluate_unroll};
use crate::rollout::{
    EgoPolicy, Instance, Progress, RolloutError, Sharing, UnrollProfile, unroll, unroll_watched,
};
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
    /// With state sharing, combinations share worlds only within a batch, so bigger batches
    /// step fewer worlds: 256 = every combination of M = 8.
    pub batch: usize,
    /// Whether combinations whose worlds are still identical are planned once
    /// ([`Sharing`]); the results are the same bits either way.
    pub sharing: Sharing,
}

impl Default for SearchConfig {
    fn default() -> Self {
        Self {
            selection: SelectionConfig::default(),
            palette: BinaryPalette::default(),
            weights: CostWeights::default(),
            metrics: MetricsConfig::default(),
            batch: 256,
            sharing: Sharing::default(),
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
    /// 2^agents combinations do not fit a 64-bit index.
    #[error("{agents} DRF agents: at most 63 (2^agents combinations, indexed by a u64)")]
    TooManyAgents { agents: usize },
    #[error(transparent)]
    Drf(#[from] DrfTrafficError),
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    #[error("building the thread pool: {0}")]
    ThreadPool(String),
}

/// The number of combinations of `agents` DRF agents: 2^agents, an error above 63 agents.
pub fn combination_count(agents: usize) -> Result<u64, SearchError> {
    u32::try_from(agents)
        .ok()
        .and_then(|m| 1u64.checked_shl(m))
        .ok_or(SearchError::TooManyAgents { agents })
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

/// What a search did and where its time went: thread time summed over its batches, except
/// `wall_s`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SearchProfile {
    /// The unrolls: instance steps, distinct worlds stepped, policy calls, and the time in
    /// the policy (features, forward passes), the traffic models and the engine.
    #[serde(flatten)]
    pub unroll: UnrollProfile,
    /// Seconds building the DRF traffic of every combination.
    pub setup_s: f64,
    /// Seconds scoring the unrolls: l5kit metrics and cost terms.
    pub metrics_s: f64,
    /// Seconds in the search's batches, summed over threads.
    pub busy_s: f64,
    /// Wall-clock seconds of the whole search (0 for a single shard's profile).
    pub wall_s: f64,
}

impl SearchProfile {
    /// Adds `other`'s counts and thread times to these (not the wall time).
    pub fn add(&mut self, other: &SearchProfile) {
        self.unroll.add(&other.unroll);
        self.setup_s += other.setup_s;
        self.metrics_s += other.metrics_s;
        self.busy_s += other.busy_s;
    }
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
    Ok(run_shard_profiled(scenario, agents, cfg, policy, range)?.0)
}

/// [`run_shard`], and what it did ([`SearchProfile`]).
pub fn run_shard_profiled(
    scenario: &Scenario,
    agents: &[TrackId],
    cfg: &SearchConfig,
    policy: &dyn EgoPolicy,
    range: Range<u64>,
) -> Result<(Vec<CombinationResult>, SearchProfile), SearchError> {
    run_shard_watched(scenario, agents, cfg, policy, range, &Progress::new())
}

/// [`run_shard_profiled`], counting the combination steps done into `progress` as the unroll
/// goes (a long shard's heartbeats report them) and stopping between two steps once
/// `progress` is cancelled (`SearchError::Rollout(RolloutError::Cancelled)`).
pub fn run_shard_watched(
    scenario: &Scenario,
    agents: &[TrackId],
    cfg: &SearchConfig,
    policy: &dyn EgoPolicy,
    range: Range<u64>,
    progress: &Progress,
) -> Result<(Vec<CombinationResult>, SearchProfile), SearchError> {
    let began = Instant::now();
    let total = combination_count(agents.len())?;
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
    let mut profile = SearchProfile::default();
    let mut out = Vec::with_capacity((range.end - range.start) as usize);
    let mut lo = range.start;
    while lo < range.end {
        let hi = (lo + cfg.batch as u64).min(range.end);
        let setup = Instant::now();
        let mut instances = Vec::with_capacity((hi - lo) as usize);
        // Sharing worlds, the batch's agents also share their decisions: agent i's behaviour
        // id is its bit of the combination.
        let shared = SharedDecisions::new();
        for j in lo..hi {
            let params = cfg.palette.assign(j, agents.len());
            let traffic = match cfg.sharing {
                Sharing::Off => DrfTraffic::new(scenario, agents, &params)?,
                Sharing::Exact => {
                    let bits: Vec<u32> = (0..agents.len()).map(|i| (j >> i & 1) as u32).collect();
                    DrfTraffic::sharing_decisions(scenario, agents, &params, &bits, &shared)?
                }
            };
            instances.push(Instance::new(scenario, traffic));
        }
        profile.setup_s += setup.elapsed().as_secs_f64();
        let unrolled = unroll_watched(&mut instances, policy, cfg.sharing, progress)?;
        profile.unroll.add(&unrolled.profile);
        let scoring = Instant::now();
        let metrics = evaluate_unroll(scenario, &unrolled.rollouts, &unrolled.worlds, &cfg.metrics);
        for ((j, r), metrics) in (lo..hi).zip(&unrolled.rollouts).zip(metrics) {
            let terms = CostTerms::of(r, &metrics);
            out.push(CombinationResult {
                index: j,
                cost: terms.cost(&cfg.weights),
                terms,
                metrics,
            });
        }
        profile.metrics_s += scoring.elapsed().as_secs_f64();
        lo = hi;
    }
    profile.busy_s = began.elapsed().as_secs_f64();
    Ok((out, profile))
}

/// Unrolls all 2^M combinations of the scenario on `threads` threads (0 = all cores) and picks
/// the critical one, in batches of `cfg.batch` combinations, smaller when that gives every
/// thread one. The result is identical for any thread count.
pub fn exhaustive(
    scenario: &Scenario,
    policy: &dyn EgoPolicy,
    cfg: &SearchConfig,
    threads: usize,
) -> Result<SearchOutcome, SearchError> {
    Ok(exhaustive_profiled(scenario, policy, cfg, threads)?.0)
}

/// [`exhaustive`], and what it did ([`SearchProfile`], with its wall time).
pub fn exhaustive_profiled(
    scenario: &Scenario,
    policy: &dyn EgoPolicy,
    cfg: &SearchConfig,
    threads: usize,
) -> Result<(SearchOutcome, SearchProfile), SearchError> {
    let began = Instant::now();
    let agents = select_agents(scenario, &cfg.selection)?;
    let total = combination_count(agents.len())?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| SearchError::ThreadPool(e.to_string()))?;
    // Batches of `cfg.batch`, but at least one per thread: a batch is what runs on one thread
    // (and, sharing, the most combinations that share worlds).
    let per_thread = total.div_ceil(pool.current_num_threads() as u64).max(1);
    let batch = (cfg.batch.max(1) as u64).min(per_thread);
    let chunks: Vec<Range<u64>> = (0..total.div_ceil(batch))
        .map(|k| k * batch..((k + 1) * batch).min(total))
        .collect();
    let parts: Vec<Result<(Vec<CombinationResult>, SearchProfile), SearchError>> =
        pool.install(|| {
            chunks
                .into_par_iter()
                .map(|r| run_shard_profiled(scenario, &agents, cfg, policy, r))
                .collect()
        });
    let mut results = Vec::with_capacity(total as usize);
    let mut profile = SearchProfile::default();
    for p in parts {
        let (part, prof) = p?;
        results.extend(part);
        profile.add(&prof);
    }
    let critical = critical_pick(&results).unwrap_or(0);
    profile.wall_s = began.elapsed().as_secs_f64();
    Ok((
        SearchOutcome {
            agents,
            results,
            critical,
        },
        profile,
    ))
}

/// Unrolls one combination and returns its full record (for rendering or inspection).
pub fn unroll_combination(
    scenario: &Scenario,
    agents: &[TrackId],
    cfg: &SearchConfig,
    policy: &dyn EgoPolicy,
    combination: u64,
) -> Result<crate::rollout::Rollout, SearchError> {
    let total = combination_count(agents.len())?;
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
