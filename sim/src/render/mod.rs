//! Top-down pictures of an unroll: PNG frames and animated GIFs.
//!
//! This module owns how a rollout looks; it reads a [`Scenario`] and its [`Rollout`] and never
//! changes them. World +x points right and +y up. The ego is red, controlled (DRF) agents blue
//! (dark blue aggressive, light blue cautious, plain blue unlabelled), log-replayed vehicles
//! grey, other road users lighter grey (pedestrians as discs). Thin lines show the ego's logged
//! path (green), its simulated path so far (dark red) and, where given, its planned trajectory
//! (orange). A scalar field such as a DRF risk field can be drawn underneath as a heat map.
//!
//! Optional overlays ([`OverlayOptions`], all off by default) annotate a frame: a clock box
//! (title, `t = 1.3 s`, `step k/N`, the ego's speed, what it hit), a magenta star where the ego
//! collided (from that frame on, found as the metrics find collisions) and a legend of the
//! colours. Text comes from a bundled font (see `text.rs`).
//!
//! [`compare`] puts two or more unrolls side by side in one GIF: the same critical scenario
//! before and after retraining, for instance, which is how the development cycle ends.
//!
//! Drawing uses tiny-skia (anti-aliased paths); GIF frames are mapped onto one fixed palette
//! (`palette.rs`) rather than quantised one by one, which is fast and deterministic, and are
//! rendered and LZW-compressed in parallel. The same inputs always give the same bytes, on
//! any number of threads.
//!
//! ```no_run
//! # use drfsearch_sim::{render, scenario::Scenario, rollout::Rollout};
//! # fn f(scenario: &Scenario, rollout: &Rollout) -> Result<(), render::RenderError> {
//! let opts = render::RenderOptions::default();
//! render::save_png(scenario, rollout, 0, &opts, "/tmp/frame0.png")?;
//! render::Renderer::new(scenario, rollout, &opts)?
//!     .with_heat(|p| (-p.norm_squared() / 200.0).exp() * 1e4)
//!     .save_gif("/tmp/unroll.gif")?;
//! // The same unroll annotated: clock, speed, collision markers, legend.
//! let annotated = render::RenderOptions {
//!     overlays: render::OverlayOptions::all(),
//!     ..render::RenderOptions::default()
//! };
//! render::Renderer::new(scenario, rollout, &annotated)?
//!     .with_title("il-49ff (parent)")
//!     .save_gif("/tmp/unroll-annotated.gif")?;
//! # Ok(()) }
//! ```

mod canvas;
pub mod compare;
mod error;
mod frame;
mod heat;
mod options;
mod overlay;
mod palette;
mod style;
mod text;
mod view;

#[cfg(test)]
mod overlay_tests;
#[cfg(test)]
mod tests;

use std::borrow::Cow;
use std::path::Path;

use rayon::prelude::*;
use tiny_skia::Pixmap;

use crate::geometry::{Pose2, Vec2};
use crate::rollout::Rollout;
use crate::scenario::Scenario;

pub use error::{BoxError, RenderError};
pub use options::{
    BehaviourLabel, HeatOptions, MAX_SIDE_PX, OverlayOptions, ParseLabelError, ParseRgbError,
    RenderOptions, Rgb, ViewMode,
};
pub use overlay::{CollisionMark, collision_marks};
pub use view::scale_bar_metres;

use overlay::LegendEntry;
use palette::Palette;
use text::Fonts;
use view::View;

/// A scalar field over the world at a step: `(t, point) -> value`.
type StepField<'a> = dyn Fn(usize, Vec2) -> f64 + Send + Sync + 'a;

/// Renders frames of one rollout with checked options and optional overlays.
pub struct Renderer<'a> {
    scenario: &'a Scenario,
    rollout: &'a Rollout,
    opts: Cow<'a, RenderOptions>,
    fixed: Option<View>,
    planned: Option<&'a [Vec<Pose2>]>,
    heat: Option<Box<StepField<'a>>>,
    /// Shown in the clock box.
    title: Option<String>,
    /// The collisions, when an overlay needs them.
    marks: Vec<CollisionMark>,
    /// Loaded when any overlay is on.
    fonts: Option<&'static Fonts>,
}

impl std::fmt::Debug for Renderer<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer")
            .field("scene", &self.scenario.scene_index)
            .field("start_frame", &self.scenario.start_frame)
            .field("steps", &self.rollout.steps)
            .field("opts", &self.opts)
            .field("planned", &self.planned.map(|p| p.len()))
            .field("heat", &self.heat.is_some())
            .field("title", &self.title)
            .field("marks", &self.marks)
            .finish()
    }
}

