//! `drfsearch demo`: the main job end to end on an embedded default, with nothing to start or
//! download: synthesise a dataset, search one scenario exhaustively, render the critical unroll.

use crate::common::Steps;
use std::path::PathBuf;

use anyhow::Context;
use drfsearch_sim::scenario::{Scenario, ScenarioConfig};
use drfsearch_sim::zarr::ZarrDataset;

use crate::cmd::search::{SearchArgs, render_critical, search_and_report};
use crate::cmd::synth;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output folder for the dataset and the rendering.
    #[arg(long, default_value = "out/demo", env = "DRFSEARCH_DEMO_OUT")]
    pub out: PathBuf,
    /// Synthetic scenes to generate.
    #[arg(long, default_value_t = 4, env = "DRFSEARCH_DEMO_SCENES")]
    pub scenes: usize,
    /// Seed of the synthetic dataset.
    #[arg(long, default_value_t = 7, env = "DRFSEARCH_DEMO_SEED")]
    pub seed: u64,
    /// Scene to search.
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_SCENE")]
    pub scene: usize,
    /// First frame of the searched window.
    #[arg(long, default_value_t = 30, env = "DRFSEARCH_START")]
    pub start: usize,
    #[command(flatten)]
    pub steps: Steps,
    #[command(flatten)]
    pub search: SearchArgs,
    #[command(flatten)]
    pub ego: crate::common::EgoArgs,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let data = args.out.join("synthetic.zarr");
    let synth_args = synth::Args {
        scenes: args.scenes,
        seed: args.seed,
        frames: 248,
        out: data.clone(),
        compression: "blosc".into(),
        overwrite: true,
    };
    let contents = synth::synthesise(&synth_args)?;
    println!(
        "1. synthesised {} scenes ({} agent observations) into {}",
        contents.scenes.len(),
        contents.agents.len(),
        data.display()
    );

    let ds = ZarrDataset::open(&data)?;
    let scene = ds
        .load_scene(args.scene)
        .with_context(|| format!("loading scene {}", args.scene))?;
    let sc = Scenario::from_scene(
        &scene,
        &ScenarioConfig {
            start_frame: args.start,
            steps: args.steps.count(),
            ..Default::default()
        },
    )?;
    let policy = args.ego.load()?;
    println!(
        "2. searching scene {} from frame {}: 2^{} DRF combinations against ego `{}`\n",
        args.scene,
        args.start,
        args.search.agents,
        policy.name()
    );
    let cfg = args.search.config();
    let report = search_and_report(&sc, policy.as_ref(), &cfg, args.search.threads, false)?;

    let gif = args.out.join("critical.gif");
    render_critical(&sc, policy.as_ref(), &cfg, &report.outcome, &gif)?;
    println!(
        "\n3. the critical unroll is drawn in {} (ego red, DRF agents blue: dark = aggressive, light = cautious)",
        gif.display()
    );
    Ok(())
}
