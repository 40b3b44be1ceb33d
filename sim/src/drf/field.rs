//! The Driver's Risk Field of one vehicle (DRF.md section 1): a Gaussian ridge along the
//! circular arc the vehicle would follow with its steering held, tallest at the car and zero
//! beyond the look-ahead distance.
//!
//! Coordinates are computed in the car's frame, mirrored so that the turn is always to the left,
//! in a form that stays accurate for very large radii: the arc angle is `atan2(x, R - y)` and the
//! lateral offset `r - R` is `(x^2 + y^2 - 2 R y) / (r + R)`, with no cancellation. Below
//! [`STRAIGHT_STEERING`] the exact straight-line limit is used instead of a huge circle.

use std::f64::consts::TAU;

use crate::geometry::{Pose2, Vec2};

use super::params::FieldParams;

/// Steering angles (rad) below this use the straight-line field.
pub const STRAIGHT_STEERING: f64 = 1e-6;

/// Where a point lies in a field's coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldPoint {
    /// Arc length ahead of the car (m); on an arc it lies in `[0, 2 pi R)`, on a straight path
    /// it is negative behind the car.
    pub s: f64,
    /// Offset from the path (m): `r - R` on an arc (positive outside the turn), the signed
    /// offset to the left on a straight path.
    pub lateral: f64,
    /// Field width at this point (m).
    pub sigma: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Shape {
    Straight {
        slope: f64,
    },
    Arc {
        radius: f64,
        slope_inner: f64,
        slope_outer: f64,
    },
}

/// A vehicle's field shape at one instant (independent of its speed and height p).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Field {
    origin: Vec2,
    /// Unit heading.
    fwd: Vec2,
    /// Unit left of the heading, multiplied by the turn direction (so local y' > 0 is toward the
    /// turn centre).
    side: Vec2,
    c: f64,
    shape: Shape,
}

/// A point in the field's mirrored local frame: `x` ahead, `y` toward the turn centre (left on a
/// straight path).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Local {
    pub x: f64,
    pub y: f64,
}

impl Field {
    /// The field of a car at `pose` (its reference point) steering by `steering` rad.
    pub fn new(pose: Pose2, steering: f64, params: &FieldParams) -> Field {
        let (sn, cs) = pose.yaw.sin_cos();
        let fwd = Vec2::new(cs, sn);
        let left = Vec2::new(-sn, cs);
        let abs = steering.abs();
        let (shape, dir) = if abs < STRAIGHT_STEERING || !steering.is_finite() {
            (Shape::Straight { slope: params.m }, 1.0)
        } else {
            let dir = if steering > 0.0 { 1.0 } else { -1.0 };
            (
                Shape::Arc {
                    radius: params.wheelbase / abs.tan().abs(),
                    slope_inner: params.m + params.k_inner * abs,
                    slope_outer: params.m + params.k_outer * abs,
                },
                dir,
            )
        };
        Field {
            origin: pose.position(),
            fwd,
            side: left * dir,
            c: params.c,
            shape,
        }
    }

    /// The turn radius R, or `None` on a straight path.
    pub fn radius(&self) -> Option<f64> {
        match self.shape {
            Shape::Straight { .. } => None,
            Shape::Arc { radius, .. } => Some(radius),
        }
    }

    /// The turn centre, or `None` on a straight path.
    pub fn turn_centre(&self) -> Option<Vec2> {
        self.radius().map(|r| self.origin + self.side * r)
    }

    /// The smallest and largest width slopes (m/m) met by points whose lateral offset lies in
    /// `[n_lo, n_hi]`: on an arc, only the inner slope if the range is inside the turn circle
    /// (`n_hi < 0`), only the outer one if it is outside (`n_lo >= 0`), both otherwise.
    #[inline]
    pub(crate) fn slopes_between(&self, n_lo: f64, n_hi: f64) -> (f64, f64) {
        match self.shape {
            Shape::Straight { slope } => (slope, slope),
            Shape::Arc {
                slope_inner,
                slope_outer,
                ..
            } => {
                if n_lo >= 0.0 {
                    (slope_outer, slope_outer)
                } else if n_hi < 0.0 {
                    (slope_inner, slope_inner)
                } else {
                    (slope_inner.min(slope_outer), slope_inner.max(slope_outer))
                }
            }
        }
    }

    #[inline]
    pub(crate) fn c(&self) -> f64 {
        self.c
    }

    /// Total arc length of the circle (infinite on a straight path).
    #[inline]
    pub(crate) fn circumference(&self) -> f64 {
        self.radius().map_or(f64::INFINITY, |r| TAU * r)
    }

    /// A world point in the mirrored local frame.
    #[inline]
    pub(crate) fn local(&self, q: Vec2) -> Local {
        let d = q - self.origin;
        Local {
            x: d.dot(&self.fwd),
            y: d.dot(&self.side),
        }
    }