/// Checks that the rollout was produced from this scenario's window.
pub(crate) fn check_shapes(scenario: &Scenario, rollout: &Rollout) -> Result<(), RenderError> {
    let mismatch = |field, expected, got| {
        Err(RenderError::Mismatch {
            field,
            expected,
            got,
        })
    };
    if rollout.steps != scenario.steps {
        return mismatch("steps", scenario.steps, rollout.steps);
    }
    if rollout.ego.len() != rollout.steps + 1 {
        return mismatch("ego", rollout.steps + 1, rollout.ego.len());
    }
    let states = rollout.controlled.len() * (rollout.steps + 1);
    if rollout.controlled_states.len() != states {
        return mismatch("controlled_states", states, rollout.controlled_states.len());
    }
    Ok(())
}

impl<'a> Renderer<'a> {
    /// Checks the options and that the rollout fits the scenario.
    pub fn new(
        scenario: &'a Scenario,
        rollout: &'a Rollout,
        opts: &'a RenderOptions,
    ) -> Result<Self, RenderError> {
        Self::with_options(scenario, rollout, Cow::Borrowed(opts))
    }

    /// [`Renderer::new`] with options the renderer keeps (a comparison's per-panel copies).
    pub(crate) fn with_options(
        scenario: &'a Scenario,
        rollout: &'a Rollout,
        opts: Cow<'a, RenderOptions>,
    ) -> Result<Self, RenderError> {
        opts.validate()?;
        check_shapes(scenario, rollout)?;
        let o = &opts.overlays;
        let marks = if o.collisions || o.clock {
            overlay::find_collisions(scenario, rollout)
        } else {
            Vec::new()
        };
        let fonts = if o.any() { Some(text::fonts()?) } else { None };
        Ok(Self {
            scenario,
            rollout,
            fixed: view::fixed_view(&opts, scenario, rollout),
            opts,
            planned: None,
            heat: None,
            title: None,
            marks,
            fonts,
        })
    }

    /// A title for the clock box (drawn when `overlays.clock` is set), e.g. the policy's name;
    /// cut short with `…` where the frame is too narrow.
    pub fn with_title(mut self, title: impl Into<String>) -> Self {
        self.title = Some(title.into());
        self
    }

    /// The ego's collisions, one per agent hit (empty unless `overlays.collisions` or
    /// `overlays.clock` is set).
    pub fn collision_marks(&self) -> &[CollisionMark] {
        &self.marks
    }

    /// The ego's planned trajectory at each step, world-frame poses: `planned[t]` is drawn in
    /// frame `t` (when `draw_planned` is set); steps without an entry show none.
    pub fn with_planned(mut self, planned: &'a [Vec<Pose2>]) -> Self {
        self.planned = Some(planned);
        self
    }

    /// A heat map drawn the same in every frame (see [`HeatOptions`] for the colour scale).
    pub fn with_heat(self, field: impl Fn(Vec2) -> f64 + Send + Sync + 'a) -> Self {
        self.with_heat_per_step(move |_, p| field(p))
    }

    /// A heat map that depends on the step, e.g. a risk field of the agents at step `t`.
    pub fn with_heat_per_step(
        mut self,
        field: impl Fn(usize, Vec2) -> f64 + Send + Sync + 'a,
    ) -> Self {
        self.heat = Some(Box::new(field));
        self
    }

    /// The last step; frames are `0..=steps`.
    pub fn steps(&self) -> usize {
        self.rollout.steps
    }

    /// Renders step `t`.
    pub fn frame(&self, t: usize) -> Result<Pixmap, RenderError> {
        if t > self.rollout.steps {
            return Err(RenderError::StepOutOfRange {
                t,
                steps: self.rollout.steps,
            });
        }
        let field = self.heat.as_deref().map(|h| move |p: Vec2| h(t, p));
        let opts: &RenderOptions = &self.opts;
        let legend: Vec<LegendEntry> = if opts.overlays.legend {
            overlay::legend_entries(opts, self.rollout, self.planned.is_some())
        } else {
            Vec::new()
        };
        let overlay = self.fonts.map(|fonts| frame::Overlay {
            fonts,
            title: self.title.as_deref(),
            marks: &self.marks,
            legend: &legend,
        });
        let input = frame::FrameInput {
            scenario: self.scenario,
            rollout: self.rollout,
            opts,
            view: view::frame_view(opts, self.rollout, self.fixed, t),
            t,
            planned: self.planned.and_then(|p| p.get(t)).map(|v| v.as_slice()),
            heat: field.as_ref().map(|f| f as &dyn Fn(Vec2) -> f64),
            overlay,
        };
        frame::draw(&input).ok_or(RenderError::BadOption {
            field: "width",
            reason: format!(
                "cannot allocate a {}x{} frame",
                self.opts.width, self.opts.height
            ),
        })
    }

    /// Step `t` as PNG bytes.
    pub fn png_bytes(&self, t: usize) -> Result<Vec<u8>, RenderError> {
        self.frame(t)?
            .encode_png()
            .map_err(|e| RenderError::Encode {
                format: "PNG",
                cause: Box::new(e),
            })
    }

