//! Building `ShardLease` messages: the per-scene part (scenario window, agents, palette,
//! weights, metrics config, policy) is read from the database once and cached. The stored
//! window and settings are the wire messages themselves (prost-encoded), so building it is a
//! prost decode, with no domain types in between.

use std::sync::Arc;

use drfsearch_proto::v1 as pb;
use prost::Message;

use crate::error::{Error, Result};
use crate::ids::SceneId;
use crate::state::Coordinator;
use crate::store::corrupt;
use crate::store::leases::{Lease, ScenePayload};

/// The scene-level part of every lease of one scene.
#[derive(Debug, Clone, PartialEq)]
pub struct LeaseTemplate {
    pub batch_id: String,
    pub scenario: pb::Scenario,
    pub agents: Vec<u64>,
    pub aggressive: pb::DrfParams,
    pub cautious: pb::DrfParams,
    pub weights: pb::CostWeights,
    pub metrics: pb::MetricsConfig,
    pub policy_version: String,
    pub policy_sha256: String,
}

pub(crate) async fn template(c: &Coordinator, scene: SceneId) -> Result<Arc<LeaseTemplate>> {
    if let Some(t) = c.cached_payload(scene) {
        return Ok(t);
    }
    let p = c.store.scene_payload(scene).await?;
    // Decoding a window (a few hundred kB) is CPU work: off the runtime that serves polls.
    let t = tokio::task::spawn_blocking(move || build_template(p, scene))
        .await
        .map_err(|e| Error::Internal(format!("building a lease template: {e}")))??;
    let t = Arc::new(t);
    c.cache_payload(scene, t.clone());
    Ok(t)
}

pub(crate) fn build_template(p: ScenePayload, scene: SceneId) -> Result<LeaseTemplate> {
    let scenario = pb::Scenario::decode(p.scenario_pb.as_slice())
        .map_err(|e| corrupt("scene_scenarios", "scenario_pb", scene, e))?;
    let agents: Vec<u64> = serde_json::from_str(&p.agents_json)
        .map_err(|e| corrupt("scenes", "agent_track_ids", scene, e))?;
    let settings = pb::SearchSettings::decode(p.settings_pb.as_slice())
        .map_err(|e| corrupt("batches", "settings_pb", &p.batch.0, e))?;
    // Stored settings state every field (`From<&BatchSettings>`): the behaviours' overrides
    // are the complete DRF parameters a lease carries.
    let batch = p.batch.0;
    let missing =
        |what: &str| corrupt("batches", "settings_pb", &batch, format!("{what} is unset"));
    let palette = settings.palette.ok_or_else(|| missing("palette"))?;
    let behaviour = |b: Option<pb::Behaviour>, path: &str| {
        b.and_then(|b| b.overrides)
            .ok_or_else(|| missing(&format!("palette.{path}.overrides")))
    };
    let template = LeaseTemplate {
        batch_id: String::new(),
        scenario,
        agents,
        aggressive: behaviour(palette.aggressive, "aggressive")?,
        cautious: behaviour(palette.cautious, "cautious")?,
        weights: settings
            .cost_weights
            .ok_or_else(|| missing("cost_weights"))?,
        metrics: settings.metrics.ok_or_else(|| missing("metrics"))?,
        policy_version: p.policy_version,
        policy_sha256: p.weights_sha256,
    };
    Ok(LeaseTemplate {
        batch_id: batch,
        ..template
    })
}

/// The wire lease for a granted shard; `with_scenario: false` leaves out the scenario window
/// (the worker said it holds it).
pub async fn lease_to_pb(
    c: &Coordinator,
    l: &Lease,
    with_scenario: bool,
) -> Result<pb::ShardLease> {
    let t = template(c, l.scene).await?;
    Ok(pb::ShardLease {
        shard_id: l.shard.to_string(),
        attempt: l.attempt,
        deadline_unix_ms: l.deadline_ms,
        batch_id: t.batch_id.clone(),
        scene_id: l.scene.to_string(),
        scenario: with_scenario.then(|| t.scenario.clone()),
        agent_track_ids: t.agents.clone(),
        aggressive: Some(t.aggressive.clone()),
        cautious: Some(t.cautious.clone()),
        cost_weights: Some(t.weights),
        metrics: Some(t.metrics),
        policy_version: t.policy_version.clone(),
        policy_sha256: t.policy_sha256.clone(),
        combination_start: l.start,
        combination_end: l.end,
    })
}