    /// A world direction in the mirrored local frame.
    #[inline]
    pub(crate) fn local_dir(&self, u: Vec2) -> Local {
        Local {
            x: u.dot(&self.fwd),
            y: u.dot(&self.side),
        }
    }

    /// Field coordinates of a point of the mirrored local frame.
    #[inline]
    pub(crate) fn point_local(&self, p: Local) -> FieldPoint {
        match self.shape {
            Shape::Straight { slope } => FieldPoint {
                s: p.x,
                lateral: p.y,
                sigma: slope * p.x.max(0.0) + self.c,
            },
            Shape::Arc {
                radius,
                slope_inner,
                slope_outer,
            } => {
                let ry = radius - p.y;
                let theta = p.x.atan2(ry);
                let theta = if theta < 0.0 { theta + TAU } else { theta };
                // theta + TAU can round up to TAU for a tiny negative angle: keep s in [0, 2piR).
                let s = if theta >= TAU { 0.0 } else { radius * theta };
                self.arc_point(p, radius, s, slope_inner, slope_outer)
            }
        }
    }

    /// Prepares [`Field::point_near`] for points within `h` of local point `c`.
    #[inline]
    pub(crate) fn near(&self, c: Local, at: &FieldPoint, h: f64) -> Near {
        match self.shape {
            Shape::Straight { .. } => Near::Exact,
            Shape::Arc { radius, .. } => {
                let w = Local {
                    x: c.x,
                    y: c.y - radius,
                };
                let r2 = w.x * w.x + w.y * w.y;
                // Points within h of c are seen from the turn centre within asin(h / |w|) of c;
                // the series takes the tangent of half that angle, at most 1/4 when |w| >=
                // h / sin(2 atan(1/4)) = 2.125 h.
                if r2 > (2.25 * h) * (2.25 * h) {
                    Near::Series {
                        w,
                        w_norm: r2.sqrt(),
                        theta: at.s / radius,
                    }
                } else {
                    Near::Exact
                }
            }
        }
    }

    /// [`Field::point_local`] for a point near the one `near` was prepared for. On an arc its
    /// angle about the turn centre is the reference angle plus the angle between the two
    /// radius vectors w and q, `2 atan(cross / (|w| |q| + dot))` (the half-angle form, valid
    /// up to a half turn), by a series accurate to 1e-12 rad, instead of a full `atan2` per
    /// point; |q| is the radius the lateral offset needs anyway.
    #[inline]
    pub(crate) fn point_near(&self, p: Local, near: &Near) -> FieldPoint {
        match (self.shape, near) {
            (
                Shape::Arc {
                    radius,
                    slope_inner,
                    slope_outer,
                },
                Near::Series { w, w_norm, theta },
            ) => {
                let ry = radius - p.y;
                let (qx, qy) = (p.x, -ry);
                let r = (qx * qx + qy * qy).sqrt();
                let cross = w.x * qy - w.y * qx;
                let dot = w.x * qx + w.y * qy;
                let mut th = theta + 2.0 * atan_series(cross / (w_norm * r + dot));
                if th < 0.0 {
                    th += TAU;
                } else if th >= TAU {
                    th -= TAU;
                }
                let s = if th >= TAU { 0.0 } else { radius * th };
                self.arc_point_at(p, radius, r, s, slope_inner, slope_outer)
            }
            _ => self.point_local(p),
        }
    }

    /// The lateral offset r - R of local point `p` on an arc of `radius` (in a form that stays
    /// exact for huge radii) and the field width there, given the arc length `s`.
    #[inline]
    fn arc_point(
        &self,
        p: Local,
        radius: f64,
        s: f64,
        slope_inner: f64,
        slope_outer: f64,
    ) -> FieldPoint {
        let ry = radius - p.y;
        let r = (p.x * p.x + ry * ry).sqrt();
        self.arc_point_at(p, radius, r, s, slope_inner, slope_outer)
    }

    /// [`Field::arc_point`] given the point's distance `r` from the turn centre.
    #[inline]
    fn arc_point_at(
        &self,
        p: Local,
        radius: f64,
        r: f64,
        s: f64,
        slope_inner: f64,
        slope_outer: f64,
    ) -> FieldPoint {
        let lateral = (p.x * p.x + p.y * p.y - 2.0 * radius * p.y) / (r + radius);
        let slope = if lateral < 0.0 {
            slope_inner
        } else {
            slope_outer
        };
        FieldPoint {
            s,
            lateral,
            sigma: slope * s + self.c,
        }
    }

    /// Field coordinates of a world point.
    #[inline]
    pub fn point(&self, q: Vec2) -> FieldPoint {
        self.point_local(self.local(q))
    }

