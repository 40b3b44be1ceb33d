//! `drfsearch eval`: closed-loop evaluation of one or two policies. Without `--critical`, the
//! seed paper's Table 1 on log-replay windows of a dataset; with `--critical PICKS.json`, its
//! Table 2 on critical scenarios and their log-replay counterparts, and with `--compare` the
//! windows on which the two policies disagree with exact McNemar p-values.

use std::path::{Path, PathBuf};

use anyhow::Context;
use drfsearch_sim::augment::CriticalPick;
use drfsearch_sim::metrics::{CollisionCategory, MetricsConfig, Summary};
use drfsearch_sim::rollout::EgoPolicy;
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::scene::Scene;
use drfsearch_sim::search::SelectionConfig;
use drfsearch_sim::source::SceneSource;
use drfsearch_sim::zarr::ZarrDataset;
use drfsearch_worker::policy::eval::{eval_windows, evaluate_policy_with};
use drfsearch_worker::policy::table::{
    Column, Comparison, PickId, Table2, TableConfig, TableWindow, evaluate_windows_with,
};
use drfsearch_worker::policy::{IlPolicy, InferenceOptions};

use crate::common::{Steps, table};
use crate::progress::Progress;

/// `drfsearch eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Checkpoint folder of the policy to evaluate.
    #[arg(long, env = "DRFSEARCH_POLICY")]
    pub policy: PathBuf,
    /// A second checkpoint, shown side by side (with --critical: and compared window by
    /// window).
    #[arg(long, env = "DRFSEARCH_COMPARE")]
    pub compare: Option<PathBuf>,
    /// Critical picks (JSON: a list of picks, `{"picks": [...]}`, `drfsearch critical` or
    /// `drfsearch results --json` output): print Table 2 on them instead of Table 1.
    #[arg(long, env = "DRFSEARCH_CRITICAL", value_name = "PICKS.json")]
    pub critical: Option<PathBuf>,
    /// Lyft-format zarr dataset (default: the sample).
    #[arg(long, env = "DRFSEARCH_DATA")]
    pub data: Option<PathBuf>,
    #[command(flatten)]
    pub steps: Steps,
    /// Frames between scenario starts (Table 1; default: the scenario length, no overlap).
    #[arg(long, env = "DRFSEARCH_EVAL_STRIDE")]
    pub stride: Option<usize>,
    /// At most this many scenarios, or picks with --critical (0 = all).
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_MAX_SCENARIOS")]
    pub max_scenarios: usize,
    /// Logged frames kept before a pick's window (fewer near the scene start). Keep the
    /// search's value (3 for `search` and `critical`, and batches by default): a DRF agent's
    /// speed limit reads every kept frame, so another value replays a slightly different
    /// scenario.
    #[arg(long, default_value_t = drfsearch_worker::policy::table::HISTORY, env = "DRFSEARCH_HISTORY")]
    pub history: usize,
    /// Picks that give `m` instead of track ids: only vehicles within this distance (m).
    #[arg(long, default_value_t = 60.0, env = "DRFSEARCH_RADIUS")]
    pub radius: f64,
    /// Picks that give `m` instead of track ids: skip vehicles slower than this (m/s).
    #[arg(long, default_value_t = 1.0, env = "DRFSEARCH_MIN_SPEED")]
    pub min_speed: f64,
    /// Discordant windows listed per column in the table (--json lists all).
    #[arg(long, default_value_t = 10, env = "DRFSEARCH_SHOW_IDS")]
    pub show_ids: usize,
    /// Instances per batched forward pass.
    #[arg(long, default_value_t = 64, env = "DRFSEARCH_EVAL_BATCH")]
    pub batch: usize,
    /// Aggressive driving: the ego's perceived risk must exceed this...
    #[arg(long, default_value_t = 1e5, env = "DRFSEARCH_AGGRESSIVE_RISK")]
    pub aggressive_risk: f64,
    /// ... in more than this fraction of the simulated frames (the follow-up's 0.5; 0 = in
    /// any frame, the seed paper's wording).
    #[arg(long, default_value_t = 0.5, env = "DRFSEARCH_AGGRESSIVE_FRACTION")]
    pub aggressive_fraction: f64,
    /// CPU threads for inference.
    #[arg(long, default_value_t = 1, env = "DRFSEARCH_THREADS")]
    pub threads: usize,
    /// Print JSON instead of a table.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let path = crate::dataset::dataset_or_default(args.data.as_deref())?;
    match &args.critical {
        Some(picks) => run_table2(&args, &path, picks),
        None => run_table1(&args, &path),
    }
}

