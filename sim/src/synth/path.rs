//! Lane centre lines as chains of straight and circular pieces, parameterised by arc length.
//!
//! Every route of a layout (approach lane, intersection connector, exit lane) is one [`Path`];
//! vehicles only carry their arc-length position `s` on it, and poses come from here. Poses
//! before the start or past the end extrapolate along the end headings, so a position slightly
//! outside the map is still well defined.

use crate::geometry::Vec2;

/// One piece of a centre line.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Piece {
    /// From `start` along the unit vector `dir` for `len` metres.
    Line { start: Vec2, dir: Vec2, len: f64 },
    /// Around `center` at `radius`, from polar angle `start_angle`, turning by `sweep` radians
    /// (positive: counter-clockwise, a left turn).
    Arc {
        center: Vec2,
        radius: f64,
        start_angle: f64,
        sweep: f64,
    },
}

impl Piece {
    fn len(&self) -> f64 {
        match *self {
            Piece::Line { len, .. } => len,
            Piece::Arc { radius, sweep, .. } => radius * sweep.abs(),
        }
    }

    /// Position and heading `u` metres into the piece.
    fn pose(&self, u: f64) -> (Vec2, f64) {
        match *self {
            Piece::Line { start, dir, .. } => (start + dir * u, dir.y.atan2(dir.x)),
            Piece::Arc {
                center,
                radius,
                start_angle,
                sweep,
            } => {
                let sign = sweep.signum();
                let a = start_angle + sign * u / radius;
                let (s, c) = a.sin_cos();
                (
                    center + Vec2::new(c, s) * radius,
                    a + sign * std::f64::consts::FRAC_PI_2,
                )
            }
        }
    }
}

/// A centre line from its start to its end.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Path {
    pieces: Vec<Piece>,
    /// Arc length at the start of each piece.
    starts: Vec<f64>,
    length: f64,
}

impl Path {
    /// A straight line from `a` to `b` (which must differ).
    pub fn line(a: Vec2, b: Vec2) -> Path {
        let mut p = Path {
            pieces: Vec::new(),
            starts: Vec::new(),
            length: 0.0,
        };
        p.push_line(a, b);
        p
    }

    fn push(&mut self, piece: Piece) {
        let len = piece.len();
        if len <= 1e-9 {
            return;
        }
        self.starts.push(self.length);
        self.pieces.push(piece);
        self.length += len;
    }

    /// Appends a straight piece from `a` to `b`.
    pub fn push_line(&mut self, a: Vec2, b: Vec2) {
        let d = b - a;
        let len = d.norm();
        if len > 1e-9 {
            self.push(Piece::Line {
                start: a,
                dir: d / len,
                len,
            });
        }
    }

    /// Appends the connector from `p0` (heading `h0`, a unit vector) to `p1` (heading `h1`):
    /// a straight line when the headings agree, otherwise a straight run, a circular arc
    /// tangent to both lines with the largest radius that fits, and another straight run.
    pub fn push_connector(&mut self, p0: Vec2, h0: Vec2, p1: Vec2, h1: Vec2) {
        let cross = h0.x * h1.y - h0.y * h1.x;
        if cross.abs() < 1e-9 {
            self.push_line(p0, p1);
            return;
        }
        // Corner: p0 + t0 h0 = p1 - t1 h1.
        let rhs = p1 - p0;
        let t0 = (rhs.x * h1.y - rhs.y * h1.x) / cross;
        let corner = p0 + h0 * t0;
        let t1 = (corner - p1).dot(&(-h1));
        let turn = h0.dot(&h1).clamp(-1.0, 1.0).acos();
        // Tangent length of an arc of radius r turning by `turn`: r tan(turn / 2).
        let tangent = t0.min(t1).max(0.0);
        let radius = tangent / (0.5 * turn).tan();
        let a = corner - h0 * tangent;
        let b = corner + h1 * tangent;
        self.push_line(p0, a);
        let left = cross > 0.0;
        let normal = if left {
            Vec2::new(-h0.y, h0.x)
        } else {
            Vec2::new(h0.y, -h0.x)
        };
        let center = a + normal * radius;
        let from = a - center;
        self.push(Piece::Arc {
            center,
            radius,
            start_angle: from.y.atan2(from.x),
            sweep: if left { turn } else { -turn },
        });
        self.push_line(b, p1);
    }

