//! The heat-map layer: a scalar field (a DRF risk field, say) as a translucent colour ramp.
//!
//! The field is evaluated at the centre of every `cell_px` x `cell_px` cell into a small pixmap,
//! which is then scaled onto the frame with bilinear filtering: a 4 px grid over an 800 px frame
//! costs 40 000 evaluations, and the field never sees the frame's full resolution.

use tiny_skia::{FilterQuality, Pixmap, PixmapPaint, PremultipliedColorU8, Transform};

use crate::geometry::Vec2;
use crate::render::options::HeatOptions;
use crate::render::style::{heat_alpha, heat_colour};
use crate::render::view::View;

/// Where `v` falls on the logarithmic ramp, `None` when it is not drawn at all.
pub(crate) fn ramp_position(opts: &HeatOptions, v: f64) -> Option<f32> {
    if v.is_nan() || v <= opts.min {
        return None;
    }
    if v >= opts.max {
        return Some(1.0);
    }
    Some(((v / opts.min).ln() / (opts.max / opts.min).ln()) as f32)
}

/// The premultiplied colour of ramp position `u`.
pub(crate) fn ramp_pixel(opts: &HeatOptions, u: f32) -> PremultipliedColorU8 {
    let [r, g, b] = heat_colour(u);
    let a = (heat_alpha(opts.opacity, u) * 255.0)
        .round()
        .clamp(0.0, 255.0);
    let pm = |c: f32| ((c * a / 255.0).round()).min(a) as u8;
    PremultipliedColorU8::from_rgba(pm(r), pm(g), pm(b), a as u8)
        .unwrap_or(PremultipliedColorU8::TRANSPARENT)
}

/// Draws `field` over the whole frame.
pub(crate) fn draw_heat(
    pixmap: &mut Pixmap,
    view: &View,
    opts: &HeatOptions,
    field: &dyn Fn(Vec2) -> f64,
) {
    let cell = opts.cell_px;
    let nx = view.width.div_ceil(cell);
    let ny = view.height.div_ceil(cell);
    let Some(mut grid) = Pixmap::new(nx, ny) else {
        return;
    };
    let mut any = false;
    let half = 0.5 * cell as f64;
    for (k, px) in grid.pixels_mut().iter_mut().enumerate() {
        let (i, j) = (k as u32 % nx, k as u32 / nx);
        let p = view.to_world(i as f64 * cell as f64 + half, j as f64 * cell as f64 + half);
        if let Some(u) = ramp_position(opts, field(p)) {
            *px = ramp_pixel(opts, u);
            any = true;
        }
    }
    if !any {
        return;
    }
    let paint = PixmapPaint {
        quality: if cell > 1 {
            FilterQuality::Bilinear
        } else {
            FilterQuality::Nearest
        },
        ..PixmapPaint::default()
    };
    pixmap.draw_pixmap(
        0,
        0,
        grid.as_ref(),
        &paint,
        Transform::from_scale(cell as f32, cell as f32),
        None,
    );
}