    /// Unit direction (mirrored local frame) in which the lateral offset grows at local point
    /// `p`: away from the turn centre on an arc, +y on a straight path.
    #[inline]
    pub(crate) fn lateral_dir_local(&self, p: Local) -> Local {
        match self.shape {
            Shape::Straight { .. } => Local { x: 0.0, y: 1.0 },
            Shape::Arc { radius, .. } => {
                let (dx, dy) = (p.x, p.y - radius);
                let r = (dx * dx + dy * dy).sqrt();
                if r > 0.0 {
                    Local {
                        x: dx / r,
                        y: dy / r,
                    }
                } else {
                    Local { x: 0.0, y: 1.0 }
                }
            }
        }
    }

    /// The field's value z at a world point for look-ahead `d_la` and height `p`.
    pub fn z(&self, q: Vec2, d_la: f64, p: f64) -> f64 {
        let f = self.point(q);
        height(f.s, d_la, p) * gauss(f.lateral, f.sigma)
    }
}

/// How to locate points near a reference point: see [`Field::near`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Near {
    /// Use [`Field::point_local`].
    Exact,
    /// Radius vector `w` (from the turn centre, mirrored local frame), its length and the
    /// angle `theta` of the reference point.
    Series { w: Local, w_norm: f64, theta: f64 },
}

/// atan(t) for |t| <= 1/4 by its Taylor series to t^17 (truncation below 1e-11).
#[inline]
fn atan_series(t: f64) -> f64 {
    const C: [f64; 8] = [
        1.0 / 17.0,
        -1.0 / 15.0,
        1.0 / 13.0,
        -1.0 / 11.0,
        1.0 / 9.0,
        -1.0 / 7.0,
        1.0 / 5.0,
        -1.0 / 3.0,
    ];
    let t2 = t * t;
    let mut acc = 0.0;
    for c in C {
        acc = acc * t2 + c;
    }
    t * (acc * t2 + 1.0)
}

/// a(s) = p (s - d_la)^2 on [0, d_la], else 0.
#[inline]
pub fn height(s: f64, d_la: f64, p: f64) -> f64 {
    if (0.0..=d_la).contains(&s) {
        let t = d_la - s;
        p * t * t
    } else {
        0.0
    }
}

