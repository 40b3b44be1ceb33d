//! `drfsearch simulate`: one closed-loop unroll with a scripted ego and log-replay agents.

use drfsearch_sim::metrics::{Metrics, MetricsConfig, evaluate};
use drfsearch_sim::rollout::{Instance, unroll};
use serde::Serialize;

use crate::common::{EgoArgs, ScenarioArgs};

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
    let data = crate::common::dataset(args.scenario.data.as_deref(), None)?;
    let sc = args.scenario.load_from(data.path())?;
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
    let mut text = String::new();
    drfsearch_harness::report::metrics(&mut text, &m)?;
    print!("{text}");
    Ok(())
}
