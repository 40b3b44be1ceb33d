//! `drfsearch rounds`, `drfsearch table` and `drfsearch retrain`: the training rounds of a
//! coordinator, the seed paper's Table 2 for a retrained version (GetCycleTable, the
//! `cycle_table` view), and asking for a round now.

use drfsearch_proto::client::Channel;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;

use crate::cmd::client::{CoordinatorAddr, runtime, status};
use crate::common::table;

/// `drfsearch table`.
#[derive(Debug, clap::Args)]
pub struct TableArgs {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    /// The retrained (child) policy version.
    #[arg(long, env = "DRFSEARCH_POLICY")]
    pub policy: String,
    /// Print JSON instead of a table.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

/// `drfsearch retrain`.
#[derive(Debug, clap::Args)]
pub struct RetrainArgs {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    /// The policy version whose pending augmentation jobs to retrain on.
    #[arg(long, env = "DRFSEARCH_POLICY")]
    pub policy: String,
}

/// `drfsearch rounds`.
#[derive(Debug, clap::Args)]
pub struct RoundsArgs {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    /// Only the rounds retraining this version.
    #[arg(long, env = "DRFSEARCH_POLICY")]
    pub policy: Option<String>,
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

/// Table 2 of `child`.
pub async fn cycle_table(
    c: &mut SearchServiceClient<Channel>,
    child: &str,
) -> anyhow::Result<pb::GetCycleTableResponse> {
    Ok(c.get_cycle_table(pb::GetCycleTableRequest {
        policy_version: child.to_string(),
    })
    .await
    .map_err(|s| status(&format!("reading the cycle table of {child}"), s))?
    .into_inner())
}

/// Table 2 as text: one row per (scenario, policy), one column per failure count.
pub fn render_table(t: &pb::GetCycleTableResponse) -> String {
    let mut out = table(&[
        "scenarios",
        "policy",
        "n",
        "front",
        "rear",
        "side",
        "off-road",
        "aggressive",
        "interventions",
        "at fault",
    ]);
    for r in &t.rows {
        out.add_row(vec![
            r.scenario.clone(),
            format!("{} {}", r.policy, r.policy_version),
            r.scenarios.to_string(),
            r.collision_front.to_string(),
            r.collision_rear.to_string(),
            r.collision_side.to_string(),
            r.off_road.to_string(),
            r.aggressive_driving.to_string(),
            r.interventions.to_string(),
            r.at_fault.to_string(),
        ]);
    }
    let mut categories = table(&[
        "scenarios",
        "policy",
        "classified",
        "stopped ego",
        "stopped track",
        "active front",
        "active rear",
        "active lateral",
    ]);
    for r in &t.rows {
        let c = r.categories.unwrap_or_default();
        categories.add_row(vec![
            r.scenario.clone(),
            format!("{} {}", r.policy, r.policy_version),
            r.classified.to_string(),
            c.stopped_ego.to_string(),
            c.stopped_track.to_string(),
            c.active_front.to_string(),
            c.active_rear.to_string(),
            c.active_lateral.to_string(),
        ]);
    }
    let mut text = String::new();
    if let Some(r) = &t.round {
        text.push_str(&format!(
            "Table 2: {} retrained from {} (round {}, generation {}: {} critical scenarios, {} \
             demonstrations accepted, {} rejected){}\n",
            r.child_version,
            r.parent_version,
            r.round_id,
            r.generation,
            r.jobs,
            r.accepted,
            r.rejected,
            if t.incomplete {
                "; re-validation still running"
            } else {
                ""
            }
        ));
    }
    text.push_str(&out.to_string());
    text.push_str("\ncollisions by nuPlan category (scenarios; at fault: active front, stopped track, lateral off the lane corridor)\n");
    text.push_str(&categories.to_string());
    text.push('\n');
    text
}

/// The rows as JSON (one object per row, with the round).
pub fn table_json(t: &pb::GetCycleTableResponse) -> serde_json::Value {
    let rows: Vec<_> = t
        .rows
        .iter()
        .map(|r| {
            serde_json::json!({
                "scenario": r.scenario, "policy": r.policy, "policy_version": r.policy_version,
                "scenarios": r.scenarios, "collision_front": r.collision_front,
                "collision_rear": r.collision_rear, "collision_side": r.collision_side,
                "off_road": r.off_road, "aggressive_driving": r.aggressive_driving,
                "interventions": r.interventions, "classified": r.classified,
                "at_fault": r.at_fault, "at_fault_collisions": r.at_fault_collisions,
                "categories": r.categories.map(|c| serde_json::json!({
                    "stopped_ego": c.stopped_ego, "stopped_track": c.stopped_track,
                    "active_front": c.active_front, "active_rear": c.active_rear,
                    "active_lateral": c.active_lateral,
                })),
            })
        })
        .collect();
    let round = t.round.as_ref().map(|r| {
        serde_json::json!({
            "round_id": r.round_id, "parent_version": r.parent_version,
            "child_version": r.child_version, "generation": r.generation, "jobs": r.jobs,
            "accepted": r.accepted, "rejected": r.rejected,
        })
    });
    serde_json::json!({ "round": round, "rows": rows, "incomplete": t.incomplete })
}

pub fn run_table(a: TableArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let mut c = a.coordinator.connect().await?;
        let t = cycle_table(&mut c, &a.policy).await?;
        if a.json {
            println!("{}", serde_json::to_string_pretty(&table_json(&t))?);
        } else {
            print!("{}", render_table(&t));
        }
        Ok(())
    })
}

