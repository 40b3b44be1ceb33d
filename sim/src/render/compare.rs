//! Side-by-side renderings: two or more unrolls composed into one frame per step, one GIF.
//!
//! The development cycle ends by showing the same critical scenario before and after
//! retraining, side by side (the seed paper's Fig. 4): did the child policy avoid the crash
//! that the parent drove into? One GIF with both unrolls in lockstep answers that at a glance,
//! where two separate GIFs would drift apart in any viewer.
//!
//! Each [`Panel`] is a scenario, its rollout, a title (`"before: il-49ff… (parent)"`) and the
//! behaviour labels of its DRF agents. Every panel is drawn with the same [`RenderOptions`]
//! (one panel's size), its own labels added over `opts.track_styles`, and the panels are
//! placed left to right, so a frame is `panels × width` pixels wide and `height` high, with a
//! thin dark line between panels. Frame `k` shows step `k` of every panel; a panel whose rollout
//! is shorter holds its last frame, and the GIF has as many frames as the longest rollout.
//!
//! Each panel carries the overlays that `opts.overlays` asks for ([`default_options`] turns
//! them all on): its title, the time and step, the ego's speed, a marker at every collision
//! from its frame on (found as the metrics find collisions, see [`collision_marks`]), the DRF
//! agents shaded by behaviour, and a legend. With [`ViewMode::Fixed`] all panels share one
//! view that covers every panel's ego paths, so a place is at the same pixel in each panel.
//!
//! Frames are rendered in parallel, mapped onto the fixed GIF palette and written in order:
//! the same panels and options give the same bytes on any machine and thread count.
//!
//! ```no_run
//! # use drfsearch_sim::{render, render::compare, scenario::Scenario, rollout::Rollout};
//! # use std::collections::BTreeMap;
//! # fn f(sc: &Scenario, before: &Rollout, after: &Rollout,
//! #      styles: BTreeMap<drfsearch_sim::TrackId, render::BehaviourLabel>)
//! #      -> Result<(), render::RenderError> {
//! let panels = [
//!     compare::Panel::new(sc, before, "before: il-49ff… (parent)")
//!         .with_track_styles(styles.clone()),
//!     compare::Panel::new(sc, after, "after: il-86f8… (child)").with_track_styles(styles),
//! ];
//! compare::save_gif(&panels, &compare::default_options(), "/tmp/before-after.gif")?;
//! # Ok(()) }
//! ```
//!
//! [`collision_marks`]: crate::render::collision_marks

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::Path;

use tiny_skia::{Paint, Pixmap, Rect, Transform};

use crate::geometry::Pose2;
use crate::ids::TrackId;
use crate::render::options::{
    BehaviourLabel, MAX_SIDE_PX, OverlayOptions, RenderOptions, ViewMode,
};
use crate::render::{RenderError, Renderer, encode_gif, gif_palette, style, view, write_file};
use crate::rollout::Rollout;
use crate::scenario::Scenario;

/// Width of the line between panels in pixels at 800 px.
const SEPARATOR_PX: f32 = 2.0;

/// One unroll of a comparison.
#[derive(Debug, Clone)]
pub struct Panel<'a> {
    pub scenario: &'a Scenario,
    pub rollout: &'a Rollout,
    /// Shown at the top of the panel's clock box (cut short with `…` where too long).
    pub title: String,
    /// Behaviour labels of this panel's DRF agents, added over the options' `track_styles`.
    pub track_styles: BTreeMap<TrackId, BehaviourLabel>,
    /// The ego's planned trajectory per step, if any (see [`Renderer::with_planned`]).
    pub planned: Option<&'a [Vec<Pose2>]>,
}

impl<'a> Panel<'a> {
    pub fn new(scenario: &'a Scenario, rollout: &'a Rollout, title: impl Into<String>) -> Self {
        Self {
            scenario,
            rollout,
            title: title.into(),
            track_styles: BTreeMap::new(),
            planned: None,
        }
    }

