//! A leased shard in domain terms: the wire `ShardLease` decoded at the edge (scenario window,
//! DRF agents, palette, cost weights, validator thresholds, policy version and hash, range),
//! and results encoded back. The conversions are the ones the coordinator uses too
//! (`drfsearch_proto::convert`), so both ends read the wire identically and a distributed search
//! equals the in-process one bit for bit.

use std::ops::Range;
use std::sync::Arc;

use drfsearch_proto::convert::Violations;
use drfsearch_proto::convert::columns::{SeriesKept, to_columns};
use drfsearch_proto::convert::params::binary_palette;
use drfsearch_proto::v1 as pb;
use drfsearch_sim::TrackId;
use drfsearch_sim::drf::BinaryPalette;
use drfsearch_sim::metrics::MetricsConfig;
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::search::{CombinationResult, CostWeights, SearchConfig, SearchProfile};
use prost::Message;

use super::error::ShardError;
use super::ids::{BatchId, PolicyVersion, SceneId, SceneRef, ShardId};

/// Identifies a shard in logs and spans.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShardKey {
    pub shard_id: ShardId,
    pub batch_id: BatchId,
    pub scene_id: SceneId,
    pub attempt: u32,
}

/// Which policy a shard is unrolled against.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PolicyRef {
    pub version: PolicyVersion,
    /// Lower-case hex SHA-256 of the weights.
    pub sha256: String,
}

/// Everything `run_shard` needs.
#[derive(Debug, Clone, PartialEq)]
pub struct ShardTask {
    pub key: ShardKey,
    /// Shared with the worker's scenario cache and the scene's other shards.
    pub scenario: Arc<Scenario>,
    pub agents: Vec<TrackId>,
    pub config: SearchConfig,
    pub policy: PolicyRef,
    pub range: Range<u64>,
    /// Which combinations' per-frame series the report carries (the lease's `keep_series`).
    pub series: SeriesKept,
}

fn lease_err(field: &str, reason: impl Into<String>) -> ShardError {
    ShardError::Lease {
        field: field.to_string(),
        reason: reason.into(),
    }
}

/// A lease refused for its bad fields: the first names the field, all are in the reason.
fn violations(v: Violations) -> ShardError {
    ShardError::Lease {
        field: v.0.first().map(|f| f.field.clone()).unwrap_or_default(),
        reason: v.to_string(),
    }
}

impl ShardKey {
    pub fn of(l: &pb::ShardLease) -> Self {
        Self {
            shard_id: l.shard_id.clone().into(),
            batch_id: l.batch_id.clone().into(),
            scene_id: l.scene_id.clone().into(),
            attempt: l.attempt,
        }
    }

    /// The scene this shard belongs to.
    pub fn scene(&self) -> SceneRef {
        SceneRef {
            batch: self.batch_id.clone(),
            scene: self.scene_id.clone(),
        }
    }
}

/// Decodes a lease's scenario window: the encoded `Scenario` message the lease carries.
pub fn decode_scenario(wire: &[u8]) -> Result<Scenario, ShardError> {
    let message = pb::Scenario::decode(wire)
        .map_err(|e| lease_err("scenario", format!("not an encoded Scenario: {e}")))?;
    Scenario::try_from(&message).map_err(|e| violations(e.under("scenario")))
}

/// Decodes a message over its defaults, adding its violations to `v` under `path` (the
/// lease is refused when any were found, see [`ShardTask::with_scenario`]).
fn collect<'a, W, T>(wire: &'a W, path: &str, v: &mut Violations) -> T
where
    T: TryFrom<&'a W, Error = Violations> + Default,
{
    T::try_from(wire).unwrap_or_else(|e| {
        v.extend_under(path, e);
        T::default()
    })
}

impl ShardTask {
    /// Decodes a lease that carries its scenario window; `batch` is the worker's batched-unroll
    /// size (it does not change any result, only how many combinations share a policy call).
    pub fn from_lease(l: &pb::ShardLease, batch: usize) -> Result<Self, ShardError> {
        let wire = l
            .scenario
            .as_ref()
            .ok_or_else(|| lease_err("scenario", "required"))?;
        Self::with_scenario(l, batch, Arc::new(decode_scenario(wire)?))
    }

    /// Decodes the rest of a lease whose window was resolved already (see
    /// [`super::scenarios::ScenarioCache`]); the lease's own `scenario` field is not read.
    pub fn with_scenario(
        l: &pb::ShardLease,
        batch: usize,
        scenario: Arc<Scenario>,
    ) -> Result<Self, ShardError> {
        let mut v = Violations::default();
        let palette =
            binary_palette(l.cautious.as_ref(), l.aggressive.as_ref()).unwrap_or_else(|e| {
                v.append(e);
                BinaryPalette::default()
            });
        let w = l
            .cost_weights
            .as_ref()
            .ok_or_else(|| lease_err("cost_weights", "required"))?;
        let (Some(distance), Some(accidents)) = (w.distance, w.accidents) else {
            return Err(lease_err("cost_weights", "both weights must be set"));
        };
        if !(distance.is_finite() && accidents.is_finite()) {
            return Err(lease_err("cost_weights", "must be finite"));
        }
        let metrics = match &l.metrics {
            Some(m) => collect::<_, MetricsConfig>(m, "metrics", &mut v),
            None => MetricsConfig::default(),
        };
        if l.agent_track_ids.len() > 63 {
            return Err(lease_err(
                "agent_track_ids",
                format!("{} agents (at most 63)", l.agent_track_ids.len()),
            ));
        }
        if l.policy_version.is_empty() {
            return Err(lease_err("policy_version", "required"));
        }
        if !v.is_empty() {
            return Err(violations(v));
        }
        Ok(Self {
            key: ShardKey::of(l),
            scenario,
            agents: l.agent_track_ids.iter().map(|t| TrackId(*t)).collect(),
            config: SearchConfig {
                palette,
                weights: CostWeights {
                    distance,
                    accidents,
                },
                metrics,
                batch,
                ..SearchConfig::default()
            },
            policy: PolicyRef {
                version: l.policy_version.clone().into(),
                sha256: l.policy_sha256.to_ascii_lowercase(),
            },
            range: l.combination_start..l.combination_end,
            series: SeriesKept::from_keep(l.keep_series),
        })
    }
}

/// Encodes a shard's results for CompleteShard as columns, with the per-frame series of the
/// combinations `series` keeps, what its unroll did (`profile`) and its wall-clock `seconds`.
pub fn results_to_pb(
    results: &[CombinationResult],
    series: SeriesKept,
    profile: &SearchProfile,
    seconds: f64,
) -> pb::ShardResults {
    pb::ShardResults {
        results: Vec::new(),
        columns: Some(to_columns(results, series)),
        stats: Some(pb::UnrollStats {
            combination_steps: profile.unroll.instance_steps,
            worlds_stepped: profile.unroll.worlds_stepped,
            policy_calls: profile.unroll.policy_calls,
            seconds,
        }),
    }
}
