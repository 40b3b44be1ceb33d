//! `drfsearch search`: the exhaustive 2^M DRF search of one scenario, in process.

use std::path::PathBuf;
use std::time::Instant;

use drfsearch_sim::metrics::{Metrics, evaluate};
use drfsearch_sim::render::{BehaviourLabel, RenderOptions, Renderer};
use drfsearch_sim::rollout::{EgoPolicy, Instance, Sharing, unroll};
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::search::{
    SearchConfig, SearchOutcome, SearchProfile, SelectionConfig, exhaustive_profiled,
    unroll_combination,
};
use serde::Serialize;

use crate::cmd::simulate::print_metrics;
use crate::common::{EgoArgs, ScenarioArgs, table};
use crate::progress::Progress;

#[derive(Debug, Clone, clap::Args)]
pub struct SearchArgs {
    /// M: agents given a DRF behaviour (2^M combinations).
    #[arg(long, default_value_t = 6, env = "DRFSEARCH_AGENTS")]
    pub agents: usize,
    /// Only vehicles within this distance of the ego at the first frame (m).
    #[arg(long, default_value_t = 60.0, env = "DRFSEARCH_RADIUS")]
    pub radius: f64,
    /// Largest M accepted.
    #[arg(long, default_value_t = 12, env = "DRFSEARCH_MAX_AGENTS")]
    pub max_agents: usize,
    /// Search with fewer agents when the scenario has fewer candidates, instead of failing.
    #[arg(long, env = "DRFSEARCH_ALLOW_FEWER")]
    pub allow_fewer: bool,
    /// Skip vehicles whose logged speed stays below this (m/s): parked cars stay parked.
    #[arg(long, default_value_t = 1.0, env = "DRFSEARCH_MIN_SPEED")]
    pub min_speed: f64,
    /// Weight of the distance term of J.
    #[arg(long, default_value_t = 1.0, env = "DRFSEARCH_W_DISTANCE")]
    pub w_distance: f64,
    /// Weight of the accident term of J.
    #[arg(long, default_value_t = 1.0, env = "DRFSEARCH_W_ACCIDENTS")]
    pub w_accidents: f64,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_THREADS")]
    pub threads: usize,
    /// Combinations per batched unroll (fewer when that gives every thread a batch); sharing,
    /// bigger batches share more worlds.
    #[arg(long, default_value_t = 256, env = "DRFSEARCH_BATCH")]
    pub batch: usize,
    /// Plan combinations whose worlds are still identical once (`exact`) or every combination
    /// at every step (`off`); the results are the same bits either way.
    #[arg(long, value_enum, default_value_t = SharingArg::Exact, env = "DRFSEARCH_SHARING")]
    pub sharing: SharingArg,
}

/// `--sharing` ([`Sharing`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SharingArg {
    Exact,
    Off,
}

impl From<SharingArg> for Sharing {
    fn from(s: SharingArg) -> Self {
        match s {
            SharingArg::Exact => Sharing::Exact,
            SharingArg::Off => Sharing::Off,
        }
    }
}

impl SearchArgs {
    pub fn config(&self) -> SearchConfig {
        SearchConfig {
            selection: SelectionConfig {
                agents: self.agents,
                radius: self.radius,
                max_agents: self.max_agents,
                allow_fewer: self.allow_fewer,
                min_logged_speed: self.min_speed,
            },
            weights: drfsearch_sim::search::CostWeights {
                distance: self.w_distance,
                accidents: self.w_accidents,
            },
            batch: self.batch,
            sharing: self.sharing.into(),
            ..SearchConfig::default()
        }
    }
}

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
    let sc = args.scenario.load()?;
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

/// Statistics of the costs of all combinations.
#[derive(Debug, Serialize)]
pub struct CostDistribution {
    pub min: f64,
    pub p25: f64,
    pub median: f64,
    pub p75: f64,
    pub max: f64,
    pub mean: f64,
    pub std: f64,
    pub distinct: usize,
}