pub fn run_retrain(a: RetrainArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let mut c = a.coordinator.connect().await?;
        let r = c
            .request_training_round(pb::RequestTrainingRoundRequest {
                policy_version: a.policy.clone(),
            })
            .await
            .map_err(|s| status(&format!("requesting a round of {}", a.policy), s))?
            .into_inner();
        println!(
            "{} pending augmentation jobs of {} will be the next training round",
            r.pending_jobs, a.policy
        );
        Ok(())
    })
}

pub fn run_rounds(a: RoundsArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let mut c = a.coordinator.connect().await?;
        let rounds = c
            .list_training_rounds(pb::ListTrainingRoundsRequest {
                parent_version: a.policy.clone().unwrap_or_default(),
            })
            .await
            .map_err(|s| status("listing training rounds", s))?
            .into_inner()
            .rounds;
        if a.json {
            let v: Vec<_> = rounds
                .iter()
                .map(|r| {
                    serde_json::json!({
                        "round_id": r.round_id,
                        "status": pb::RoundStatus::try_from(r.status)
                            .map(|s| s.as_str_name()).unwrap_or("unknown"),
                        "parent_version": r.parent_version, "child_version": r.child_version,
                        "generation": r.generation, "jobs": r.jobs, "accepted": r.accepted,
                        "rejected": r.rejected, "attempts": r.attempts,
                        "last_error": r.last_error,
                        "validation_batch_ids": r.validation_batch_ids,
                        "search_batch_id": r.search_batch_id,
                    })
                })
                .collect();
            println!("{}", serde_json::to_string_pretty(&v)?);
            return Ok(());
        }
        let mut t = table(&[
            "round",
            "status",
            "parent",
            "child",
            "gen",
            "jobs",
            "accepted",
            "rejected",
            "attempts",
            "last error",
        ]);
        for r in &rounds {
            t.add_row(vec![
                r.round_id.clone(),
                pb::RoundStatus::try_from(r.status)
                    .map(|s| {
                        s.as_str_name()
                            .trim_start_matches("ROUND_STATUS_")
                            .to_lowercase()
                    })
                    .unwrap_or_default(),
                r.parent_version.clone(),
                r.child_version.clone(),
                r.generation.to_string(),
                r.jobs.to_string(),
                r.accepted.to_string(),
                r.rejected.to_string(),
                r.attempts.to_string(),
                r.last_error.clone(),
            ]);
        }
        println!("{t}");
        Ok(())
    })
}