fn load_policy(dir: &Path, threads: usize) -> anyhow::Result<IlPolicy> {
    let opts = InferenceOptions {
        threads,
        ..InferenceOptions::default()
    };
    IlPolicy::load(dir, &opts)
        .with_context(|| format!("loading policy checkpoint {}", dir.display()))
}

/// The policy and, with --compare, the second one.
fn policies(args: &Args) -> anyhow::Result<Vec<IlPolicy>> {
    let mut out = vec![load_policy(&args.policy, args.threads)?];
    if let Some(c) = &args.compare {
        out.push(load_policy(c, args.threads)?);
    }
    Ok(out)
}

fn open(path: &Path) -> anyhow::Result<ZarrDataset> {
    crate::dataset::open("--data", path)
}

/// The validators' thresholds, with the aggressive-driving rule from the flags.
fn metrics_config(args: &Args) -> MetricsConfig {
    MetricsConfig {
        aggressive_driving: drfsearch_sim::drf::AggressiveDrivingConfig {
            threshold: args.aggressive_risk,
            fraction: args.aggressive_fraction,
        },
        ..MetricsConfig::default()
    }
}

fn run_table1(args: &Args, path: &Path) -> anyhow::Result<()> {
    let ds = open(path)?;
    let scenes = (0..ds.num_scenes())
        .map(|i| {
            ds.load_scene(i)
                .with_context(|| format!("{}: loading scene {i}", path.display()))
        })
        .collect::<anyhow::Result<Vec<Scene>>>()?;
    let stride = args.stride.unwrap_or(args.steps.count());
    let mut scenarios: Vec<Scenario> = scenes
        .iter()
        .flat_map(|s| eval_windows(s, args.steps.count(), stride))
        .collect();
    if args.max_scenarios > 0 {
        scenarios.truncate(args.max_scenarios);
    }
    anyhow::ensure!(
        !scenarios.is_empty(),
        "{}: no scenario of {} steps",
        path.display(),
        args.steps.count()
    );
    let mut columns = Vec::new();
    for p in policies(args)? {
        let pb = Progress::bar(scenarios.len() as u64, &format!("{} log replay", p.name()));
        let s = evaluate_policy_with(
            &p,
            &scenarios,
            &metrics_config(args),
            args.batch,
            &mut |n| pb.inc(n as u64),
        )?;
        pb.finish_and_clear();
        columns.push((p.name(), s));
    }
    if args.json {
        let out: Vec<_> = columns
            .iter()
            .map(|(n, s)| serde_json::json!({ "policy": n, "summary": s }))
            .collect();
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "{} log-replay scenarios of {} steps from {}",
        scenarios.len(),
        args.steps.count(),
        path.display()
    );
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
    println!("{t}");
    println!("{CATEGORIES_NOTE}");
    Ok(())
}

/// What the at-fault rows mean, printed under both tables.
const CATEGORIES_NOTE: &str = "at fault: scenarios with a collision the ego could have avoided \
     (nuPlan's rule: active front, stopped track, or lateral while off its lane corridor); \
     the categories count scenarios with a collision of each kind (each track classified once, \
     at its first contact).";

/// Reads the picks and resolves each against its scene of the dataset; every error names the
/// picks file, the pick and the field.
pub fn load_windows(
    picks_path: &Path,
    data: &Path,
    history: usize,
    selection: &SelectionConfig,
    max: usize,
) -> anyhow::Result<Vec<TableWindow>> {
    let file = picks_path.display();
    let mut picks = CriticalPick::load(picks_path).context("reading --critical picks")?;
    anyhow::ensure!(!picks.is_empty(), "{file}: no critical picks");
    if max > 0 {
        picks.truncate(max);
    }
    let ds = open(data)?;
    let n = ds.num_scenes();
    let key = data.display().to_string();
    let mut source = SceneSource::default();
    let mut out = Vec::with_capacity(picks.len());
    for (i, pick) in picks.into_iter().enumerate() {
        anyhow::ensure!(
            pick.scene < n,
            "{file}: pick {i}: scene {} is not in {} ({n} scenes)",
            pick.scene,
            data.display()
        );
        let scene = source
            .scene_in(&key, pick.scene as u32, || ZarrDataset::open(data))
            .with_context(|| format!("{}: loading scene {}", data.display(), pick.scene))?;
        let w = TableWindow::resolve(pick, scene, history, selection)
            .with_context(|| format!("{file}: pick {i}"))?;
        out.push(w);
    }
    Ok(out)
}