impl CostDistribution {
    pub fn of(costs: &[f64]) -> CostDistribution {
        let mut v = costs.to_vec();
        v.sort_by(f64::total_cmp);
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let std = (v.iter().map(|c| (c - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        let mut distinct = v.clone();
        distinct.dedup();
        CostDistribution {
            min: v[0],
            p25: q(0.25),
            median: q(0.5),
            p75: q(0.75),
            max: v[v.len() - 1],
            mean,
            std,
            distinct: distinct.len(),
        }
    }
}

#[derive(Debug, Serialize)]
pub struct Report {
    pub scene: usize,
    pub start_frame: usize,
    pub steps: usize,
    pub ego: String,
    pub seconds: f64,
    pub log_replay: Metrics,
    pub distribution: CostDistribution,
    /// What the search did and where its time went.
    pub profile: SearchProfile,
    pub outcome: SearchOutcome,
}

/// Runs the search, prints tables (or JSON) and returns the report.
pub fn search_and_report(
    sc: &Scenario,
    policy: &dyn EgoPolicy,
    cfg: &SearchConfig,
    threads: usize,
    json: bool,
) -> anyhow::Result<Report> {
    let mut base = [Instance::log_replay(sc)];
    let log_replay = evaluate(sc, &unroll(&mut base, policy)?[0], &cfg.metrics);
    let pb = Progress::spinner(&format!(
        "unrolling 2^{} combinations",
        cfg.selection.agents
    ));
    let t0 = Instant::now();
    let (outcome, profile) = exhaustive_profiled(sc, policy, cfg, threads)?;
    let seconds = t0.elapsed().as_secs_f64();
    pb.finish_and_clear();
    let costs: Vec<f64> = outcome.results.iter().map(|r| r.cost).collect();
    let report = Report {
        scene: sc.scene_index,
        start_frame: sc.start_frame,
        steps: sc.steps,
        ego: policy.name(),
        seconds,
        log_replay,
        distribution: CostDistribution::of(&costs),
        profile,
        outcome,
    };
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_report(&report);
    }
    Ok(report)
}

fn print_report(r: &Report) {
    let o = &r.outcome;
    println!(
        "scene {} from frame {}, {} steps, ego {}: {} combinations of {} agents in {:.2} s",
        r.scene,
        r.start_frame,
        r.steps,
        r.ego,
        o.results.len(),
        o.agents.len(),
        r.seconds
    );
    print_profile(&r.profile);
    println!("\nlog replay (every agent follows its log):");
    print_metrics(&r.log_replay);
    let c = o.critical_result();
    println!(
        "\ncritical combination {} (J = {:.2}, distance term {:.2}, accidents {}):",
        c.index, c.cost, c.terms.distance, c.terms.accidents
    );
    let mut t = table(&["bit", "track", "behaviour"]);
    for (i, id) in o.agents.iter().enumerate() {
        let aggressive = c.index >> i & 1 == 1;
        t.add_row(vec![
            i.to_string(),
            id.to_string(),
            if aggressive { "aggressive" } else { "cautious" }.to_string(),
        ]);
    }
    println!("{t}");
    print_metrics(&c.metrics);
    let d = &r.distribution;
    println!(
        "\ncost distribution over {} combinations ({} distinct values):",
        o.results.len(),
        d.distinct
    );
    let mut t = table(&["min", "p25", "median", "p75", "max", "mean", "std"]);
    t.add_row(
        [d.min, d.p25, d.median, d.p75, d.max, d.mean, d.std]
            .map(|v| format!("{v:.2}"))
            .to_vec(),
    );
    println!("{t}");
    let accidents = o.results.iter().filter(|r| r.terms.accidents > 0).count();
    println!(
        "combinations with an accident: {accidents} of {}",
        o.results.len()
    );
}

/// Where the search's time went, and how many worlds it stepped.
fn print_profile(p: &SearchProfile) {
    let u = &p.unroll;
    println!(
        "{} distinct worlds stepped of {} combination steps ({:.1} %), {} policy calls",
        u.worlds_stepped,
        u.instance_steps,
        100.0 * u.worlds_stepped as f64 / u.instance_steps.max(1) as f64,
        u.policy_calls
    );
    println!(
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
    );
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
    let mut opts = RenderOptions::default();
    for (i, id) in outcome.agents.iter().enumerate() {
        let label = if outcome.critical >> i & 1 == 1 {
            BehaviourLabel::Aggressive
        } else {
            BehaviourLabel::Cautious
        };
        opts.track_styles.insert(*id, label);
    }
    let renderer = Renderer::new(sc, &rollout, &opts)?;
    crate::cmd::render::write(&renderer, out, None)
}