    pub fn length(&self) -> f64 {
        self.length
    }

    /// Position and heading (radians) at arc length `s`, extrapolated beyond both ends.
    pub fn pose_at(&self, s: f64) -> (Vec2, f64) {
        let Some(first) = self.pieces.first() else {
            return (Vec2::zeros(), 0.0);
        };
        if s <= 0.0 {
            let (p, yaw) = first.pose(0.0);
            return (p + Vec2::new(yaw.cos(), yaw.sin()) * s, yaw);
        }
        let k = self.starts.partition_point(|&a| a <= s).saturating_sub(1);
        let piece = &self.pieces[k];
        let u = s - self.starts[k];
        if u <= piece.len() {
            return piece.pose(u);
        }
        let (p, yaw) = piece.pose(piece.len());
        (p + Vec2::new(yaw.cos(), yaw.sin()) * (u - piece.len()), yaw)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn line_poses_and_extrapolation() {
        let p = Path::line(Vec2::new(0.0, 1.0), Vec2::new(10.0, 1.0));
        assert_eq!(p.length(), 10.0);
        let (q, yaw) = p.pose_at(4.0);
        assert!((q - Vec2::new(4.0, 1.0)).norm() < 1e-12 && yaw.abs() < 1e-12);
        let (q, _) = p.pose_at(12.0);
        assert!((q - Vec2::new(12.0, 1.0)).norm() < 1e-12);
        let (q, _) = p.pose_at(-2.0);
        assert!((q - Vec2::new(-2.0, 1.0)).norm() < 1e-12);
    }

    #[test]
    fn left_connector_is_a_tangent_quarter_circle() {
        // Heading +x at (0, 0), leaving heading +y at (10, 6): corner (10, 0), tangent lengths
        // 10 and 6, so radius 6 after a 4 m straight run.
        let mut p = Path::line(Vec2::new(-5.0, 0.0), Vec2::new(0.0, 0.0));
        p.push_connector(
            Vec2::zeros(),
            Vec2::new(1.0, 0.0),
            Vec2::new(10.0, 6.0),
            Vec2::new(0.0, 1.0),
        );
        let expected = 5.0 + 4.0 + 6.0 * FRAC_PI_2;
        assert!((p.length() - expected).abs() < 1e-9, "{}", p.length());
        let (end, yaw) = p.pose_at(p.length());
        assert!((end - Vec2::new(10.0, 6.0)).norm() < 1e-9);
        assert!((yaw - FRAC_PI_2).abs() < 1e-9);
        // Half way round the arc: 45 degrees, on the circle about (4, 6).
        let (mid, yaw) = p.pose_at(9.0 + 3.0 * FRAC_PI_2);
        assert!(((mid - Vec2::new(4.0, 6.0)).norm() - 6.0).abs() < 1e-9);
        assert!((yaw - 0.25 * std::f64::consts::PI).abs() < 1e-9);
    }

    #[test]
    fn right_connector_turns_clockwise() {
        let mut p = Path::line(Vec2::new(-1.0, 0.0), Vec2::zeros());
        p.push_connector(
            Vec2::zeros(),
            Vec2::new(1.0, 0.0),
            Vec2::new(5.0, -5.0),
            Vec2::new(0.0, -1.0),
        );
        let (end, yaw) = p.pose_at(p.length());
        assert!((end - Vec2::new(5.0, -5.0)).norm() < 1e-9);
        assert!((yaw + FRAC_PI_2).abs() < 1e-9);
        assert!((p.length() - (1.0 + 5.0 * FRAC_PI_2)).abs() < 1e-9);
    }
}
