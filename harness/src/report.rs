//! Table 2 of a retrained version as `drfsearch table` and `drfsearch cycle` print it, from the
//! coordinator's `GetCycleTable` answer: the rows, the collisions by nuPlan category and the
//! paired comparisons with their statistics (rates with 95 % Wilson intervals, exact McNemar
//! p-values, paired differences, what the window count could detect), as text or as JSON.
//! Both commands print the same document, so it is made once, here; so are the other answers
//! the client commands print: a batch and its scenes, a scene's combinations, the training
//! rounds and the registered policies.

use std::fmt::{self, Write};
use std::path::Path;

use drfsearch_proto::v1 as pb;
use drfsearch_sim::metrics::stats::{Power, mcnemar_exact, paired_difference, wilson};
use drfsearch_sim::metrics::{CollisionCategory, Metrics, Summary, Validator};
use drfsearch_sim::search::SearchProfile;
use drfsearch_sim::search::report::{CriticalSummary, Report as WindowsReport, ReportRow};
use drfsearch_sim::search::single::Report;
use drfsearch_worker::policy::checkpoint::Manifest;
use drfsearch_worker::policy::table::{Column, Comparison, PickId, Table2};
use drfsearch_worker::policy::{ModelConfig, Preset};
use drfsearch_worker::service::policy_cache::{KIND_CONSTANT_SPEED, KIND_SCRIPTED};
use serde_json::json;

