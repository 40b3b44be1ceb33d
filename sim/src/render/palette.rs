//! A fixed 256-colour GIF palette and a lookup table from RGB to palette index.
//!
//! A frame holds few colours: the background, the fixed object colours, their anti-aliased
//! blends with the background, and the heat ramp. The palette lists those exactly (plus a grey
//! ramp and a coarse colour cube for everything else), and a 15-bit lookup table maps any pixel
//! to its nearest entry. Building it takes a few milliseconds once per GIF; indexing a frame is
//! one table read per pixel, and the result is the same on every run.

use tiny_skia::Pixmap;

use crate::render::heat::ramp_pixel;
use crate::render::options::{HeatOptions, Rgb};
use crate::render::style::{FIXED_COLOURS, LABEL_BOX, OVERLAY_COLOURS, TEXT};

const BITS: u32 = 5;
const LEVELS: usize = 1 << BITS;

/// The palette and its lookup table.
#[derive(Debug, Clone)]
pub(crate) struct Palette {
    colours: Vec<Rgb>,
    lut: Vec<u8>,
}

fn blend(a: Rgb, b: Rgb, s: f32) -> Rgb {
    let mut out = [0u8; 3];
    for (i, o) in out.iter_mut().enumerate() {
        *o = (a.0[i] as f32 * (1.0 - s) + b.0[i] as f32 * s).round() as u8;
    }
    Rgb(out)
}

/// Perceptually weighted squared distance (green counts most, blue least).
#[inline]
fn distance(a: [i32; 3], b: Rgb) -> i32 {
    let d = |i: usize| a[i] - b.0[i] as i32;
    2 * d(0) * d(0) + 4 * d(1) * d(1) + 3 * d(2) * d(2)
}

#[inline]
fn bucket(r: u8, g: u8, b: u8) -> usize {
    ((r as usize >> (8 - BITS)) << (2 * BITS))
        | ((g as usize >> (8 - BITS)) << BITS)
        | (b as usize >> (8 - BITS))
}

impl Palette {
    /// The palette for frames on `background` with heat drawn as `heat` says.
    pub fn new(background: Rgb, heat: &HeatOptions) -> Self {
        Self::build(background, heat, &[])
    }

    /// The palette for frames that also carry overlays: their colours, their blends with the
    /// background and with the white label boxes, and the text's blends with those boxes are
    /// exact too (anti-aliased text stays crisp).
    pub fn with_overlays(background: Rgb, heat: &HeatOptions) -> Self {
        Self::build(background, heat, &OVERLAY_COLOURS)
    }

    /// `extra` colours come right after the fixed ones (with their blends); without any the
    /// palette is exactly what it always was.
    fn build(background: Rgb, heat: &HeatOptions, extra: &[Rgb]) -> Self {
        let mut colours: Vec<Rgb> = Vec::with_capacity(256);
        let push = |c: Rgb, colours: &mut Vec<Rgb>| {
            if colours.len() < 256 && !colours.contains(&c) {
                colours.push(c);
            }
        };
        push(background, &mut colours);
        for c in FIXED_COLOURS {
            push(c, &mut colours);
        }
        for c in FIXED_COLOURS {
            for s in [0.25, 0.5, 0.75] {
                push(blend(background, c, s), &mut colours);
            }
        }
        for &c in extra {
            push(c, &mut colours);
        }
        if !extra.is_empty() {
            for &c in extra.iter().chain([&TEXT]) {
                for s in [0.25, 0.5, 0.75] {
                    push(blend(background, c, s), &mut colours);
                    push(blend(LABEL_BOX.fill, c, s), &mut colours);
                }
            }
        }
        for k in 0..12 {
            let px = ramp_pixel(heat, k as f32 / 11.0);
            let a = px.alpha() as f32 / 255.0;
            let over = |c: u8, bg: u8| (c as f32 + bg as f32 * (1.0 - a)).round().min(255.0) as u8;
            let [br, bgc, bb] = background.0;
            push(
                Rgb([
                    over(px.red(), br),
                    over(px.green(), bgc),
                    over(px.blue(), bb),
                ]),
                &mut colours,
            );
        }
        for k in 0..16u8 {
            push(Rgb([k * 17; 3]), &mut colours);
        }
        const CUBE: [u8; 5] = [0, 64, 128, 191, 255];
        for r in CUBE {
            for g in CUBE {
                for b in CUBE {
                    push(Rgb([r, g, b]), &mut colours);
                }
            }
        }
        let mut lut = vec![0u8; LEVELS * LEVELS * LEVELS];
        let half = 1 << (7 - BITS);
        for (k, slot) in lut.iter_mut().enumerate() {
            let q = [
                (k >> (2 * BITS)) as i32,
                ((k >> BITS) & (LEVELS - 1)) as i32,
                (k & (LEVELS - 1)) as i32,
            ];
            let centre = q.map(|v| (v << (8 - BITS)) + half);
            let mut best = (i32::MAX, 0usize);
            for (i, c) in colours.iter().enumerate() {
                let d = distance(centre, *c);
                if d < best.0 {
                    best = (d, i);
                }
            }
            *slot = best.1 as u8;
        }
        // The exact colours own their buckets, the background above all, then the fixed
        // colours, then the overlays' colours.
        for c in extra.iter().rev() {
            if let Some(i) = colours.iter().position(|x| x == c) {
                lut[bucket(c.0[0], c.0[1], c.0[2])] = i as u8;
            }
        }
        for (i, c) in colours
            .iter()
            .enumerate()
            .take(1 + FIXED_COLOURS.len())
            .rev()
        {
            lut[bucket(c.0[0], c.0[1], c.0[2])] = i as u8;
        }
        Self { colours, lut }
    }

    /// `[r, g, b, ...]` for the GIF's global colour table.
    pub fn rgb_table(&self) -> Vec<u8> {
        self.colours.iter().flat_map(|c| c.0).collect()
    }

    #[cfg(test)]
    pub fn colour(&self, index: u8) -> Option<Rgb> {
        self.colours.get(index as usize).copied()
    }

    /// One palette index per pixel of an opaque frame.
    pub fn index(&self, pixmap: &Pixmap) -> Vec<u8> {
        pixmap
            .data()
            .chunks_exact(4)
            .map(|p| self.lut[bucket(p[0], p[1], p[2])])
            .collect()
    }
}