fn run_table2(args: &Args, data: &Path, picks: &Path) -> anyhow::Result<()> {
    let selection = SelectionConfig {
        radius: args.radius,
        min_logged_speed: args.min_speed,
        ..SelectionConfig::default()
    };
    let windows = load_windows(picks, data, args.history, &selection, args.max_scenarios)?;
    let cfg = TableConfig {
        batch: args.batch,
        metrics: metrics_config(args),
        ..TableConfig::default()
    };
    let mut outcomes = Vec::new();
    for p in policies(args)? {
        let pb = Progress::bar(
            2 * windows.len() as u64,
            &format!("{} log replay and critical", p.name()),
        );
        let o = evaluate_windows_with(&p, &windows, &cfg, &mut |n| pb.inc(n as u64))?;
        pb.finish_and_clear();
        outcomes.push(o);
    }
    let t = Table2::new(&windows, &outcomes);
    if args.json {
        let out = serde_json::json!({
            "picks": picks.display().to_string(),
            "dataset": data.display().to_string(),
            "table": t,
            "policies": outcomes,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "{} critical scenarios from {} on {}",
        windows.len(),
        picks.display(),
        data.display()
    );
    print_table2(&t);
    if let Some(c) = &t.comparison {
        print_comparison(c, args.show_ids);
    }
    Ok(())
}

fn print_table2(t: &Table2) {
    let mut header = vec!["scenarios"];
    header.extend(Column::ALL.iter().map(Column::label));
    let mut tab = table(&header);
    for row in &t.rows {
        let mut cells = vec![row.label()];
        cells.extend(Column::ALL.iter().map(|c| row.counts.get(*c).to_string()));
        tab.add_row(cells);
    }
    println!("{tab}");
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
    println!("{tab}\n{CATEGORIES_NOTE}");
}

/// Up to `max` ids, then how many more.
fn id_list(ids: &[PickId], max: usize) -> String {
    let mut s: Vec<String> = ids.iter().take(max).map(PickId::to_string).collect();
    if ids.len() > max {
        s.push(format!("... +{}", ids.len() - max));
    }
    s.join(" ")
}

fn print_comparison(c: &Comparison, max: usize) {
    for sc in &c.settings {
        println!(
            "\n{}: windows failing for one policy only (scene/start), exact McNemar test",
            sc.setting.as_str()
        );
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
        println!("{tab}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bad picks name the picks file, the pick and what is wrong; good ones resolve with the
    /// search's window shape.
    #[test]
    fn load_windows_names_the_file_and_field() {
        let data = drfsearch_sim::testdata::require_lyft_sample();
        let dir = tempfile::tempdir().expect("tempdir");
        let sel = SelectionConfig::default();
        let try_picks = |name: &str, json: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, json).expect("write");
            load_windows(&p, &data, 3, &sel, 0).map_err(|e| format!("{e:#}"))
        };
        let ok = try_picks(
            "ok.json",
            r#"[{"scene": 0, "start_frame": 1, "m": 2, "combination": 3},
                {"scene": 0, "start_frame": 30, "steps": 20, "m": 3, "combination": 0}]"#,
        )
        .expect("good picks");
        assert_eq!(ok[0].resolved.scenario.history_len(), 1);
        assert_eq!(ok[1].resolved.scenario.history_len(), 3);
        assert_eq!(ok[1].resolved.scenario.future_len(), 10);
        assert_eq!(ok[1].resolved.agents.len(), 3);
        let cases = [
            (
                "scene.json",
                r#"[{"scene": 7, "start_frame": 10, "m": 2, "combination": 1}]"#,
                "pick 0: scene 7 is not in",
            ),
            (
                "comb.json",
                r#"{"picks": [{"scene": 0, "start_frame": 10, "m": 2, "combination": 1},
                              {"scene": 0, "start_frame": 10, "m": 2, "combination": 4}]}"#,
                "pick 1: pick scene 0 frame 10: combination 4 is not below 2^2",
            ),
            ("empty.json", "[]", "no critical picks"),
            ("field.json", r#"[{"scene": 0}]"#, "pick 0: missing field"),
        ];
        for (name, json, want) in cases {
            let e = try_picks(name, json).expect_err(name);
            assert!(e.contains(name) && e.contains(want), "{name}: {e}");
        }
        let missing = dir.path().join("missing.json");
        let e = format!(
            "{:#}",
            load_windows(&missing, &data, 3, &sel, 0).expect_err("missing")
        );
        assert!(e.contains("missing.json"), "{e}");
    }
}
