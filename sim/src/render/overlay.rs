//! Annotations over the scene: collision markers, the clock box and the legend.
//!
//! A bare top-down frame shows where everything is but not when, how fast, what went wrong or
//! what the colours mean; these overlays add that (see [`OverlayOptions`]), so that a GIF can be
//! read without the code at hand, as the seed paper's Fig. 4 is.
//!
//! Collisions are found exactly as [`crate::metrics::evaluate`] finds them: at every frame the
//! first agent in dataset order whose box meets the ego's ([`detect_collision`]). Each distinct
//! agent the ego hit gets one marker, from the frame of its first collision on, at the midpoint
//! of the two boxes' centres at that frame (for boxes that just touch this lies on or next to
//! the contact). The markers therefore match the metrics' collision series and accident count.
//!
//! [`OverlayOptions`]: crate::render::OverlayOptions

use serde::{Deserialize, Serialize};
use tiny_skia::{FillRule, Paint, PathBuilder, Pixmap, Rect, Stroke, Transform};

use crate::DT;
use crate::geometry::{CollisionKind, Vec2};
use crate::ids::TrackId;
use crate::metrics::detect_collision;
use crate::render::canvas::Canvas;
use crate::render::options::{RenderOptions, Rgb};
use crate::render::style::{self, Style};
use crate::render::text::{Fonts, TextStyle, Weight};
use crate::render::{RenderError, check_shapes};
use crate::rollout::Rollout;
use crate::scenario::Scenario;
use crate::scene::{AgentState, ego_box};

/// Margin of the overlay boxes from the image edge, and padding inside them, at 800 px.
const MARGIN_PX: f32 = 10.0;
const PAD_PX: f32 = 8.0;
/// Collision star radius: this many metres, but at least `STAR_MIN_PX` pixels at 800 px.
const STAR_RADIUS_M: f64 = 1.6;
const STAR_MIN_PX: f32 = 11.0;

/// The first collision of the ego with one agent.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CollisionMark {
    /// Step of the first collision with this agent.
    pub frame: usize,
    pub track_id: TrackId,
    pub kind: CollisionKind,
    /// Where the marker goes (world metres): the midpoint of the ego's and the agent's centres.
    pub at: Vec2,
}

/// The collisions of a rollout, one per agent hit, in the order they happened; an error (naming
/// the field) when the rollout does not fit the scenario.
pub fn collision_marks(
    scenario: &Scenario,
    rollout: &Rollout,
) -> Result<Vec<CollisionMark>, RenderError> {
    check_shapes(scenario, rollout)?;
    Ok(find_collisions(scenario, rollout))
}

/// [`collision_marks`] for a rollout already checked against its scenario.
pub(crate) fn find_collisions(scenario: &Scenario, rollout: &Rollout) -> Vec<CollisionMark> {
    let mut marks: Vec<CollisionMark> = Vec::new();
    let mut agents: Vec<AgentState> = Vec::new();
    for (t, pose) in rollout.ego.iter().enumerate().take(rollout.steps + 1) {
        agents.clear();
        rollout.for_each_agent(scenario, t, |a, _| agents.push(*a));
        let ego = ego_box(pose);
        let Some(hit) = detect_collision(&ego, &agents, t) else {
            continue;
        };
        if marks.iter().any(|m| m.track_id == hit.track_id) {
            continue;
        }
        let Some(agent) = agents.iter().find(|a| a.track_id == hit.track_id) else {
            continue;
        };
        marks.push(CollisionMark {
            frame: t,
            track_id: hit.track_id,
            kind: hit.kind,
            at: 0.5 * (pose.position() + agent.position),
        });
    }
    marks
}

/// The ego's speed at step `t` (m/s), as the policy sees it
/// ([`crate::rollout::StepView::ego_speed`]): from its last displacement, at step 0 the logged
/// speed.
pub(crate) fn ego_speed(scenario: &Scenario, rollout: &Rollout, t: usize) -> f64 {
    if t == 0 {
        scenario.frame(0).ego_speed
    } else {
        (rollout.ego[t].position() - rollout.ego[t - 1].position()).norm() / DT
    }
}