    /// Writes step `t` as a PNG file.
    pub fn save_png(&self, t: usize, path: impl AsRef<Path>) -> Result<(), RenderError> {
        write_file(path.as_ref(), &self.png_bytes(t)?)
    }

    /// Every step `0..=steps` as an endlessly looping GIF, `frame_delay_ms` per frame.
    pub fn gif_bytes(&self) -> Result<Vec<u8>, RenderError> {
        let opts: &RenderOptions = &self.opts;
        encode_gif(
            &gif_palette(opts),
            (opts.width, opts.height),
            opts.frame_delay_ms,
            self.rollout.steps + 1,
            |t| self.frame(t),
        )
    }

    /// Writes the GIF of every step.
    pub fn save_gif(&self, path: impl AsRef<Path>) -> Result<(), RenderError> {
        write_file(path.as_ref(), &self.gif_bytes()?)
    }
}

/// The GIF palette for frames drawn with `opts` (overlay colours only when overlays are on,
/// so renders without them keep their bytes).
fn gif_palette(opts: &RenderOptions) -> Palette {
    if opts.overlays.any() {
        Palette::with_overlays(opts.background, &opts.heat)
    } else {
        Palette::new(opts.background, &opts.heat)
    }
}

/// An endlessly looping GIF of `count` frames of `size` pixels, rendered, mapped onto `palette`
/// and LZW-compressed in parallel, written in frame order.
fn encode_gif(
    palette: &Palette,
    (width, height): (u32, u32),
    frame_delay_ms: u32,
    count: usize,
    frame: impl Fn(usize) -> Result<Pixmap, RenderError> + Sync,
) -> Result<Vec<u8>, RenderError> {
    let too_big = |field, v: u32| RenderError::BadOption {
        field,
        reason: format!("{v} px does not fit a GIF (at most {} px)", u16::MAX),
    };
    let w = u16::try_from(width).map_err(|_| too_big("width", width))?;
    let h = u16::try_from(height).map_err(|_| too_big("height", height))?;
    let delay = (frame_delay_ms / 10) as u16;
    let frames: Vec<gif::Frame<'static>> = (0..count)
        .into_par_iter()
        .map(|t| {
            let indices = palette.index(&frame(t)?);
            let mut f = gif::Frame::from_indexed_pixels(w, h, indices, None);
            f.delay = delay;
            f.make_lzw_pre_encoded();
            Ok(f)
        })
        .collect::<Result<_, RenderError>>()?;
    let gif_err = |e: gif::EncodingError| RenderError::Encode {
        format: "GIF",
        cause: Box::new(e),
    };
    let mut enc = gif::Encoder::new(Vec::new(), w, h, &palette.rgb_table()).map_err(gif_err)?;
    enc.set_repeat(gif::Repeat::Infinite).map_err(gif_err)?;
    for f in &frames {
        enc.write_lzw_pre_encoded_frame(f).map_err(gif_err)?;
    }
    enc.into_inner().map_err(gif_err)
}

/// Writes `bytes` to a temporary file beside `path`, then renames it over `path`: a reader
/// never sees half a GIF, and a failed write leaves any earlier file in place. Errors name
/// `path`.
fn write_file(path: &Path, bytes: &[u8]) -> Result<(), RenderError> {
    let io = |source| RenderError::Io {
        path: path.to_path_buf(),
        cause: source,
    };
    crate::files::write_atomic(path, bytes).map_err(io)?;
    tracing::debug!(path = %path.display(), bytes = bytes.len(), "wrote rendering");
    Ok(())
}

/// Renders step `t` of a rollout.
pub fn render_frame(
    scenario: &Scenario,
    rollout: &Rollout,
    t: usize,
    opts: &RenderOptions,
) -> Result<Pixmap, RenderError> {
    Renderer::new(scenario, rollout, opts)?.frame(t)
}

/// Writes step `t` of a rollout as a PNG file.
pub fn save_png(
    scenario: &Scenario,
    rollout: &Rollout,
    t: usize,
    opts: &RenderOptions,
    path: impl AsRef<Path>,
) -> Result<(), RenderError> {
    Renderer::new(scenario, rollout, opts)?.save_png(t, path)
}

/// The whole rollout (steps `0..=steps`) as GIF bytes.
pub fn render_gif_bytes(
    scenario: &Scenario,
    rollout: &Rollout,
    opts: &RenderOptions,
) -> Result<Vec<u8>, RenderError> {
    Renderer::new(scenario, rollout, opts)?.gif_bytes()
}

/// Writes the whole rollout as a GIF file.
pub fn save_gif(
    scenario: &Scenario,
    rollout: &Rollout,
    opts: &RenderOptions,
    path: impl AsRef<Path>,
) -> Result<(), RenderError> {
    Renderer::new(scenario, rollout, opts)?.save_gif(path)
}
