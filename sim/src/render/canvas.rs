//! Drawing primitives in world coordinates on top of a tiny-skia pixmap.

use tiny_skia::{FillRule, LineCap, LineJoin, Paint, PathBuilder, Pixmap, Stroke, Transform};

use crate::geometry::{OrientedBox, Vec2};
use crate::render::options::Rgb;
use crate::render::style::Style;
use crate::render::view::View;

/// A pixmap with the frame's camera.
pub(crate) struct Canvas<'a> {
    pub pixmap: &'a mut Pixmap,
    pub view: View,
    /// Line-width factor (1 at 800 px).
    pub lw: f32,
}

fn paint(c: Rgb) -> Paint<'static> {
    let mut p = Paint {
        anti_alias: true,
        ..Paint::default()
    };
    p.set_color(c.to_skia());
    p
}

fn stroke(width: f32) -> Stroke {
    Stroke {
        width,
        line_cap: LineCap::Round,
        line_join: LineJoin::Round,
        ..Stroke::default()
    }
}

impl Canvas<'_> {
    fn polygon_path(&self, pts: &[Vec2]) -> Option<tiny_skia::Path> {
        let mut pb = PathBuilder::with_capacity(pts.len() + 1, pts.len());
        for (i, p) in pts.iter().enumerate() {
            let (x, y) = self.view.to_px(*p);
            if i == 0 {
                pb.move_to(x, y);
            } else {
                pb.line_to(x, y);
            }
        }
        pb.close();
        pb.finish()
    }

    /// Fills `path` and strokes its outline `outline_px` wide (0: none).
    fn fill_and_outline(&mut self, path: &tiny_skia::Path, style: Style, outline_px: f32) {
        self.pixmap.fill_path(
            path,
            &paint(style.fill),
            FillRule::Winding,
            Transform::identity(),
            None,
        );
        if outline_px > 0.0 {
            self.pixmap.stroke_path(
                path,
                &paint(style.outline),
                &stroke(outline_px * self.lw),
                Transform::identity(),
                None,
            );
        }
    }

    /// A filled polygon with an outline `outline_px` wide (0: none).
    pub fn polygon(&mut self, pts: &[Vec2], style: Style, outline_px: f32) {
        let Some(path) = self.polygon_path(pts) else {
            return;
        };
        self.fill_and_outline(&path, style, outline_px);
    }

    /// A box with a small triangle at its front (in the outline colour) showing the heading.
    pub fn heading_box(&mut self, b: &OrientedBox, style: Style, outline_px: f32) {
        self.polygon(&b.corners(), style, outline_px);
        // Below ~1 m a heading mark is noise.
        if b.length < 1.0 {
            return;
        }
        let (f, l) = b.axes();
        let tip = 0.5 * b.length - 0.15_f64.min(0.1 * b.length);
        let depth = (0.22 * b.length).min(1.0);
        let half = (0.3 * b.width).min(0.55);
        let c = b.center;
        let tri = [
            c + f * tip,
            c + f * (tip - depth) + l * half,
            c + f * (tip - depth) - l * half,
        ];
        let mark = Style {
            fill: style.outline,
            outline: style.outline,
        };
        self.polygon(&tri, mark, 0.0);
    }

    /// A filled circle of `radius` metres (at least `min_px` pixels) with an outline.
    pub fn disc(&mut self, centre: Vec2, radius: f64, min_px: f32, style: Style, outline_px: f32) {
        let (x, y) = self.view.to_px(centre);
        let r = ((radius * self.view.scale) as f32).max(min_px * self.lw);
        let Some(path) = PathBuilder::from_circle(x, y, r) else {
            return;
        };
        self.fill_and_outline(&path, style, outline_px);
    }

    /// An open polyline `width_px` wide (nothing for fewer than two points).
    pub fn polyline(&mut self, pts: impl IntoIterator<Item = Vec2>, colour: Rgb, width_px: f32) {
        let mut pb = PathBuilder::new();
        let mut n = 0;
        for p in pts {
            let (x, y) = self.view.to_px(p);
            if n == 0 {
                pb.move_to(x, y);
            } else {
                pb.line_to(x, y);
            }
            n += 1;
        }
        if n < 2 {
            return;
        }
        let Some(path) = pb.finish() else {
            return;
        };
        self.pixmap.stroke_path(
            &path,
            &paint(colour),
            &stroke(width_px * self.lw),
            Transform::identity(),
            None,
        );
    }

    /// A pixel-space line (for overlays that do not live in the world, like the scale bar).
    pub fn px_line(&mut self, a: (f32, f32), b: (f32, f32), colour: Rgb, width_px: f32) {
        let mut pb = PathBuilder::new();
        pb.move_to(a.0, a.1);
        pb.line_to(b.0, b.1);
        let Some(path) = pb.finish() else {
            return;
        };
        let s = Stroke {
            width: width_px * self.lw,
            line_cap: LineCap::Butt,
            ..Stroke::default()
        };
        self.pixmap
            .stroke_path(&path, &paint(colour), &s, Transform::identity(), None);
    }
}
