//! The exhaustive search of one scenario as `drfsearch search` and `demo` report it: the log
//! replay's metrics, every combination unrolled, where the time went, and the distribution of
//! the combinations' costs. Its JSON form is `drfsearch search --json`'s output.

use std::time::Instant;

use serde::Serialize;

use super::{SearchConfig, SearchError, SearchOutcome, SearchProfile, exhaustive_profiled};
use crate::metrics::{Metrics, evaluate};
use crate::rollout::{EgoPolicy, Instance, unroll};
use crate::scenario::Scenario;

/// Statistics of the costs of all combinations.
#[derive(Debug, Serialize)]
pub struct CostDistribution {
    pub min: f64,
    pub p25: f64,
    pub median: f64,
    pub p75: f64,
    pub max: f64,
    pub mean: f64,
    pub std: f64,
    pub distinct: usize,
}

impl CostDistribution {
    pub fn of(costs: &[f64]) -> CostDistribution {
        let mut v = costs.to_vec();
        v.sort_by(f64::total_cmp);
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let std = (v.iter().map(|c| (c - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        let mut distinct = v.clone();
        distinct.dedup();
        CostDistribution {
            min: v[0],
            p25: q(0.25),
            median: q(0.5),
            p75: q(0.75),
            max: v[v.len() - 1],
            mean,
            std,
            distinct: distinct.len(),
        }
    }
}

/// One scenario searched exhaustively.
#[derive(Debug, Serialize)]
pub struct Report {
    pub scene: usize,
    pub start_frame: usize,
    pub steps: usize,
    pub ego: String,
    pub seconds: f64,
    pub log_replay: Metrics,
    pub distribution: CostDistribution,
    /// What the search did and where its time went.
    pub profile: SearchProfile,
    pub outcome: SearchOutcome,
}

impl Report {
    /// Unrolls the log replay and every combination of `sc` against `policy` on `threads`
    /// threads.
    pub fn search(
        sc: &Scenario,
        policy: &dyn EgoPolicy,
        cfg: &SearchConfig,
        threads: usize,
    ) -> Result<Report, SearchError> {
        let mut base = [Instance::log_replay(sc)];
        let log_replay = evaluate(sc, &unroll(&mut base, policy)?[0], &cfg.metrics);
        let t0 = Instant::now();
        let (outcome, profile) = exhaustive_profiled(sc, policy, cfg, threads)?;
        let seconds = t0.elapsed().as_secs_f64();
        let costs: Vec<f64> = outcome.results.iter().map(|r| r.cost).collect();
        Ok(Report {
            scene: sc.scene_index,
            start_frame: sc.start_frame,
            steps: sc.steps,
            ego: policy.name(),
            seconds,
            log_replay,
            distribution: CostDistribution::of(&costs),
            profile,
            outcome,
        })
    }
}