/// An 8-pointed star at each collision that has happened by step `t`.
pub(crate) fn draw_marks(c: &mut Canvas<'_>, marks: &[CollisionMark], t: usize) {
    let r_px = ((STAR_RADIUS_M * c.view.scale) as f32).max(STAR_MIN_PX * c.lw) as f64;
    let r_m = r_px / c.view.scale;
    for m in marks.iter().filter(|m| m.frame <= t) {
        if !c.view.may_show(m.at, r_m) {
            continue;
        }
        let star: Vec<Vec2> = (0..16)
            .map(|k| {
                let a = std::f64::consts::PI * (k as f64) / 8.0 + std::f64::consts::PI / 16.0;
                let r = if k % 2 == 0 { r_m } else { 0.45 * r_m };
                m.at + r * Vec2::new(a.cos(), a.sin())
            })
            .collect();
        c.polygon(&star, style::COLLISION, 1.5);
    }
}

/// What a legend row shows beside its label.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Swatch {
    Box(Style),
    Line(Rgb),
    Star,
}

/// One legend row.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct LegendEntry {
    pub swatch: Swatch,
    pub label: &'static str,
}

/// The legend of a frame drawn with `opts`: the objects always, an unlabelled-agent row only
/// when some controlled agent has no label, the paths and the marker only when drawn.
pub(crate) fn legend_entries(
    opts: &RenderOptions,
    rollout: &Rollout,
    has_planned: bool,
) -> Vec<LegendEntry> {
    let row = |swatch, label| LegendEntry { swatch, label };
    let mut out = vec![
        row(Swatch::Box(style::EGO), "ego"),
        row(Swatch::Box(style::AGGRESSIVE), "aggressive DRF agent"),
        row(Swatch::Box(style::CAUTIOUS), "cautious DRF agent"),
    ];
    if rollout
        .controlled
        .iter()
        .any(|id| !opts.track_styles.contains_key(id))
    {
        out.push(row(Swatch::Box(style::CONTROLLED), "DRF agent (no label)"));
    }
    out.push(row(Swatch::Box(style::REPLAYED), "log-replayed agent"));
    if opts.overlays.collisions {
        out.push(row(Swatch::Star, "collision"));
    }
    if opts.draw_logged_path {
        out.push(row(Swatch::Line(style::LOGGED_PATH), "logged ego path"));
    }
    if opts.draw_simulated_path {
        out.push(row(
            Swatch::Line(style::SIMULATED_PATH),
            "simulated ego path",
        ));
    }
    if opts.draw_planned && has_planned {
        out.push(row(Swatch::Line(style::PLANNED_PATH), "planned trajectory"));
    }
    out
}

fn paint(c: Rgb, anti_alias: bool) -> Paint<'static> {
    let mut p = Paint {
        anti_alias,
        ..Paint::default()
    };
    p.set_color(c.to_skia());
    p
}

/// A pixel-aligned filled rectangle with a `border` px outline inside its edge (0: none).
fn rect(pixmap: &mut Pixmap, x: f32, y: f32, w: f32, h: f32, st: Style, border: f32) {
    let (x, y, w, h) = (x.round(), y.round(), w.round(), h.round());
    if let Some(r) = Rect::from_xywh(x, y, w, h) {
        pixmap.fill_rect(r, &paint(st.fill, false), Transform::identity(), None);
    }
    let border = border.round();
    if border <= 0.0 {
        return;
    }
    let inset = 0.5 * border;
    if let Some(r) = Rect::from_xywh(x + inset, y + inset, w - border, h - border) {
        let path = PathBuilder::from_rect(r);
        let s = Stroke {
            width: border,
            ..Stroke::default()
        };
        pixmap.stroke_path(
            &path,
            &paint(st.outline, false),
            &s,
            Transform::identity(),
            None,
        );
    }
}

