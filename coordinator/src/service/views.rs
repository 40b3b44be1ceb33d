//! Store rows -> `drfsearch.v1` summaries.

use drfsearch_proto::v1 as pb;

use crate::store::batches::{BatchRow, BatchStatus, SceneRow, SceneStatus};
use crate::store::policies::PolicyRow;
use crate::store::rounds::{CycleComparison, CycleRow, RoundRow, RoundStatus};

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
            combination_steps: b.combination_steps,
            worlds_stepped: b.worlds_stepped,
            policy_calls: b.policy_calls,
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
        combinations: s.combinations.clone().unwrap_or_default(),
        log_replay: s.log_replay,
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
        round_id: p.round_id.clone().unwrap_or_default(),
    }
}

pub fn round_status(s: RoundStatus) -> pb::RoundStatus {
    match s {
        RoundStatus::Pending => pb::RoundStatus::Pending,
        RoundStatus::Leased => pb::RoundStatus::Leased,
        RoundStatus::Done => pb::RoundStatus::Done,
        RoundStatus::Failed => pb::RoundStatus::Failed,
    }
}

pub fn round_info(r: &RoundRow) -> pb::TrainingRoundInfo {
    pb::TrainingRoundInfo {
        round_id: r.id.0.clone(),
        status: round_status(r.status) as i32,
        parent_version: r.parent.0.clone(),
        child_version: r.child.as_ref().map(|c| c.0.clone()).unwrap_or_default(),
        generation: r.generation,
        jobs: r.jobs,
        accepted: r.accepted,
        rejected: r.rejected,
        attempts: r.attempts,
        last_error: r.last_error.clone().unwrap_or_default(),
        validation_batch_ids: r.validation_batches.iter().map(|b| b.0.clone()).collect(),
        search_batch_id: r
            .search_batch
            .as_ref()
            .map(|b| b.0.clone())
            .unwrap_or_default(),
        created_unix_ms: r.created_ms,
        updated_unix_ms: r.updated_ms,
        control_version: r.control.as_ref().map(|c| c.0.clone()).unwrap_or_default(),
        control_search_batch_id: r
            .control_search_batch
            .as_ref()
            .map(|b| b.0.clone())
            .unwrap_or_default(),
        held_out_windows: r.held_out_windows,
    }
}

pub fn cycle_comparison(c: &CycleComparison) -> pb::CycleComparison {
    pb::CycleComparison {
        windows: c.windows.clone(),
        scenario: c.scenario.clone(),
        a: c.a.clone(),
        b: c.b.clone(),
        paired: c.paired,
        columns: c
            .discordant
            .iter()
            .map(|(column, a_only, b_only)| pb::ColumnDiscordance {
                column: (*column).to_string(),
                a_only: *a_only,
                b_only: *b_only,
            })
            .collect(),
    }
}

pub fn cycle_row(r: &CycleRow) -> pb::CycleTableRow {
    pb::CycleTableRow {
        policy: r.policy.clone(),
        policy_version: r.policy_version.clone(),
        scenario: r.scenario.clone(),
        scenarios: r.scenarios,
        collision_front: r.collision_front,
        collision_rear: r.collision_rear,
        collision_side: r.collision_side,
        off_road: r.off_road,
        aggressive_driving: r.aggressive_driving,
        interventions: r.interventions,
        classified: r.classified,
        at_fault: r.at_fault,
        at_fault_collisions: r.at_fault_collisions,
        categories: Some(pb::CategoryCounts::from(&r.categories)),
        windows: r.windows.clone(),
        at_fault_or_off_road: r.at_fault_or_off_road,
    }
}
