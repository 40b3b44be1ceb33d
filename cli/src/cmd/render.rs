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
    let sc = args.scenario.load()?;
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

/// The same scenario unrolled before and after retraining, side by side as one GIF at `out`
/// (the seed paper's Fig. 4): the DRF agents shaded by their behaviour in `combination`.
pub fn write_before_after(
    scenario: &drfsearch_sim::scenario::Scenario,
    agents: &[drfsearch_sim::TrackId],
    combination: u64,
    before: (&str, &drfsearch_sim::rollout::Rollout),
    after: (&str, &drfsearch_sim::rollout::Rollout),
    out: &std::path::Path,
) -> anyhow::Result<()> {
    use drfsearch_sim::render::{BehaviourLabel, compare};
    let styles: std::collections::BTreeMap<_, _> = agents
        .iter()
        .enumerate()
        .map(|(i, id)| {
            let label = if combination >> i & 1 == 1 {
                BehaviourLabel::Aggressive
            } else {
                BehaviourLabel::Cautious
            };
            (*id, label)
        })
        .collect();
    let panels = [
        compare::Panel::new(scenario, before.1, before.0).with_track_styles(styles.clone()),
        compare::Panel::new(scenario, after.1, after.0).with_track_styles(styles),
    ];
    let cmp = compare::Comparison::new(&panels, &compare::default_options())?;
    cmp.save_gif(out)
        .with_context(|| format!("writing {}", out.display()))?;
    // A still of the moment that matters: the first collision before retraining, or else the
    // last frame.
    let marks = drfsearch_sim::render::collision_marks(scenario, before.1)?;
    let frame = marks
        .iter()
        .map(|m| m.frame)
        .min()
        .map_or(cmp.frames() - 1, |f| (f + 5).min(cmp.frames() - 1));
    let png = out.with_extension("png");
    cmp.save_png(frame, &png)
        .with_context(|| format!("writing {}", png.display()))
}
