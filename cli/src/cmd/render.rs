//! `drfsearch render`: an unroll as a PNG frame or an animated GIF.

use std::path::PathBuf;

use anyhow::{Context, bail};
use drfsearch_sim::render::{RenderOptions, Renderer};
use drfsearch_sim::rollout::{Instance, unroll};

use crate::common::{EgoArgs, ScenarioArgs};
use crate::progress::Progress;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    #[command(flatten)]
    pub ego: EgoArgs,
    /// Output file: `.png` writes one frame, `.gif` the whole unroll.
    #[arg(long, short, env = "DRFSEARCH_RENDER_OUT")]
    pub out: PathBuf,
    /// Step to draw for a PNG (default: the last).
    #[arg(long, env = "DRFSEARCH_RENDER_FRAME")]
    pub frame: Option<usize>,
    /// Image width and height in pixels.
    #[arg(long, default_value_t = 800, env = "DRFSEARCH_RENDER_SIZE")]
    pub size: u32,
    /// Metres of world across the image.
    #[arg(long, default_value_t = 80.0, env = "DRFSEARCH_RENDER_METRES")]
    pub metres: f64,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let data = crate::common::dataset(args.scenario.data.as_deref(), None)?;
    let sc = args.scenario.load_from(data.path())?;
    let policy = args.ego.load()?;
    let mut inst = [Instance::log_replay(&sc)];
    let rollout = unroll(&mut inst, policy.as_ref())?.remove(0);
    let opts = RenderOptions {
        width: args.size,
        height: args.size,
        metres_per_width: args.metres,
        ..Default::default()
    };
    let renderer = Renderer::new(&sc, &rollout, &opts)?;
    write(&renderer, &args.out, args.frame)
}

/// Writes a PNG or GIF, chosen by the output's extension.
pub fn write(
    renderer: &Renderer<'_>,
    out: &std::path::Path,
    frame: Option<usize>,
) -> anyhow::Result<()> {
    match out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("png") => {
            let t = frame.unwrap_or(renderer.steps());
            renderer
                .save_png(t, out)
                .with_context(|| format!("writing {}", out.display()))?;
        }
        Some("gif") => {
            let pb = Progress::bar(1, "encoding gif");
            renderer
                .save_gif(out)
                .with_context(|| format!("writing {}", out.display()))?;
            pb.finish_and_clear();
        }
        _ => bail!(
            "--out {}: the file name must end in .png or .gif",
            out.display()
        ),
    }
    eprintln!("wrote {}", out.display());
    Ok(())
}
