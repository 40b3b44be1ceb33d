//! Text on frames: labels, the clock and the legend.
//!
//! tiny-skia draws paths but no text, so glyphs are rasterised with `ab_glyph` (pure Rust,
//! coverage-based anti-aliasing) from a bundled font and blended onto the frame here. The font
//! is DejaVu Sans (regular and bold), cut down to printable ASCII and a few symbols
//! (`° · × – — … →`): about 20 KB each instead of 700 KB, under the Bitstream Vera licence
//! (`sim/assets/LICENSE-DejaVu.txt`). Bundling the font (rather than asking the system for one)
//! keeps frames byte-for-byte the same on every machine; characters the subset lacks are drawn
//! as `?`.
//!
//! Rasterising is plain `f32` arithmetic with no platform font stack and no caches, so the
//! same text at the same place always gives the same pixels.

use std::sync::LazyLock;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};
use tiny_skia::{Pixmap, PremultipliedColorU8};

use crate::render::RenderError;
use crate::render::options::Rgb;

const REGULAR_NAME: &str = "DejaVuSans-subset.ttf";
const BOLD_NAME: &str = "DejaVuSans-Bold-subset.ttf";
static REGULAR_TTF: &[u8] = include_bytes!("../../assets/DejaVuSans-subset.ttf");
static BOLD_TTF: &[u8] = include_bytes!("../../assets/DejaVuSans-Bold-subset.ttf");

/// The two bundled faces.
#[derive(Debug)]
pub(crate) struct Fonts {
    regular: FontRef<'static>,
    bold: FontRef<'static>,
}

static FONTS: LazyLock<Result<Fonts, (&'static str, String)>> = LazyLock::new(|| {
    let load = |name, bytes| FontRef::try_from_slice(bytes).map_err(|e| (name, e.to_string()));
    Ok(Fonts {
        regular: load(REGULAR_NAME, REGULAR_TTF)?,
        bold: load(BOLD_NAME, BOLD_TTF)?,
    })
});

/// The bundled fonts, parsed once per process.
pub(crate) fn fonts() -> Result<&'static Fonts, RenderError> {
    FONTS.as_ref().map_err(|(name, reason)| RenderError::Font {
        name,
        reason: reason.clone(),
    })
}

/// Regular or bold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Weight {
    Regular,
    Bold,
}

/// How a run of text looks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct TextStyle {
    pub weight: Weight,
    /// Line height (ascent + descent) in pixels.
    pub px: f32,
    pub colour: Rgb,
}

impl Fonts {
    fn face(&self, w: Weight) -> &FontRef<'static> {
        match w {
            Weight::Regular => &self.regular,
            Weight::Bold => &self.bold,
        }
    }

    /// Glyph ids and pen positions (from 0) of `text`, and the advance after the last glyph.
    fn layout(&self, style: &TextStyle, text: &str) -> (Vec<(ab_glyph::GlyphId, f32)>, f32) {
        let font = self.face(style.weight);
        let scaled = font.as_scaled(PxScale::from(style.px));
        let fallback = font.glyph_id('?');
        let mut out = Vec::with_capacity(text.len());
        let mut pen = 0.0f32;
        let mut prev = None;
        for ch in text.chars() {
            let mut id = font.glyph_id(ch);
            if id.0 == 0 && !ch.is_whitespace() {
                id = fallback;
            }
            if let Some(p) = prev {
                pen += scaled.kern(p, id);
            }
            out.push((id, pen));
            pen += scaled.h_advance(id);
            prev = Some(id);
        }
        (out, pen)
    }

    /// The advance width of `text` in pixels.
    pub fn width(&self, style: &TextStyle, text: &str) -> f32 {
        self.layout(style, text).1
    }

    /// Ascent (above the baseline, positive) and descent (below, positive) in pixels.
    pub fn metrics(&self, style: &TextStyle) -> (f32, f32) {
        let scaled = self.face(style.weight).as_scaled(PxScale::from(style.px));
        (scaled.ascent(), -scaled.descent())
    }

    /// `text`, or its longest prefix followed by `…` that fits in `max_width` pixels.
    pub fn fit(&self, style: &TextStyle, text: &str, max_width: f32) -> String {
        if self.width(style, text) <= max_width {
            return text.to_string();
        }
        let mut cut: Vec<char> = text.chars().collect();
        while !cut.is_empty() {
            cut.pop();
            let s: String = cut.iter().collect::<String>().trim_end().to_string() + "…";
            if self.width(style, &s) <= max_width {
                return s;
            }
        }
        String::new()
    }

    /// Draws `text` with its baseline starting at pixel `(x, baseline)`, blending by coverage
    /// onto the (opaque) frame; what falls outside the image is dropped.
    pub fn draw(&self, pixmap: &mut Pixmap, style: &TextStyle, text: &str, x: f32, baseline: f32) {
        let font = self.face(style.weight);
        let scale = PxScale::from(style.px);
        let (w, h) = (pixmap.width() as i64, pixmap.height() as i64);
        let [cr, cg, cb] = style.colour.0.map(u32::from);
        let (glyphs, _) = self.layout(style, text);
        let pixels = pixmap.pixels_mut();
        for (id, pen) in glyphs {
            let g = id.with_scale_and_position(scale, point(x + pen, baseline));
            let Some(outline) = font.outline_glyph(g) else {
                continue;
            };
            let b = outline.px_bounds();
            let (x0, y0) = (b.min.x as i64, b.min.y as i64);
            outline.draw(|gx, gy, c| {
                let (px, py) = (x0 + gx as i64, y0 + gy as i64);
                if px < 0 || py < 0 || px >= w || py >= h {
                    return;
                }
                let a = (c.clamp(0.0, 1.0) * 255.0).round() as u32;
                if a == 0 {
                    return;
                }
                let d = &mut pixels[(py * w + px) as usize];
                let mix = |s: u32, o: u8| ((s * a + o as u32 * (255 - a) + 127) / 255) as u8;
                let (r, g, b) = (mix(cr, d.red()), mix(cg, d.green()), mix(cb, d.blue()));
                if let Some(p) = PremultipliedColorU8::from_rgba(r, g, b, 255) {
                    *d = p;
                }
            });
        }
    }
}
