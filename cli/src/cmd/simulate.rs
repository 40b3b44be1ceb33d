//! `drfsearch simulate`: one closed-loop unroll with a scripted ego and log-replay agents.

use drfsearch_sim::metrics::{Metrics, MetricsConfig, Validator, evaluate};
use drfsearch_sim::rollout::{Instance, unroll};
use serde::Serialize;

use crate::common::{EgoArgs, ScenarioArgs, table};

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    #[command(flatten)]
    pub ego: EgoArgs,
    /// Print JSON instead of tables.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

#[derive(Debug, Serialize)]
struct Report<'a> {
    scene: usize,
    start_frame: usize,
    steps: usize,
    ego: String,
    metrics: &'a Metrics,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let sc = args.scenario.load()?;
    let policy = args.ego.load()?;
    let mut inst = [Instance::log_replay(&sc)];
    let rollouts = unroll(&mut inst, policy.as_ref())?;
    let m = evaluate(&sc, &rollouts[0], &MetricsConfig::default());
    if args.json {
        let r = Report {
            scene: sc.scene_index,
            start_frame: sc.start_frame,
            steps: sc.steps,
            ego: policy.name(),
            metrics: &m,
        };
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    println!(
        "scene {} from frame {}, {} steps, ego {}",
        sc.scene_index,
        sc.start_frame,
        sc.steps,
        policy.name()
    );
    print_metrics(&m);
    Ok(())
}

/// The validator table and headline numbers of one unroll.
pub fn print_metrics(m: &Metrics) {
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
    println!("{t}");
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
    println!("{t}");
}