/// exp(-n^2 / (2 sigma^2)).
#[inline]
pub(crate) fn gauss(n: f64, sigma: f64) -> f64 {
    (-(n * n) / (2.0 * sigma * sigma)).exp()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn params() -> FieldParams {
        FieldParams::ego_default()
    }

    #[test]
    fn straight_field_coordinates_follow_the_heading() {
        let f = Field::new(Pose2::new(1.0, 2.0, FRAC_PI_2), 0.0, &params());
        assert!(f.radius().is_none());
        // 5 m ahead along +y and 1 m to the left (-x).
        let p = f.point(Vec2::new(0.0, 7.0));
        assert!((p.s - 5.0).abs() < 1e-12 && (p.lateral - 1.0).abs() < 1e-12);
        assert!((p.sigma - (0.4 + 1e-4 * 5.0)).abs() < 1e-12);
        // Behind the car: negative s and no field.
        assert!(f.point(Vec2::new(1.0, 0.0)).s < 0.0);
        assert_eq!(f.z(Vec2::new(1.0, 0.0), 37.0, 0.002), 0.0);
        // On the path at s: p (s - d_la)^2.
        let z = f.z(Vec2::new(1.0, 12.0), 37.0, 0.002);
        assert!((z - 0.002 * 27.0 * 27.0).abs() < 1e-12);
    }

    #[test]
    fn arc_turns_toward_the_steering_side() {
        let pr = params();
        let delta: f64 = 0.2;
        let r = pr.wheelbase / delta.tan();
        let left = Field::new(Pose2::new(0.0, 0.0, 0.0), delta, &pr);
        assert!((left.radius().expect("arc") - r).abs() < 1e-12);
        assert!((left.turn_centre().expect("arc") - Vec2::new(0.0, r)).norm() < 1e-12);
        let right = Field::new(Pose2::new(0.0, 0.0, 0.0), -delta, &pr);
        assert!((right.turn_centre().expect("arc") - Vec2::new(0.0, -r)).norm() < 1e-12);
        // A quarter turn along the left arc: point (R, R), s = R pi / 2, on the path.
        let q = left.point(Vec2::new(r, r));
        assert!((q.s - r * FRAC_PI_2).abs() < 1e-9, "{q:?}");
        assert!(q.lateral.abs() < 1e-9);
        // Its mirror image is on the right arc with the same s.
        let q2 = right.point(Vec2::new(r, -r));
        assert!((q2.s - q.s).abs() < 1e-9 && q2.lateral.abs() < 1e-9);
        // Inside the turn: narrower field (k_inner), outside: wider (k_outer).
        let inside = left.point(Vec2::new(r - 1.0, r));
        let outside = left.point(Vec2::new(r + 1.0, r));
        assert!((inside.lateral + 1.0).abs() < 1e-9 && (outside.lateral - 1.0).abs() < 1e-9);
        let s = r * FRAC_PI_2;
        assert!((inside.sigma - ((1e-4 + 0.2 * delta) * s + 0.4)).abs() < 1e-9);
        assert!((outside.sigma - ((1e-4 + 1.14 * delta) * s + 0.4)).abs() < 1e-9);
    }

    #[test]
    fn arc_length_wraps_past_the_seam() {
        // The point three quarters round the circle (angle past +-pi from the car about the
        // centre) must get s = 3/2 pi R, not zero (the bug DRF.md warns about).
        let pr = params();
        let f = Field::new(Pose2::new(0.0, 0.0, 0.0), 0.5, &pr);
        let r = f.radius().expect("arc");
        let q = f.point(Vec2::new(-r, r));
        assert!((q.s - 1.5 * PI * r).abs() < 1e-9, "{q:?}");
        // Just behind the car: almost a whole turn.
        let q = f.point(Vec2::new(-0.01, 0.0));
        assert!(q.s > 0.99 * TAU * r && q.s < TAU * r);
        // Heading other than +x: the same geometry rotated.
        let f = Field::new(Pose2::new(3.0, 4.0, 2.0), 0.5, &pr);
        let rot = Pose2::new(3.0, 4.0, 2.0);
        let q = f.point(rot.compose(&Pose2::new(-r, r, 0.0)).position());
        assert!((q.s - 1.5 * PI * r).abs() < 1e-9, "{q:?}");
    }

    #[test]
    fn nearby_points_match_the_exact_coordinates() {
        let pr = params();
        // A box this close to the centre of a tight turn (R ~ 5 m) takes the exact path.
        let tight = Field::new(Pose2::default(), 0.3, &pr);
        let r = tight.radius().expect("arc");
        let c = Local { x: 2.0, y: r - 3.0 };
        assert_eq!(tight.near(c, &tight.point_local(c), 2.5), Near::Exact);
        for (delta, c) in [
            // 6.8 m from the turn centre: points 2.5 m from c are up to 0.38 rad away.
            (0.3, (6.0, 2.0)),
            (0.05, (6.0, 2.0)),
            (-0.02, (30.0, -4.0)),
            (2e-6, (20.0, 1.0)),
        ] {
            let f = Field::new(Pose2::new(1.0, 2.0, 0.7), delta, &pr);
            let centre = f.local(
                Pose2::new(1.0, 2.0, 0.7)
                    .compose(&Pose2::new(c.0, c.1, 0.0))
                    .position(),
            );
            let near = f.near(centre, &f.point_local(centre), 2.5);
            assert!(matches!(near, Near::Series { .. }));
            for (dx, dy) in [
                (2.0, 1.0),
                (-1.5, 1.9),
                (0.3, -2.4),
                (1.16, 2.2),
                (0.0, 0.0),
            ] {
                let p = Local {
                    x: centre.x + dx,
                    y: centre.y + dy,
                };
                let (a, b) = (f.point_near(p, &near), f.point_local(p));
                assert!((a.s - b.s).abs() <= 1e-9 * b.s.max(1.0), "{a:?} {b:?}");
                assert!((a.lateral - b.lateral).abs() < 1e-9 && (a.sigma - b.sigma).abs() < 1e-9);
            }
        }
        assert!((atan_series(0.25) - 0.25f64.atan()).abs() < 1e-12);
        assert!((atan_series(-0.1) - (-0.1f64).atan()).abs() < 1e-15);
    }

    #[test]
    fn huge_radius_matches_the_straight_limit() {
        // Just above the straight threshold the radius is ~1.6e6 m: the stable formulas must
        // give the straight coordinates to well below a millimetre.
        let pr = params();
        let arc = Field::new(Pose2::new(0.0, 0.0, 0.3), 1.5e-6, &pr);
        let line = Field::new(Pose2::new(0.0, 0.0, 0.3), 0.0, &pr);
        assert!(arc.radius().is_some() && line.radius().is_none());
        for q in [
            Vec2::new(10.0, 3.0),
            Vec2::new(30.0, 10.0),
            Vec2::new(-2.0, 20.0),
        ] {
            let (a, b) = (arc.point(q), line.point(q));
            assert!((a.s - b.s).abs() < 1e-3, "{a:?} {b:?}");
            // On a left arc the offset is r - R, positive to the right of the car.
            assert!((a.lateral + b.lateral).abs() < 1e-3, "{a:?} {b:?}");
        }
    }
}
