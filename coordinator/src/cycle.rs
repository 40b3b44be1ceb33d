//! Re-validation: what the coordinator submits when a training round publishes its child.
//!
//! The point of a round is a policy that handles its critical scenarios better, so the child
//! is measured on exactly those scenarios (the seed paper's Table 2), from windows stored with
//! the searched batch, never re-cut (inline and dataset scenes alike, bit for bit the same):
//! - a *validation* batch against the child: for every job, its scene with only the critical
//!   combination, and the same window in log replay;
//! - a *validation* batch against the parent: the log replays (the parent's critical row is
//!   the searched result itself);
//! - a *search* batch against the child: every combination of the same scenes, whose critical
//!   picks become the next round's jobs while the child's generation is below
//!   `Config::max_generations`.
//!
//! Each batch has an idempotency key derived from the round, its purpose, its policy and the
//! searched batch, so running this twice for a round creates nothing new.

use std::collections::BTreeMap;

use crate::error::Result;
use crate::ids::{BatchId, PolicyVersion, RoundId};
use crate::state::Coordinator;
use crate::store::batches::{BatchOrigin, BatchPurpose, NewBatch, NewScene};
use crate::store::policies::sha256_hex;
use crate::store::rounds::RoundJob;

/// Submits round `round`'s re-validation and search batches for its published `child`;
/// returns their ids (validation first). Called before the round is marked done, so a round
/// reads `done` only once its batches exist.
pub async fn revalidate(
    c: &Coordinator,
    round: &RoundId,
    child: &PolicyVersion,
) -> Result<Vec<BatchId>> {
    let r = c.store.round(round).await?;
    let child = child.clone();
    let jobs = c.store.round_jobs(round).await?;
    // A batch has one set of settings: jobs from several searched batches make one group each.
    let mut by_batch: BTreeMap<BatchId, Vec<RoundJob>> = BTreeMap::new();
    for j in jobs {
        by_batch.entry(j.batch.clone()).or_default().push(j);
    }
    let augment_next = r.generation < c.config.max_generations;
    let mut ids = Vec::new();
    for (searched, jobs) in &by_batch {
        let mut child_scenes = Vec::new();
        let mut parent_scenes = Vec::new();
        let mut search_scenes = Vec::new();
        for j in jobs {
            let p = c.store.scene_payload(j.scene).await?;
            let agents: Vec<u64> = serde_json::from_str(&p.agents_json)
                .map_err(|e| crate::store::corrupt("scenes", "agent_track_ids", j.scene, e))?;
            let scene = |agents: &[u64], combinations, log_replay, job| NewScene {
                dataset_path: j.dataset_path.clone(),
                scene_index: j.scene_index,
                start_frame: j.start_frame,
                scenario_pb: p.scenario_pb.clone(),
                agents: agents.iter().map(|a| drfsearch_sim::TrackId(*a)).collect(),
                combinations,
                log_replay,
                validates_job: job,
            };
            let job = Some(j.id.clone());
            child_scenes.push(scene(
                &agents,
                Some(vec![j.combination]),
                false,
                job.clone(),
            ));
            child_scenes.push(scene(&[], None, true, job.clone()));
            parent_scenes.push(scene(&[], None, true, job));
            search_scenes.push(scene(&agents, None, false, None));
        }
        // The stored settings are explicit in every field, so they resolve to themselves.
        let stored = c.store.batch_settings(searched).await?;
        let settings =
            crate::settings::BatchSettings::resolve(Some(&stored), &c.config).map_err(|v| {
                crate::store::corrupt("batches", "settings_pb", searched, crate::Error::from(v))
            })?;
        let plan = [
            (BatchPurpose::Validation, &child, child_scenes, false),
            (BatchPurpose::Validation, &r.parent, parent_scenes, false),
            (BatchPurpose::Search, &child, search_scenes, augment_next),
        ];
        for (purpose, policy, scenes, augment) in plan {
            let key = batch_key(round, purpose, policy, searched);
            let b = NewBatch {
                id: BatchId::random(),
                label: format!("round {} {} {}", &round.0[..8], purpose.as_str(), policy),
                policy_version: policy.clone(),
                request_sha256: sha256_hex(key.as_bytes()),
                idempotency_key: Some(key),
                settings: settings.clone(),
                scenes,
                shard_size: c.config.shard_size,
                origin: Some(BatchOrigin {
                    round: round.clone(),
                    purpose,
                }),
                augment,
            };
            let inserted = c.store.insert_batch(&b, c.now()).await?;
            tracing::info!(
                round = %round, batch = %inserted.batch_id, purpose = purpose.as_str(),
                policy = %policy, scenes = inserted.scene_ids.len(),
                deduplicated = inserted.deduplicated, "re-validation batch submitted"
            );
            ids.push(inserted.batch_id);
        }
    }
    Ok(ids)
}

/// The idempotency key of one of a round's batches (at most 128 characters).
fn batch_key(
    round: &RoundId,
    purpose: BatchPurpose,
    policy: &PolicyVersion,
    searched: &BatchId,
) -> String {
    let what = format!("{}/{}/{}", purpose.as_str(), policy, searched);
    format!("round-{}-{}", round, &sha256_hex(what.as_bytes())[..32])
}
