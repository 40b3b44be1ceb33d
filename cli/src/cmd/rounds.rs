//! `drfsearch rounds`, `drfsearch table` and `drfsearch retrain`: the training rounds of a
//! coordinator, the seed paper's Table 2 for a retrained version (GetCycleTable, the
//! `cycle_table` view), and asking for a round now.

use drfsearch_proto::client::Channel;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;

use drfsearch_sim::metrics::stats::{Power, mcnemar_exact, paired_difference, wilson};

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

/// Significance level of Table 2's paired comparisons and the power its power line states.
const ALPHA: f64 = 0.01;
const POWER: f64 = 0.8;

/// The columns of a Table 2 row, as `CycleComparison` names them.
fn column(r: &pb::CycleTableRow, name: &str) -> u32 {
    match name {
        "collision_front" => r.collision_front,
        "collision_rear" => r.collision_rear,
        "collision_side" => r.collision_side,
        "off_road" => r.off_road,
        "aggressive_driving" => r.aggressive_driving,
        "interventions" => r.interventions,
        "at_fault" => r.at_fault,
        "at_fault_or_off_road" => r.at_fault_or_off_road,
        _ => 0,
    }
}

fn row<'a>(
    t: &'a pb::GetCycleTableResponse,
    windows: &str,
    scenario: &str,
    policy: &str,
) -> Option<&'a pb::CycleTableRow> {
    t.rows
        .iter()
        .find(|r| r.windows == windows && r.scenario == scenario && r.policy == policy)
}

/// A rate with its 95 % Wilson interval, in percent.
fn rate(k: u32, n: u32) -> String {
    let i = wilson(k as usize, n as usize, 0.95);
    format!(
        "{k}/{n} = {:.1} % [{:.1}, {:.1}]",
        100.0 * k as f64 / n.max(1) as f64,
        100.0 * i.low,
        100.0 * i.high
    )
}

/// The smallest effect `paired` windows can detect at the observed discordant rate.
fn power_line(paired: u32, discordant: u32) -> String {
    let rate = discordant as f64 / paired.max(1) as f64;
    let p = Power::of(paired as usize, rate, ALPHA, POWER);
    let smallest = match p.min_difference {
        Some(d) => format!(
            "the smallest difference detected with {:.0} % power is {:.1} percentage points",
            100.0 * POWER,
            100.0 * d
        ),
        None => "no difference is detectable".to_string(),
    };
    format!(
        "power: {paired} paired windows; p < {ALPHA} needs at least {} discordant windows all one \
         way; at the observed discordant rate ({:.1} %) {smallest}",
        p.min_discordant,
        100.0 * rate
    )
}