/// A table in the house style (the binary's tables use the same).
pub fn table(header: &[&str]) -> comfy_table::Table {
    let mut t = comfy_table::Table::new();
    t.load_preset(comfy_table::presets::UTF8_FULL_CONDENSED);
    t.set_header(header.iter().copied());
    t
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

/// The training rounds as JSON, one object per round.
pub fn rounds_json(rounds: &[pb::TrainingRoundInfo]) -> serde_json::Value {
    rounds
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
        .collect()
}

/// The training rounds as a table, one row per round.
pub fn rounds_table(rounds: &[pb::TrainingRoundInfo]) -> comfy_table::Table {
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
    for r in rounds {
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
    t
}

/// Table 2 of every generation: the last one's rows at the top level (what `drfsearch table`
/// prints for its child), every generation's table under `generations`.
pub fn tables_json(tables: &[pb::GetCycleTableResponse]) -> serde_json::Value {
    let mut doc = tables.last().map(table_json).unwrap_or_default();
    doc["generations"] = tables.iter().map(table_json).collect();
    doc
}

/// Critical combination `index` of `agents` DRF agents as letters, agent i (nearest first)
/// `A` aggressive or `c` cautious.
pub fn hex_bits(index: u64, agents: usize) -> String {
    (0..agents)
        .map(|i| if (index >> i) & 1 == 1 { 'A' } else { 'c' })
        .collect()
}

/// A batch and its scenes as JSON (`drfsearch results --json`).
pub fn batch_json(b: &pb::GetBatchResponse) -> serde_json::Value {
    let scenes: Vec<_> = b
        .scenes
        .iter()
        .map(|s| {
            json!({
                "scene_id": s.scene_id, "position": s.position,
                "status": format!("{:?}", s.status()), "scene_index": s.scene_index,
                "start_frame": s.start_frame, "dataset_path": s.dataset_path,
                "agents": s.agent_track_ids,
                "combinations": s.total_combinations, "done": s.done_combinations,
                "critical": s.critical.as_ref().map(|k| json!({
                    "index": k.index, "cost": k.cost,
                    "distance": k.terms.map(|t| t.distance),
                    "accidents": k.terms.map(|t| t.accidents),
                })),
                "error": s.error,
            })
        })
        .collect();
    let summary = b.batch.as_ref().map(|s| {
        json!({"batch_id": s.batch_id, "status": format!("{:?}", s.status()),
               "policy_version": s.policy_version, "agents": s.agents, "steps": s.steps,
               "error": s.error})
    });
    json!({"batch": summary, "scenes": scenes})
}

/// A batch's scenes as a table: status, agents, critical pick.
pub fn batch_table(b: &pb::GetBatchResponse) -> comfy_table::Table {
    let mut t = table(&[
        "pos",
        "scene id",
        "scene",
        "start",
        "status",
        "agents",
        "critical",
        "behaviours",
        "J",
        "accidents",
    ]);
    for s in &b.scenes {
        let k = s.critical.as_ref();
        t.add_row(vec![
            s.position.to_string(),
            s.scene_id.clone(),
            s.scene_index.to_string(),
            s.start_frame.to_string(),
            format!("{:?}", s.status()),
            s.agent_track_ids.len().to_string(),
            k.map(|k| k.index.to_string()).unwrap_or_default(),
            k.map(|k| hex_bits(k.index, s.agent_track_ids.len()))
                .unwrap_or_default(),
            k.map(|k| format!("{:.3}", k.cost)).unwrap_or_default(),
            k.and_then(|k| k.terms)
                .map(|t| t.accidents.to_string())
                .unwrap_or_default(),
        ]);
    }
    t
}

/// One scene's combinations as JSON; `critical`: the scene's critical combination.
pub fn scene_results_json(
    results: &[pb::CombinationResult],
    critical: Option<u64>,
) -> serde_json::Value {
    results
        .iter()
        .map(|r| {
            let mt = r.metrics.as_ref();
            json!({"index": r.index, "cost": r.cost,
                   "distance": r.terms.map(|t| t.distance),
                   "accidents": r.terms.map(|t| t.accidents),
                   "collisions": mt.map(|m| m.collisions.len()),
                   "intervention": mt.and_then(|m| m.intervention).map(|f| json!({
                       "validator": format!("{:?}", f.validator()), "frame": f.frame})),
                   "critical": Some(r.index) == critical})
        })
        .collect::<Vec<_>>()
        .into()
}

/// One scene's combinations as a table, `m` DRF agents.
pub fn scene_results_table(
    results: &[pb::CombinationResult],
    m: usize,
    critical: Option<u64>,
) -> comfy_table::Table {
    let mut t = table(&[
        "index",
        "behaviours",
        "J",
        "distance",
        "accidents",
        "intervention",
        "",
    ]);
    for r in results {
        let mt = r.metrics.as_ref();
        t.add_row(vec![
            r.index.to_string(),
            hex_bits(r.index, m),
            format!("{:.3}", r.cost),
            r.terms
                .map(|t| format!("{:.1}", t.distance))
                .unwrap_or_default(),
            r.terms.map(|t| t.accidents.to_string()).unwrap_or_default(),
            mt.and_then(|m| m.intervention)
                .map(|f| format!("{:?} @ {}", f.validator(), f.frame))
                .unwrap_or_default(),
            if Some(r.index) == critical {
                "critical".into()
            } else {
                String::new()
            },
        ]);
    }
    t
}

/// The preset `m` was built from, when it is one (feature settings aside).
pub fn preset_name(m: &ModelConfig) -> Option<&'static str> {
    [
        (Preset::Small, "small"),
        (Preset::UrbanDriver, "urban-driver"),
    ]
    .into_iter()
    .find(|(p, _)| {
        let p = ModelConfig::preset(*p, m.head);
        (p.d_model, p.subgraph_layers, p.heads, p.mlp_hidden)
            == (m.d_model, m.subgraph_layers, m.heads, m.mlp_hidden)
    })
    .map(|(_, name)| name)
}

/// A short description of a registered manifest: `scripted replay`, `constant-speed`,
/// `il small/spline it 400`, or `unknown` when it is none of those.
pub fn describe(manifest_json: &str) -> String {
    let Ok(v) = serde_json::from_str::<serde_json::Value>(manifest_json) else {
        return "unknown".into();
    };
    match v.get("kind").and_then(|k| k.as_str()) {
        Some(KIND_SCRIPTED) => format!(
            "scripted {}",
            v.get("ego").and_then(|e| e.as_str()).unwrap_or("?")
        ),
        Some(KIND_CONSTANT_SPEED) => KIND_CONSTANT_SPEED.into(),
        Some(other) => format!("unknown kind `{other}`"),
        None => match serde_json::from_value::<Manifest>(v) {
            Ok(m) => format!(
                "il {}/{} it {}",
                preset_name(&m.model)
                    .map(str::to_string)
                    .unwrap_or_else(|| format!("d{}", m.model.d_model)),
                m.model.head.as_str(),
                m.iteration
            ),
            Err(_) => "unknown".into(),
        },
    }
}

/// `bytes` with a binary unit.
pub fn size(bytes: u64) -> String {
    match bytes {
        b if b >= 1 << 20 => format!("{:.1} MiB", b as f64 / (1u64 << 20) as f64),
        b if b >= 1 << 10 => format!("{:.1} KiB", b as f64 / (1u64 << 10) as f64),
        b => format!("{b} B"),
    }
}

/// Milliseconds since the Unix epoch as `YYYY-MM-DD HH:MM:SS` UTC (proleptic Gregorian; the
/// days-to-date step is Howard Hinnant's `civil_from_days`).
pub fn utc(ms: i64) -> String {
    let secs = ms.div_euclid(1000);
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// The registered policies as a table.
pub fn policies_table(policies: &[pb::PolicyInfo]) -> comfy_table::Table {
    let mut t = table(&[
        "version",
        "parent",
        "kind",
        "sha256",
        "size",
        "created (UTC)",
    ]);
    for p in policies {
        t.add_row(vec![
            p.version.clone(),
            p.parent_version.clone(),
            describe(&p.manifest_json),
            p.weights_sha256.chars().take(12).collect(),
            size(p.weights_bytes),
            utc(p.created_unix_ms),
        ]);
    }
    t
}

/// The registered policies as JSON: every field, the manifests parsed.
pub fn policies_json(policies: &[pb::PolicyInfo]) -> serde_json::Value {
    policies
        .iter()
        .map(|p| {
            json!({
                "version": p.version,
                "parent": (!p.parent_version.is_empty()).then_some(&p.parent_version),
                "kind": describe(&p.manifest_json),
                "weights_sha256": p.weights_sha256,
                "weights_bytes": p.weights_bytes,
                "created_unix_ms": p.created_unix_ms,
                "manifest": serde_json::from_str::<serde_json::Value>(&p.manifest_json)
                    .unwrap_or(serde_json::Value::String(p.manifest_json.clone())),
            })
        })
        .collect::<Vec<_>>()
        .into()
}

/// The validator table and headline numbers of one unroll.
pub fn metrics(out: &mut impl Write, m: &Metrics) -> fmt::Result {
    let mut t = table(&["validator", "verdict", "first frame", "intervention"]);
    for v in Validator::ALL {
        let f = m.failures.iter().find(|f| f.validator == v);
        let is_int = m.intervention.is_some_and(|i| i.validator == v);
        t.add_row(vec![
            v.as_str().to_string(),
            if f.is_some() {
                "FAIL".to_string()
            } else {
                "pass".to_string()
            },
            f.map(|f| f.frame.to_string()).unwrap_or_default(),
            if is_int {
                "yes".to_string()
            } else {
                String::new()
            },
        ]);
    }
    writeln!(out, "{t}")?;
    let mut t = table(&["metric", "value"]);
    let c = m.first_any_collision();
    t.add_row(vec![
        "first collision".to_string(),
        c.map(|c| {
            format!(
                "{} at frame {} with track {}",
                c.kind.as_str(),
                c.frame,
                c.track_id
            )
        })
        .unwrap_or("none".into()),
    ]);
    t.add_row(vec![
        "max displacement (m)".to_string(),
        format!("{:.2}", m.max_displacement()),
    ]);
    t.add_row(vec![
        "max distance to reference (m)".to_string(),
        format!("{:.2}", m.max_distance_to_reference()),
    ]);
    let (lo, hi) = m
        .speed_difference
        .iter()
        .fold((0.0f64, 0.0f64), |(a, b), &v| (a.min(v), b.max(v)));
    t.add_row(vec![
        "sim - logged speed (m/s)".to_string(),
        format!("{lo:.2} .. {hi:.2}"),
    ]);
    t.add_row(vec![
        "driven distance (m)".to_string(),
        format!("{:.2}", m.driven_distance),
    ]);
    t.add_row(vec![
        "before intervention (m)".to_string(),
        format!("{:.2}", m.driven_distance_before_intervention),
    ]);
    if !m.ego_risk.is_empty() {
        let max = m.ego_risk.iter().copied().fold(0.0, f64::max);
        t.add_row(vec!["max ego risk".to_string(), format!("{max:.3e}")]);
        t.add_row(vec![
            "aggressive driving".to_string(),
            m.aggressive_driving.to_string(),
        ]);
    }
    writeln!(out, "{t}")?;
    Ok(())
}

/// `drfsearch search`'s report: the search, the log replay's and the critical combination's
/// metrics, the cost distribution.
pub fn search(out: &mut impl Write, r: &Report) -> fmt::Result {
    let o = &r.outcome;
    writeln!(
        out,
        "scene {} from frame {}, {} steps, ego {}: {} combinations of {} agents in {:.2} s",
        r.scene,
        r.start_frame,
        r.steps,
        r.ego,
        o.results.len(),
        o.agents.len(),
        r.seconds
    )?;
    profile(out, &r.profile)?;
    writeln!(out, "\nlog replay (every agent follows its log):")?;
    metrics(out, &r.log_replay)?;
    let c = o.critical_result();
    writeln!(
        out,
        "\ncritical combination {} (J = {:.2}, distance term {:.2}, accidents {}):",
        c.index, c.cost, c.terms.distance, c.terms.accidents
    )?;
    let mut t = table(&["bit", "track", "behaviour"]);
    for (i, id) in o.agents.iter().enumerate() {
        let aggressive = c.index >> i & 1 == 1;
        t.add_row(vec![
            i.to_string(),
            id.to_string(),
            if aggressive { "aggressive" } else { "cautious" }.to_string(),
        ]);
    }
    writeln!(out, "{t}")?;
    metrics(out, &c.metrics)?;
    let d = &r.distribution;
    writeln!(
        out,
        "\ncost distribution over {} combinations ({} distinct values):",
        o.results.len(),
        d.distinct
    )?;
    let mut t = table(&["min", "p25", "median", "p75", "max", "mean", "std"]);
    t.add_row(
        [d.min, d.p25, d.median, d.p75, d.max, d.mean, d.std]
            .map(|v| format!("{v:.2}"))
            .to_vec(),
    );
    writeln!(out, "{t}")?;
    let accidents = o.results.iter().filter(|r| r.terms.accidents > 0).count();
    writeln!(
        out,
        "combinations with an accident: {accidents} of {}",
        o.results.len()
    )?;
    Ok(())
}

/// Where the search's time went, and how many worlds it stepped.
pub fn profile(out: &mut impl Write, p: &SearchProfile) -> fmt::Result {
    let u = &p.unroll;
    writeln!(
        out,
        "{} distinct worlds stepped of {} combination steps ({:.1} %), {} policy calls",
        u.worlds_stepped,
        u.instance_steps,
        100.0 * u.worlds_stepped as f64 / u.instance_steps.max(1) as f64,
        u.policy_calls
    )?;
    writeln!(
        out,
        "thread time {:.3} s: forward passes {:.3} s, features {:.3} s, rest of the policy {:.3} s, \
         traffic (DRF) {:.3} s, engine {:.3} s, setup {:.3} s, metrics {:.3} s",
        p.busy_s,
        u.forward_s,
        u.features_s,
        (u.plan_s - u.forward_s - u.features_s).max(0.0),
        u.traffic_s,
        u.engine_s,
        p.setup_s,
        p.metrics_s
    )?;
    Ok(())
}

/// Windows listed in the summary table (the most critical first).
const LISTED: usize = 20;

/// `drfsearch critical`'s summary: the windows with an accident, most critical first, and
/// the run's totals; `allow_fewer`, `picks` and `report` as the command was given them.
pub fn critical(
    out: &mut impl Write,
    r: &WindowsReport,
    allow_fewer: bool,
    picks: &Path,
    report: Option<&Path>,
) -> fmt::Result {
    let mut hits: Vec<(&ReportRow, &CriticalSummary)> = r
        .rows
        .iter()
        .filter_map(|row| row.critical.as_ref().map(|c| (row, c)))
        .filter(|(_, c)| c.accidents > 0)
        .collect();
    hits.sort_by(|a, b| a.1.cost.total_cmp(&b.1.cost));
    if !hits.is_empty() {
        let mut t = table(&[
            "scene",
            "start",
            "combination",
            "J",
            "accidents",
            "fails",
            "combinations with accidents",
        ]);
        for (row, c) in hits.iter().take(LISTED) {
            t.add_row(vec![
                row.scene.to_string(),
                row.start_frame.to_string(),
                c.combination.to_string(),
                format!("{:.2}", c.cost),
                c.accidents.to_string(),
                c.failures.join(" "),
                format!("{}/{}", c.combinations_with_accidents, c.combinations),
            ]);
        }
        writeln!(out, "{t}")?;
        if hits.len() > LISTED {
            writeln!(
                out,
                "({} more windows with an accident in the report)",
                hits.len() - LISTED
            )?;
        }
    }
    writeln!(
        out,
        "{} windows of {} steps against {} (M = {}): {} searched, {} skipped ({}){}; {} \
         critical picks with an accident; {:.1} s ({:.2} windows/s)",
        r.windows,
        r.steps,
        r.ego,
        r.agents,
        r.searched,
        r.skipped,
        if allow_fewer {
            "no candidate agent".to_string()
        } else {
            format!("fewer than {} candidate agents", r.agents)
        },
        if r.out_of_scene > 0 {
            format!(", {} starts outside their scene", r.out_of_scene)
        } else {
            String::new()
        },
        r.with_accidents,
        r.seconds,
        r.windows as f64 / r.seconds.max(1e-9)
    )?;
    writeln!(
        out,
        "{} picks written to {}",
        r.picks_written,
        picks.display()
    )?;
    if let Some(p) = report {
        writeln!(out, "report written to {}", p.display())?;
    }
    Ok(())
}

/// What the at-fault rows mean, printed under both tables.
const CATEGORIES_NOTE: &str = "at fault: scenarios with a collision the ego could have avoided \
     (nuPlan's rule: active front, stopped track, or lateral while off its lane corridor); \
     the categories count scenarios with a collision of each kind (each track classified once, \
     at its first contact).";

/// Table 1: the log-replay failures of each policy (`columns`: name and summary), by column
/// and collision category, and what the at-fault rows mean.
pub fn table1(out: &mut impl Write, columns: &[(String, Summary)]) -> fmt::Result {
    let mut header = vec!["metric"];
    header.extend(columns.iter().map(|(n, _)| n.as_str()));
    let mut t = table(&header);
    type Count = fn(&Summary) -> usize;
    let rows: [(&str, Count); 7] = [
        ("collisions front", |s| s.collision_front),
        ("collisions rear", |s| s.collision_rear),
        ("collisions side", |s| s.collision_side),
        ("off-road", |s| s.off_road),
        ("aggressive driving", |s| s.aggressive_driving),
        ("at fault (nuPlan)", |s| s.at_fault),
        ("at-fault collisions", |s| s.at_fault_collisions),
    ];
    for (label, get) in rows {
        let mut row = vec![label.to_string()];
        row.extend(columns.iter().map(|(_, s)| get(s).to_string()));
        t.add_row(row);
    }
    for c in CollisionCategory::ALL {
        let mut row = vec![format!("  {}", c.label())];
        row.extend(columns.iter().map(|(_, s)| s.categories.get(c).to_string()));
        t.add_row(row);
    }
    writeln!(out, "{t}")?;
    writeln!(out, "{CATEGORIES_NOTE}")
}

/// Table 2: each row's failures by column and collision category.
pub fn table2(out: &mut impl Write, t: &Table2) -> fmt::Result {
    let mut header = vec!["scenarios"];
    header.extend(Column::ALL.iter().map(Column::label));
    let mut tab = table(&header);
    for row in &t.rows {
        let mut cells = vec![row.label()];
        cells.extend(Column::ALL.iter().map(|c| row.counts.get(*c).to_string()));
        tab.add_row(cells);
    }
    writeln!(out, "{tab}")?;
    let mut header = vec!["collisions by category"];
    header.extend(CollisionCategory::ALL.iter().map(CollisionCategory::label));
    let mut tab = table(&header);
    for row in &t.rows {
        let mut cells = vec![row.label()];
        cells.extend(
            CollisionCategory::ALL
                .iter()
                .map(|c| row.categories.get(*c).to_string()),
        );
        tab.add_row(cells);
    }
    writeln!(out, "{tab}\n{CATEGORIES_NOTE}")
}

/// Up to `max` ids, then how many more.
fn id_list(ids: &[PickId], max: usize) -> String {
    let mut s: Vec<String> = ids.iter().take(max).map(PickId::to_string).collect();
    if ids.len() > max {
        s.push(format!("... +{}", ids.len() - max));
    }
    s.join(" ")
}

/// The windows on which two policies disagree, by setting and column, with exact McNemar
/// p-values; at most `max` ids listed per cell.
pub fn comparison(out: &mut impl Write, c: &Comparison, max: usize) -> fmt::Result {
    for sc in &c.settings {
        writeln!(
            out,
            "\n{}: windows failing for one policy only (scene/start), exact McNemar test",
            sc.setting.as_str()
        )?;
        let only_a = format!("only {}", c.a);
        let only_b = format!("only {}", c.b);
        let mut tab = table(&["column", &only_a, &only_b, "p-value"]);
        for col in Column::ALL {
            let d = sc.columns.get(col);
            let cell = |ids: &[PickId]| {
                if ids.is_empty() {
                    "0".to_string()
                } else {
                    format!("{}: {}", ids.len(), id_list(ids, max))
                }
            };
            tab.add_row(vec![
                col.label().to_string(),
                cell(&d.a_only),
                cell(&d.b_only),
                format!("{:.4}", d.p_value),
            ]);
        }
        writeln!(out, "{tab}")?;
    }
    Ok(())
}

#[cfg(test)]
mod policy_tests {
    use drfsearch_worker::policy::HeadKind;

    use drfsearch_worker::policy::{ModelConfig, Preset};

    use super::{describe, preset_name, utc};

    #[test]
    fn utc_formats_known_instants() {
        assert_eq!(utc(0), "1970-01-01 00:00:00");
        // 2024-02-29 12:34:56.789 UTC = 1 709 210 096 789 ms (a leap day).
        assert_eq!(utc(1_709_210_096_789), "2024-02-29 12:34:56");
        // One millisecond before the epoch.
        assert_eq!(utc(-1), "1969-12-31 23:59:59");
    }

    #[test]
    fn manifests_are_described_by_kind() {
        assert_eq!(
            describe(r#"{"kind":"scripted","ego":"replay"}"#),
            "scripted replay"
        );
        assert_eq!(describe(r#"{"kind":"constant-speed"}"#), "constant-speed");
        assert_eq!(describe("not json"), "unknown");
        let m = ModelConfig::preset(Preset::UrbanDriver, HeadKind::Waypoints);
        assert_eq!(preset_name(&m), Some("urban-driver"));
    }
}