    /// Labels for the DRF agents (aggressive dark blue, cautious light blue).
    pub fn with_track_styles(mut self, styles: BTreeMap<TrackId, BehaviourLabel>) -> Self {
        self.track_styles = styles;
        self
    }

    pub fn with_planned(mut self, planned: &'a [Vec<Pose2>]) -> Self {
        self.planned = Some(planned);
        self
    }
}

/// Options for a comparison: 640 x 640 px panels, one fixed view for all panels, and every
/// overlay on.
pub fn default_options() -> RenderOptions {
    RenderOptions {
        width: 640,
        height: 640,
        view: ViewMode::Fixed,
        overlays: OverlayOptions::all(),
        ..RenderOptions::default()
    }
}

/// Checked panels, ready to render frames.
#[derive(Debug)]
pub struct Comparison<'a> {
    panels: Vec<Renderer<'a>>,
    opts: RenderOptions,
    frames: usize,
}

impl<'a> Comparison<'a> {
    /// Checks the options (for one panel), that there is at least one panel, that the frame is
    /// not too wide, and that each rollout fits its scenario; a panel's error names the panel
    /// and, for a mismatch, the field.
    pub fn new(panels: &[Panel<'a>], opts: &RenderOptions) -> Result<Self, RenderError> {
        opts.validate()?;
        if panels.is_empty() {
            return Err(RenderError::BadOption {
                field: "panels",
                reason: "a comparison needs at least one panel".into(),
            });
        }
        let total = panels.len() as u64 * opts.width as u64;
        if total > MAX_SIDE_PX as u64 {
            return Err(RenderError::BadOption {
                field: "width",
                reason: format!(
                    "{} panels of {} px make {total} px, above {MAX_SIDE_PX}",
                    panels.len(),
                    opts.width
                ),
            });
        }
        let mut renderers = Vec::with_capacity(panels.len());
        for (index, p) in panels.iter().enumerate() {
            let mut o = opts.clone();
            o.track_styles
                .extend(p.track_styles.iter().map(|(k, v)| (*k, *v)));
            let r = Renderer::with_options(p.scenario, p.rollout, Cow::Owned(o))
                .map_err(|e| RenderError::Panel {
                    index,
                    title: p.title.clone(),
                    cause: Box::new(e),
                })?
                .with_title(p.title.clone());
            renderers.push(match p.planned {
                Some(plan) => r.with_planned(plan),
                None => r,
            });
        }
        if opts.view == ViewMode::Fixed {
            let shared = view::view_covering(
                opts,
                panels
                    .iter()
                    .flat_map(|p| view::fixed_view_points(p.scenario, p.rollout)),
            );
            for r in &mut renderers {
                r.fixed = Some(shared);
            }
        }
        let frames = renderers.iter().map(|r| r.steps() + 1).max().unwrap_or(1);
        Ok(Self {
            panels: renderers,
            opts: opts.clone(),
            frames,
        })
    }

    /// Frames in the GIF: the longest rollout's steps + 1.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// `(width, height)` of a frame in pixels: the panels' widths added up.
    pub fn size(&self) -> (u32, u32) {
        (self.panels.len() as u32 * self.opts.width, self.opts.height)
    }

    /// The panels' renderers, left to right (e.g. for their [`Renderer::collision_marks`]).
    pub fn panels(&self) -> &[Renderer<'a>] {
        &self.panels
    }

    /// Frame `k`: step `k` of every panel, a shorter rollout's last step where it has ended.
    pub fn frame(&self, k: usize) -> Result<Pixmap, RenderError> {
        if k >= self.frames {
            return Err(RenderError::StepOutOfRange {
                t: k,
                steps: self.frames - 1,
            });
        }
        let (w, h) = self.size();
        let mut out = Pixmap::new(w, h).ok_or_else(|| RenderError::BadOption {
            field: "width",
            reason: format!("cannot allocate a {w}x{h} frame"),
        })?;
        let row = self.opts.width as usize * 4;
        let out_row = w as usize * 4;
        for (i, r) in self.panels.iter().enumerate() {
            let panel = r.frame(k.min(r.steps()))?;
            let dst = out.data_mut();
            for (y, src) in panel.data().chunks_exact(row).enumerate() {
                let at = y * out_row + i * row;
                dst[at..at + row].copy_from_slice(src);
            }
        }
        let sep = (SEPARATOR_PX * self.opts.line_scale()).round().max(1.0);
        let mut paint = Paint::default();
        paint.set_color(style::SEPARATOR.to_skia());
        for i in 1..self.panels.len() {
            let x = (i as u32 * self.opts.width) as f32 - (0.5 * sep).floor();
            if let Some(rect) = Rect::from_xywh(x, 0.0, sep, h as f32) {
                out.fill_rect(rect, &paint, Transform::identity(), None);
            }
        }
        Ok(out)
    }

    /// Frame `k` as PNG bytes.
    pub fn png_bytes(&self, k: usize) -> Result<Vec<u8>, RenderError> {
        self.frame(k)?
            .encode_png()
            .map_err(|e| RenderError::Encode {
                format: "PNG",
                cause: Box::new(e),
            })
    }

    /// Writes frame `k` as a PNG file (through a temporary file, renamed into place).
    pub fn save_png(&self, k: usize, path: impl AsRef<Path>) -> Result<(), RenderError> {
        write_file(path.as_ref(), &self.png_bytes(k)?)
    }

    /// Every frame as an endlessly looping GIF, `frame_delay_ms` per frame.
    pub fn gif_bytes(&self) -> Result<Vec<u8>, RenderError> {
        encode_gif(
            &gif_palette(&self.opts),
            self.size(),
            self.opts.frame_delay_ms,
            self.frames,
            |k| self.frame(k),
        )
    }

    /// Writes the GIF (through a temporary file, renamed into place).
    pub fn save_gif(&self, path: impl AsRef<Path>) -> Result<(), RenderError> {
        write_file(path.as_ref(), &self.gif_bytes()?)
    }
}

/// The panels side by side as GIF bytes (see the module docs).
pub fn gif_bytes(panels: &[Panel<'_>], opts: &RenderOptions) -> Result<Vec<u8>, RenderError> {
    Comparison::new(panels, opts)?.gif_bytes()
}

/// Writes the panels side by side as one GIF at `path`, through a temporary file beside it
/// that is renamed into place, so a reader never sees a partial file.
pub fn save_gif(
    panels: &[Panel<'_>],
    opts: &RenderOptions,
    path: impl AsRef<Path>,
) -> Result<(), RenderError> {
    Comparison::new(panels, opts)?.save_gif(path)
}

/// The DRF agents' shading in combination `combination` of `agents` (bit i set: agent i,
/// nearest first, aggressive).
pub fn behaviour_styles(agents: &[TrackId], combination: u64) -> BTreeMap<TrackId, BehaviourLabel> {
    agents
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
        .collect()
}

/// The same scenario unrolled before and after retraining, side by side as one GIF at `out`
/// (the seed paper's Fig. 4), the DRF agents shaded by their behaviour in `combination`, and
/// beside it (`out` with a `.png` extension) a still of the moment that matters: the first
/// collision before retraining, or else the last frame. `before` and `after` are each a
/// panel's title and unroll.
pub fn write_before_after(
    scenario: &Scenario,
    agents: &[TrackId],
    combination: u64,
    before: (&str, &Rollout),
    after: (&str, &Rollout),
    out: &Path,
) -> Result<(), RenderError> {
    let styles = behaviour_styles(agents, combination);
    let panels = [
        Panel::new(scenario, before.1, before.0).with_track_styles(styles.clone()),
        Panel::new(scenario, after.1, after.0).with_track_styles(styles),
    ];
    let cmp = Comparison::new(&panels, &default_options())?;
    cmp.save_gif(out)?;
    let marks = crate::render::collision_marks(scenario, before.1)?;
    let frame = marks
        .iter()
        .map(|m| m.frame)
        .min()
        .map_or(cmp.frames() - 1, |f| (f + 5).min(cmp.frames() - 1));
    cmp.save_png(frame, out.with_extension("png"))
}
