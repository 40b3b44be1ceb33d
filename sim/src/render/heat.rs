//! The heat-map layer: a scalar field (a DRF risk field, say) as a translucent colour ramp.
//!
//! The field is evaluated at the centre of every `cell_px` x `cell_px` cell into a small grid of
//! colours, which is then scaled onto the frame with bilinear filtering: a 4 px grid over an
//! 800 px frame costs 40 000 evaluations, and the field never sees the frame's full resolution.

use tiny_skia::{Pixmap, PremultipliedColorU8};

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
    let nx = view.width.div_ceil(cell) as usize;
    let ny = view.height.div_ceil(cell) as usize;
    let mut grid = vec![PremultipliedColorU8::TRANSPARENT; nx * ny];
    let mut any = false;
    let half = 0.5 * cell as f64;
    for (k, px) in grid.iter_mut().enumerate() {
        let (i, j) = (k % nx, k / nx);
        let p = view.to_world(i as f64 * cell as f64 + half, j as f64 * cell as f64 + half);
        if let Some(u) = ramp_position(opts, field(p)) {
            *px = ramp_pixel(opts, u);
            any = true;
        }
    }
    if any {
        blend_upscaled(pixmap, &grid, nx, ny, cell);
    }
}

/// Bilinear taps along one axis: for each output pixel the two grid cells and the weight of
/// the second, in 1/256 (cell centres sit at `(k + 0.5) * cell`; the border cells extend).
fn taps(out: u32, n: usize, cell: u32) -> Vec<(usize, usize, u32)> {
    (0..out)
        .map(|x| {
            let g = (x as f64 + 0.5) / cell as f64 - 0.5;
            if g <= 0.0 {
                return (0, 0, 0);
            }
            let k0 = (g.floor() as usize).min(n - 1);
            let k1 = (k0 + 1).min(n - 1);
            (k0, k1, ((g - g.floor()) * 256.0).round() as u32)
        })
        .collect()
}

/// Source-over blends the grid, scaled up bilinearly by `cell`, onto the frame.
///
/// tiny-skia's scaled `draw_pixmap` does the same through its float pipeline at about 13 ms
/// per 800 x 800 frame; this fixed-point loop skips the (many) transparent pixels.
fn blend_upscaled(
    pixmap: &mut Pixmap,
    grid: &[PremultipliedColorU8],
    nx: usize,
    ny: usize,
    cell: u32,
) {
    let (w, h) = (pixmap.width(), pixmap.height());
    let xs = taps(w, nx, cell);
    let ys = taps(h, ny, cell);
    let cells: Vec<[u32; 4]> = grid
        .iter()
        .map(|c| [c.red(), c.green(), c.blue(), c.alpha()].map(u32::from))
        .collect();
    let data = pixmap.data_mut();
    for (y, &(j0, j1, wy)) in ys.iter().enumerate() {
        let (r0, r1) = (
            &cells[j0 * nx..(j0 + 1) * nx],
            &cells[j1 * nx..(j1 + 1) * nx],
        );
        let row = &mut data[y * w as usize * 4..(y + 1) * w as usize * 4];
        for (d, &(i0, i1, wx)) in row.chunks_exact_mut(4).zip(&xs) {
            let q = [&r0[i0], &r0[i1], &r1[i0], &r1[i1]];
            if q.iter().all(|c| c[3] == 0) {
                continue;
            }
            let src = if q[1] == q[0] && q[2] == q[0] && q[3] == q[0] {
                *q[0]
            } else {
                let k = [
                    (256 - wx) * (256 - wy),
                    wx * (256 - wy),
                    (256 - wx) * wy,
                    wx * wy,
                ];
                let mut src = [0u32; 4];
                for (ch, s) in src.iter_mut().enumerate() {
                    let sum = q[0][ch] * k[0] + q[1][ch] * k[1] + q[2][ch] * k[2] + q[3][ch] * k[3];
                    *s = (sum + (1 << 15)) >> 16;
                }
                src
            };
            let inv = 255 - src[3];
            for (o, s) in d.iter_mut().zip(src) {
                *o = (s + div255(*o as u32 * inv)).min(255) as u8;
            }
        }
    }
}

/// `round(v / 255)` for `v <= 255 * 255`, without a division.
#[inline]
fn div255(v: u32) -> u32 {
    (v + 128 + ((v + 128) >> 8)) >> 8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn div255_rounds_like_the_division() {
        for v in 0..=255 * 255 {
            assert_eq!(div255(v), (v + 127) / 255, "{v}");
        }
    }

    #[test]
    fn ramp_is_logarithmic_between_min_and_max() {
        let o = HeatOptions::default();
        assert_eq!(ramp_position(&o, 1.0), None);
        assert_eq!(ramp_position(&o, f64::NAN), None);
        assert_eq!(ramp_position(&o, 1e5), Some(1.0));
        assert_eq!(ramp_position(&o, f64::INFINITY), Some(1.0));
        let mid = ramp_position(&o, 10f64.powf(2.5)).expect("drawn");
        assert!((mid - 0.5).abs() < 1e-6, "{mid}");
    }
}