/// The text lines of the clock box at step `t`, top to bottom.
pub(crate) fn clock_lines(
    scenario: &Scenario,
    rollout: &Rollout,
    marks: &[CollisionMark],
    t: usize,
) -> Vec<(String, bool)> {
    let mut lines = vec![
        (
            format!("t = {:.1} s   step {t}/{}", t as f64 * DT, rollout.steps),
            false,
        ),
        (
            format!("ego speed {:.1} m/s", ego_speed(scenario, rollout, t)),
            false,
        ),
    ];
    let happened: Vec<&CollisionMark> = marks.iter().filter(|m| m.frame <= t).collect();
    if let Some(first) = happened.first() {
        let more = match happened.len() {
            1 => String::new(),
            n => format!(" (+{} more)", n - 1),
        };
        lines.push((
            format!(
                "collision: {} with track {} at {:.1} s{more}",
                first.kind.as_str(),
                first.track_id.0,
                first.frame as f64 * DT
            ),
            true,
        ));
    }
    lines
}

/// Draws the clock box (title, time, step, speed, collision) in the top-left corner.
pub(crate) fn draw_clock(
    pixmap: &mut Pixmap,
    fonts: &Fonts,
    opts: &RenderOptions,
    title: Option<&str>,
    lines: &[(String, bool)],
) {
    let lw = opts.line_scale();
    let body = TextStyle {
        weight: Weight::Regular,
        px: opts.overlays.text_px * lw,
        colour: style::TEXT,
    };
    let head = TextStyle {
        weight: Weight::Bold,
        px: 1.15 * body.px,
        ..body
    };
    let (margin, pad) = (MARGIN_PX * lw, PAD_PX * lw);
    let max_text = (pixmap.width() as f32 - 2.0 * (margin + pad)).max(0.0);
    let title = title.map(|t| fonts.fit(&head, t, max_text));
    let mut rows: Vec<(TextStyle, String)> = Vec::new();
    if let Some(t) = title.filter(|t| !t.is_empty()) {
        rows.push((head, t));
    }
    for (text, alert) in lines {
        let st = if *alert {
            TextStyle {
                colour: style::COLLISION.outline,
                ..body
            }
        } else {
            body
        };
        rows.push((st, fonts.fit(&st, text, max_text)));
    }
    let at = BoxLayout {
        x: margin,
        y: margin,
        pad,
        lw,
        indent: 0.0,
    };
    draw_rows(pixmap, fonts, &rows, &at, &mut |_, _, _| {});
}

/// Where a box of rows goes and how it is spaced (pixels).
struct BoxLayout {
    /// Top-left corner.
    x: f32,
    y: f32,
    /// Padding inside the border.
    pad: f32,
    /// Line-width factor, for the border.
    lw: f32,
    /// Room left of each row's text for a swatch.
    indent: f32,
}

/// Where a row's swatch goes: the left edge, the row's top and its text height.
#[derive(Clone, Copy)]
struct RowSlot {
    x: f32,
    top: f32,
    px: f32,
}

/// Draws the swatch of row `i` into its slot.
type SwatchFn<'s> = dyn FnMut(&mut Pixmap, usize, RowSlot) + 's;

/// Lays `rows` out in a white box as `at` says; `swatch` draws what goes left of each row's
/// text.
fn draw_rows(
    pixmap: &mut Pixmap,
    fonts: &Fonts,
    rows: &[(TextStyle, String)],
    at: &BoxLayout,
    swatch: &mut SwatchFn<'_>,
) {
    if rows.is_empty() {
        return;
    }
    let (w, h) = box_size(fonts, rows, at.pad, at.indent);
    rect(pixmap, at.x, at.y, w, h, style::LABEL_BOX, at.lw.max(1.0));
    let mut top = (at.y + at.pad).round();
    for (i, (st, s)) in rows.iter().enumerate() {
        let (ascent, _) = fonts.metrics(st);
        let slot = RowSlot {
            x: at.x + at.pad,
            top,
            px: st.px,
        };
        swatch(pixmap, i, slot);
        let text_x = (at.x + at.pad + at.indent).round();
        fonts.draw(pixmap, st, s, text_x, (top + ascent).round());
        top += row_height(st);
    }
}