/// Table 2 as text: one row per (windows, scenario, policy), one column per failure count,
/// the collisions by nuPlan category, then the child against the control and the parent window
/// by window (McNemar), with rates, 95 % intervals and what the window count could detect.
pub fn render_table(t: &pb::GetCycleTableResponse) -> String {
    let mut out = table(&[
        "windows",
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
            r.windows.clone(),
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
        "windows",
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
            r.windows.clone(),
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
        let control = if r.control_version.is_empty() {
            String::new()
        } else {
            format!(", control {}", r.control_version)
        };
        let windows = if r.held_out_windows == 0 {
            "in-sample windows only (the round's own critical windows)".to_string()
        } else {
            format!(
                "{} held-out windows (scenes no round of the lineage trained on) and the \
                 round's in-sample windows",
                r.held_out_windows
            )
        };
        text.push_str(&format!(
            "Table 2: {} retrained from {}{control} (round {}, generation {}: {} critical \
             scenarios: {} accepted for fine-tuning, {} rejected); {windows}{}\n",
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
    for c in &t.comparisons {
        let (Some(a), Some(b)) = (
            row(t, &c.windows, &c.scenario, &c.a),
            row(t, &c.windows, &c.scenario, &c.b),
        ) else {
            continue;
        };
        let mut cmp = table(&[
            "column",
            &c.a,
            &c.b,
            &format!("{} only", c.a),
            &format!("{} only", c.b),
            "difference [95 %]",
            "McNemar p",
        ]);
        for d in &c.columns {
            let i = paired_difference(
                d.a_only as usize,
                d.b_only as usize,
                c.paired as usize,
                0.95,
            );
            cmp.add_row(vec![
                d.column.clone(),
                rate(column(a, &d.column), a.scenarios),
                rate(column(b, &d.column), b.scenarios),
                d.a_only.to_string(),
                d.b_only.to_string(),
                format!(
                    "{:+.1} pp [{:+.1}, {:+.1}]",
                    100.0 * i.estimate,
                    100.0 * i.low,
                    100.0 * i.high
                ),
                format!("{:.3}", mcnemar_exact(d.a_only as usize, d.b_only as usize)),
            ]);
        }
        text.push_str(&format!(
            "\n{} vs {} on {} {} windows, window by window ({} paired)\n",
            c.a, c.b, c.windows, c.scenario, c.paired
        ));
        text.push_str(&cmp.to_string());
        text.push('\n');
        let at_fault = c
            .columns
            .iter()
            .find(|d| d.column == "at_fault")
            .map_or(0, |d| d.a_only + d.b_only);
        text.push_str(&power_line(c.paired, at_fault));
        text.push_str(" (at-fault column)\n");
    }
    text
}

/// The rows as JSON (one object per row, with the round and the paired comparisons).
pub fn table_json(t: &pb::GetCycleTableResponse) -> serde_json::Value {
    let rows: Vec<_> = t
        .rows
        .iter()
        .map(|r| {
            serde_json::json!({
                "windows": r.windows,
                "scenario": r.scenario, "policy": r.policy, "policy_version": r.policy_version,
                "scenarios": r.scenarios, "collision_front": r.collision_front,
                "collision_rear": r.collision_rear, "collision_side": r.collision_side,
                "off_road": r.off_road, "aggressive_driving": r.aggressive_driving,
                "interventions": r.interventions, "classified": r.classified,
                "at_fault": r.at_fault, "at_fault_collisions": r.at_fault_collisions,
                "at_fault_or_off_road": r.at_fault_or_off_road,
                "categories": r.categories.map(|c| serde_json::json!({
                    "stopped_ego": c.stopped_ego, "stopped_track": c.stopped_track,
                    "active_front": c.active_front, "active_rear": c.active_rear,
                    "active_lateral": c.active_lateral,
                })),
            })
        })
        .collect();
    let comparisons: Vec<_> = t
        .comparisons
        .iter()
        .map(|c| {
            let columns: Vec<_> = c
                .columns
                .iter()
                .map(|d| {
                    let (a, b, n) = (d.a_only as usize, d.b_only as usize, c.paired as usize);
                    let i = paired_difference(a, b, n, 0.95);
                    serde_json::json!({
                        "column": d.column, "a_only": d.a_only, "b_only": d.b_only,
                        "p_value": mcnemar_exact(a, b),
                        "difference": i.estimate, "difference_low": i.low,
                        "difference_high": i.high,
                    })
                })
                .collect();
            serde_json::json!({
                "windows": c.windows, "scenario": c.scenario, "a": c.a, "b": c.b,
                "paired": c.paired, "columns": columns,
            })
        })
        .collect();
    let round = t.round.as_ref().map(|r| {
        serde_json::json!({
            "round_id": r.round_id, "parent_version": r.parent_version,
            "child_version": r.child_version, "control_version": r.control_version,
            "generation": r.generation, "jobs": r.jobs,
            "accepted": r.accepted, "rejected": r.rejected,
            "held_out_windows": r.held_out_windows,
        })
    });
    serde_json::json!({
        "round": round, "rows": rows, "comparisons": comparisons, "incomplete": t.incomplete,
    })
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
                        "control_version": r.control_version,
                        "held_out_windows": r.held_out_windows,
                        "control_search_batch_id": r.control_search_batch_id,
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
            "control",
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
                r.control_version.clone(),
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
