//! Store rows -> `drfsearch.v1` summaries.

use drfsearch_proto::v1 as pb;

use crate::store::batches::{BatchRow, BatchStatus, SceneRow, SceneStatus};
use crate::store::policies::PolicyRow;

pub fn batch_status(s: BatchStatus) -> pb::BatchStatus {
    match s {
        BatchStatus::Pending => pb::BatchStatus::Pending,
        BatchStatus::Running => pb::BatchStatus::Running,
        BatchStatus::Succeeded => pb::BatchStatus::Succeeded,
        BatchStatus::Failed => pb::BatchStatus::Failed,
        BatchStatus::Cancelled => pb::BatchStatus::Cancelled,
    }
}

pub fn scene_status(s: SceneStatus) -> pb::SceneStatus {
    match s {
        SceneStatus::Pending => pb::SceneStatus::Pending,
        SceneStatus::Running => pb::SceneStatus::Running,
        SceneStatus::Complete => pb::SceneStatus::Complete,
        SceneStatus::Failed => pb::SceneStatus::Failed,
        SceneStatus::Cancelled => pb::SceneStatus::Cancelled,
    }
}

pub fn batch_summary(b: &BatchRow) -> pb::BatchSummary {
    pb::BatchSummary {
        batch_id: b.id.0.clone(),
        label: b.label.clone(),
        status: batch_status(b.status) as i32,
        policy_version: b.policy_version.clone(),
        agents: b.agents,
        steps: b.steps,
        created_unix_ms: b.created_ms,
        updated_unix_ms: b.updated_ms,
        progress: Some(pb::BatchProgress {
            total_combinations: b.total_combinations,
            done_combinations: b.done_combinations,
            total_shards: b.shards,
            pending_shards: b.shards_pending,
            leased_shards: b.shards_leased,
            done_shards: b.shards_done,
            failed_shards: b.shards_failed,
            cancelled_shards: b.shards_cancelled,
            total_scenes: b.scenes,
            complete_scenes: b.scenes_complete,
            failed_scenes: b.scenes_failed,
        }),
        error: b.error.clone().unwrap_or_default(),
    }
}

pub fn scene_summary(s: &SceneRow) -> pb::SceneSummary {
    pb::SceneSummary {
        scene_id: s.id.to_string(),
        position: s.position,
        status: scene_status(s.status) as i32,
        dataset_path: s.dataset_path.clone().unwrap_or_default(),
        scene_index: s.scene_index,
        start_frame: s.start_frame,
        agent_track_ids: s.agents.clone(),
        total_combinations: s.total_combinations,
        done_combinations: s.done_combinations,
        critical: s.critical.as_ref().map(|c| pb::CriticalPick {
            index: c.combination,
            cost: c.cost,
            terms: Some(pb::CostTerms {
                distance: c.distance,
                accidents: c.accidents,
            }),
            augmentation_job_id: c.job_id.clone().unwrap_or_default(),
        }),
        error: s.error.clone().unwrap_or_default(),
    }
}

pub fn policy_info(p: &PolicyRow) -> pb::PolicyInfo {
    pb::PolicyInfo {
        version: p.version.0.clone(),
        manifest_json: p.manifest_json.clone(),
        weights_sha256: p.weights_sha256.clone(),
        weights_bytes: p.weights_bytes,
        created_unix_ms: p.created_ms,
        parent_version: p.parent_version.clone().unwrap_or_default(),
    }
}