/// A row's height: its text and a little leading.
fn row_height(st: &TextStyle) -> f32 {
    (1.3 * st.px).ceil()
}

/// The size of the box [`draw_rows`] draws: the widest row and every row's height, padded
/// (the last row's leading is left out).
fn box_size(fonts: &Fonts, rows: &[(TextStyle, String)], pad: f32, indent: f32) -> (f32, f32) {
    let text_w = rows
        .iter()
        .map(|(st, s)| fonts.width(st, s))
        .fold(0.0, f32::max);
    let last = rows.last().map_or(0.0, |(st, _)| 0.3 * st.px);
    let h = rows.iter().map(|(st, _)| row_height(st)).sum::<f32>() + 2.0 * pad - last;
    ((indent + text_w + 2.0 * pad).ceil(), h.ceil())
}

/// Draws the legend in the bottom-right corner.
pub(crate) fn draw_legend(
    pixmap: &mut Pixmap,
    fonts: &Fonts,
    opts: &RenderOptions,
    entries: &[LegendEntry],
) {
    if entries.is_empty() {
        return;
    }
    let lw = opts.line_scale();
    let st = TextStyle {
        weight: Weight::Regular,
        px: opts.overlays.text_px * lw,
        colour: style::TEXT,
    };
    let (margin, pad) = (MARGIN_PX * lw, PAD_PX * lw);
    let sw = (2.0 * st.px).round();
    let indent = sw + 0.6 * st.px;
    let rows: Vec<(TextStyle, String)> =
        entries.iter().map(|e| (st, e.label.to_string())).collect();
    let (w, h) = box_size(fonts, &rows, pad, indent);
    let x = pixmap.width() as f32 - margin - w;
    let y = pixmap.height() as f32 - margin - h;
    let mut draw_swatch = |pm: &mut Pixmap, i: usize, slot: RowSlot| {
        let RowSlot { x: sx, top, px } = slot;
        let mid = top + 0.5 * px;
        match entries[i].swatch {
            Swatch::Box(s) => {
                let bh = (0.6 * px).round();
                rect(pm, sx, mid - 0.5 * bh, sw, bh, s, (1.5 * lw).max(1.0));
            }
            Swatch::Line(c) => {
                let mut pb = PathBuilder::new();
                pb.move_to(sx, mid);
                pb.line_to(sx + sw, mid);
                if let Some(path) = pb.finish() {
                    let s = Stroke {
                        width: 2.5 * lw,
                        ..Stroke::default()
                    };
                    pm.stroke_path(&path, &paint(c, true), &s, Transform::identity(), None);
                }
            }
            Swatch::Star => {
                let r = 0.55 * px;
                let (cx, cy) = (sx + 0.5 * sw, mid);
                let mut pb = PathBuilder::new();
                for k in 0..16 {
                    let a = std::f32::consts::PI * (k as f32) / 8.0 + std::f32::consts::PI / 16.0;
                    let rr = if k % 2 == 0 { r } else { 0.45 * r };
                    let (px_, py_) = (cx + rr * a.cos(), cy - rr * a.sin());
                    if k == 0 {
                        pb.move_to(px_, py_);
                    } else {
                        pb.line_to(px_, py_);
                    }
                }
                pb.close();
                if let Some(path) = pb.finish() {
                    pm.fill_path(
                        &path,
                        &paint(style::COLLISION.fill, true),
                        FillRule::Winding,
                        Transform::identity(),
                        None,
                    );
                    let s = Stroke {
                        width: lw.max(1.0),
                        ..Stroke::default()
                    };
                    pm.stroke_path(
                        &path,
                        &paint(style::COLLISION.outline, true),
                        &s,
                        Transform::identity(),
                        None,
                    );
                }
            }
        }
    };
    let at = BoxLayout {
        x,
        y,
        pad,
        lw,
        indent,
    };
    draw_rows(pixmap, fonts, &rows, &at, &mut draw_swatch);
}
