//! The camera: world metres (+x right, +y up) to image pixels (+x right, +y down).

use crate::geometry::Vec2;
use crate::render::options::{RenderOptions, ViewMode};
use crate::rollout::Rollout;
use crate::scenario::Scenario;

/// Margin around the paths in a fixed view, as a fraction of their extent (and at least 10 m).
const FIXED_MARGIN: f64 = 0.15;
const FIXED_MARGIN_MIN_M: f64 = 10.0;

/// A world-to-pixel mapping for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct View {
    /// World point at the image centre.
    pub centre: Vec2,
    /// Pixels per metre.
    pub scale: f64,
    pub width: u32,
    pub height: u32,
}

impl View {
    pub fn new(centre: Vec2, metres_per_width: f64, width: u32, height: u32) -> Self {
        Self {
            centre,
            scale: width as f64 / metres_per_width,
            width,
            height,
        }
    }

    /// Pixel coordinates (continuous: pixel `(i, j)` covers `[i, i+1) x [j, j+1)`).
    #[inline]
    pub fn to_px(self, p: Vec2) -> (f32, f32) {
        let x = (p.x - self.centre.x) * self.scale + 0.5 * self.width as f64;
        let y = 0.5 * self.height as f64 - (p.y - self.centre.y) * self.scale;
        (x as f32, y as f32)
    }

    /// The world point under continuous pixel coordinates.
    #[inline]
    pub fn to_world(self, x: f64, y: f64) -> Vec2 {
        Vec2::new(
            self.centre.x + (x - 0.5 * self.width as f64) / self.scale,
            self.centre.y - (y - 0.5 * self.height as f64) / self.scale,
        )
    }

    /// Whether a disc of `radius` metres around `p` can touch the image.
    #[inline]
    pub fn may_show(&self, p: Vec2, radius: f64) -> bool {
        let hw = 0.5 * self.width as f64 / self.scale + radius;
        let hh = 0.5 * self.height as f64 / self.scale + radius;
        (p.x - self.centre.x).abs() <= hw && (p.y - self.centre.y).abs() <= hh
    }

    /// Metres shown across the image width.
    pub fn metres_per_width(&self) -> f64 {
        self.width as f64 / self.scale
    }
}

/// Where the camera looks at step `t`: `fixed` is the precomputed whole-unroll view, if any.
pub(crate) fn frame_view(
    opts: &RenderOptions,
    rollout: &Rollout,
    fixed: Option<View>,
    t: usize,
) -> View {
    match fixed {
        Some(v) => v,
        None => View::new(
            rollout.ego[t].position(),
            opts.metres_per_width,
            opts.width,
            opts.height,
        ),
    }
}

/// The whole-unroll view of [`ViewMode::Fixed`], `None` for [`ViewMode::FollowEgo`].
pub(crate) fn fixed_view(
    opts: &RenderOptions,
    scenario: &Scenario,
    rollout: &Rollout,
) -> Option<View> {
    if opts.view != ViewMode::Fixed {
        return None;
    }
    Some(view_covering(opts, fixed_view_points(scenario, rollout)))
}

/// The points a fixed view must show: the ego's simulated and logged paths.
pub(crate) fn fixed_view_points<'a>(
    scenario: &'a Scenario,
    rollout: &'a Rollout,
) -> impl Iterator<Item = Vec2> + 'a {
    rollout
        .ego
        .iter()
        .map(|p| p.position())
        .chain(scenario.logged_ego_path().map(|p| p.position()))
}

/// A view that covers `points` with a margin, never narrower than `metres_per_width`.
pub(crate) fn view_covering(opts: &RenderOptions, points: impl IntoIterator<Item = Vec2>) -> View {
    let mut lo = Vec2::new(f64::INFINITY, f64::INFINITY);
    let mut hi = Vec2::new(f64::NEG_INFINITY, f64::NEG_INFINITY);
    for p in points {
        lo = lo.inf(&p);
        hi = hi.sup(&p);
    }
    let extent = hi - lo;
    let aspect = opts.width as f64 / opts.height as f64;
    let needed = extent.x.max(extent.y * aspect);
    let margin = (FIXED_MARGIN * needed).max(FIXED_MARGIN_MIN_M);
    let width_m = (needed + 2.0 * margin).max(opts.metres_per_width);
    View::new(0.5 * (lo + hi), width_m, opts.width, opts.height)
}

/// The scale bar's length for a view this many metres wide: the largest 1, 2 or 5 x 10^k
/// metres not above a fifth of the width (10 m for the default 80 m view).
pub fn scale_bar_metres(metres_per_width: f64) -> f64 {
    let target = metres_per_width / 5.0;
    if !(target.is_finite() && target > 0.0) {
        return 0.0;
    }
    let decade = 10f64.powf(target.log10().floor());
    [5.0, 2.0, 1.0]
        .into_iter()
        .map(|m| m * decade)
        .find(|&l| l <= target * (1.0 + 1e-9))
        .unwrap_or(decade)
}
