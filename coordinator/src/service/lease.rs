//! Building `ShardLease` messages: the per-scene part (scenario window, agents, palette,
//! weights, metrics config, policy) is decoded from the database once and cached.

use std::sync::Arc;

use drfsearch_proto::v1 as pb;
use drfsearch_sim::scenario::Scenario;

use crate::error::{Error, Result};
use crate::ids::SceneId;
use crate::settings::BatchSettings;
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
    // Parsing a window's JSON (about 1 MB) and converting it is CPU work: off the runtime that
    // serves polls.
    let t = tokio::task::spawn_blocking(move || build_template(p, scene))
        .await
        .map_err(|e| Error::Internal(format!("building a lease template: {e}")))??;
    let t = Arc::new(t);
    c.cache_payload(scene, t.clone());
    Ok(t)
}

fn build_template(p: ScenePayload, scene: SceneId) -> Result<LeaseTemplate> {
    let scenario: Scenario =
        serde_json::from_str(&p.scenario_json).map_err(|e| corrupt("scenario", scene, e))?;
    let agents: Vec<u64> =
        serde_json::from_str(&p.agents_json).map_err(|e| corrupt("scene agents", scene, e))?;
    let settings: BatchSettings = serde_json::from_str(&p.settings_json)
        .map_err(|e| corrupt("batch settings", &p.batch, e))?;
    Ok(LeaseTemplate {
        batch_id: p.batch.0,
        scenario: pb::Scenario::from(&scenario),
        agents,
        aggressive: pb::DrfParams::from(&settings.aggressive),
        cautious: pb::DrfParams::from(&settings.cautious),
        weights: pb::CostWeights::from(&settings.cost_weights),
        metrics: pb::MetricsConfig::from(&settings.metrics),
        policy_version: p.policy_version,
        policy_sha256: p.weights_sha256,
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
