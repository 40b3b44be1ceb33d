//! `drfsearch search`: the exhaustive 2^M DRF search of one scenario, in process.

use std::path::PathBuf;

use drfsearch_sim::render::compare::behaviour_styles;
use drfsearch_sim::render::{RenderOptions, Renderer};
use drfsearch_sim::rollout::EgoPolicy;
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::search::single::Report;
use drfsearch_sim::search::{SearchConfig, SearchOutcome, unroll_combination};

use crate::common::{EgoArgs, ScenarioArgs};
use crate::progress::Progress;

pub use drfsearch_sim::flags::SearchArgs;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    #[command(flatten)]
    pub search: SearchArgs,
    #[command(flatten)]
    pub ego: EgoArgs,
    /// Also render the critical unroll (`.gif` or `.png`).
    #[arg(long, env = "DRFSEARCH_RENDER")]
    pub render: Option<PathBuf>,
    /// Print JSON instead of tables.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let data = crate::common::dataset(args.scenario.data.as_deref(), None)?;
    let sc = args.scenario.load_from(data.path())?;
    let policy = args.ego.load()?;
    let report = search_and_report(
        &sc,
        policy.as_ref(),
        &args.search.config(),
        args.search.threads,
        args.json,
    )?;
    if let Some(out) = &args.render {
        render_critical(
            &sc,
            policy.as_ref(),
            &args.search.config(),
            &report.outcome,
            out,
        )?;
    }
    Ok(())
}

/// Runs the search, prints tables (or JSON) and returns the report.
pub fn search_and_report(
    sc: &Scenario,
    policy: &dyn EgoPolicy,
    cfg: &SearchConfig,
    threads: usize,
    json: bool,
) -> anyhow::Result<Report> {
    let pb = Progress::spinner(&format!(
        "unrolling 2^{} combinations",
        cfg.selection.agents
    ));
    let report = Report::search(sc, policy, cfg, threads)?;
    pb.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let mut text = String::new();
        drfsearch_harness::report::search(&mut text, &report)?;
        print!("{text}");
    }
    Ok(report)
}

/// Re-unrolls the critical combination and renders it, DRF agents shaded by behaviour.
pub fn render_critical(
    sc: &Scenario,
    policy: &dyn EgoPolicy,
    cfg: &SearchConfig,
    outcome: &SearchOutcome,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let rollout = unroll_combination(sc, &outcome.agents, cfg, policy, outcome.critical)?;
    let opts = RenderOptions {
        track_styles: behaviour_styles(&outcome.agents, outcome.critical),
        ..RenderOptions::default()
    };
    let renderer = Renderer::new(sc, &rollout, &opts)?;
    crate::cmd::render::write(&renderer, out, None)
}
