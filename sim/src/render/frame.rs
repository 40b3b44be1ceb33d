//! One frame: the layers of a top-down picture of step `t`, bottom to top.
//!
//! Background, heat map, the ego's logged path, its simulated path so far, the planned
//! trajectory, log-replayed agents, controlled agents, the ego, collision markers, the scale
//! bar, the clock box and the legend (the overlays only when asked for).

use tiny_skia::Pixmap;

use crate::geometry::{Pose2, Vec2};
use crate::render::canvas::Canvas;
use crate::render::heat::draw_heat;
use crate::render::options::RenderOptions;
use crate::render::overlay::{self, CollisionMark, LegendEntry};
use crate::render::style::{self, Style};
use crate::render::text::Fonts;
use crate::render::view::{View, scale_bar_metres};
use crate::rollout::Rollout;
use crate::scenario::Scenario;
use crate::scene::{AgentState, ego_box};

/// Outline widths in pixels at 800 px.
const EGO_OUTLINE_PX: f32 = 2.0;
const AGENT_OUTLINE_PX: f32 = 1.5;
const PATH_PX: f32 = 2.0;
const PLANNED_PX: f32 = 2.5;
/// Pedestrians are at least this big on screen, whatever the zoom.
const PEDESTRIAN_MIN_RADIUS_PX: f32 = 2.5;

/// What one frame needs beyond the options.
pub(crate) struct FrameInput<'a> {
    pub scenario: &'a Scenario,
    pub rollout: &'a Rollout,
    pub opts: &'a RenderOptions,
    pub view: View,
    pub t: usize,
    pub planned: Option<&'a [Pose2]>,
    pub heat: Option<&'a dyn Fn(Vec2) -> f64>,
    pub overlay: Option<Overlay<'a>>,
}

/// What the overlays of one frame need (drawn as `opts.overlays` says).
pub(crate) struct Overlay<'a> {
    pub fonts: &'static Fonts,
    pub title: Option<&'a str>,
    pub marks: &'a [CollisionMark],
    pub legend: &'a [LegendEntry],
}

/// Renders the frame; returns `None` only if the pixmap cannot be allocated.
pub(crate) fn draw(input: &FrameInput<'_>) -> Option<Pixmap> {
    let opts = input.opts;
    let mut pixmap = Pixmap::new(opts.width, opts.height)?;
    pixmap.fill(opts.background.to_skia());
    if let Some(field) = input.heat {
        draw_heat(&mut pixmap, &input.view, &opts.heat, field);
    }
    let mut c = Canvas {
        pixmap: &mut pixmap,
        view: input.view,
        lw: opts.line_scale(),
    };
    if opts.draw_logged_path {
        c.polyline(
            input.scenario.logged_ego_path().map(|p| p.position()),
            style::LOGGED_PATH,
            PATH_PX,
        );
    }
    if opts.draw_simulated_path {
        c.polyline(
            input.rollout.ego[..=input.t].iter().map(|p| p.position()),
            style::SIMULATED_PATH,
            PATH_PX,
        );
    }
    if opts.draw_planned
        && let Some(plan) = input.planned
    {
        c.polyline(
            plan.iter().map(|p| p.position()),
            style::PLANNED_PATH,
            PLANNED_PX,
        );
        let dot = Style {
            fill: style::PLANNED_PATH,
            outline: style::PLANNED_PATH,
        };
        for p in plan {
            c.disc(p.position(), 0.0, 2.0 * PLANNED_PX, dot, 0.0);
        }
    }
    let mut controlled: Vec<AgentState> = Vec::new();
    input
        .rollout
        .for_each_agent(input.scenario, input.t, |a, is_controlled| {
            if is_controlled {
                controlled.push(*a);
            } else {
                draw_agent(&mut c, a, style::replayed_style(a));
            }
        });
    for a in &controlled {
        let label = opts.track_styles.get(&a.track_id).copied();
        draw_agent(&mut c, a, style::controlled_style(label));
    }
    c.heading_box(
        &ego_box(&input.rollout.ego[input.t]),
        style::EGO,
        EGO_OUTLINE_PX,
    );
    let overlays = &opts.overlays;
    if let Some(o) = &input.overlay
        && overlays.collisions
    {
        overlay::draw_marks(&mut c, o.marks, input.t);
    }
    if opts.draw_scale_bar {
        draw_scale_bar(&mut c);
    }
    if let Some(o) = &input.overlay {
        if overlays.clock {
            let lines = overlay::clock_lines(input.scenario, input.rollout, o.marks, input.t);
            overlay::draw_clock(&mut pixmap, o.fonts, opts, o.title, &lines);
        }
        if overlays.legend {
            overlay::draw_legend(&mut pixmap, o.fonts, opts, o.legend);
        }
    }
    Some(pixmap)
}

fn draw_agent(c: &mut Canvas<'_>, a: &AgentState, st: Style) {
    let b = a.bbox();
    if !c.view.may_show(a.position, b.half_diagonal()) {
        return;
    }
    if st == style::PEDESTRIAN {
        let r = 0.5 * a.length.max(a.width).max(0.5);
        c.disc(a.position, r, PEDESTRIAN_MIN_RADIUS_PX, st, 1.0);
    } else if st == style::NON_VEHICLE {
        // Unknown objects' headings mean little (many are static clutter): a plain box.
        c.polygon(&b.corners(), st, AGENT_OUTLINE_PX);
    } else {
        c.heading_box(&b, st, AGENT_OUTLINE_PX);
    }
}

/// A bar of [`scale_bar_metres`] in the bottom-left corner, with end ticks and a middle tick.
fn draw_scale_bar(c: &mut Canvas<'_>) {
    let metres = scale_bar_metres(c.view.metres_per_width());
    let len = (metres * c.view.scale) as f32;
    if len.is_nan() || len <= 1.0 {
        return;
    }
    let lw = c.lw;
    let x0 = 20.0 * lw;
    let y = c.view.height as f32 - 20.0 * lw;
    let tick = 6.0 * lw;
    c.px_line((x0, y), (x0 + len, y), style::SCALE_BAR, 3.0);
    for (x, h) in [(x0, tick), (x0 + 0.5 * len, 0.6 * tick), (x0 + len, tick)] {
        c.px_line((x, y + 1.5 * lw), (x, y - h), style::SCALE_BAR, 2.0);
    }
}
