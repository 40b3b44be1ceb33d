//! Planar geometry: poses, oriented boxes and the exact tests behind collision metrics.
//!
//! l5kit classifies collisions with shapely polygons; we reproduce the same answers in closed
//! form (no rasterising): a separating-axis test for "do the boxes intersect" (closed sets, so
//! touching boxes intersect, as `shapely.intersects` says) and Cyrus-Beck clipping for "how long
//! is the part of this ego side that lies inside the agent's box".

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

/// A 2-D vector in metres.
pub type Vec2 = Vector2<f64>;

/// A position and heading in some frame (world unless stated otherwise).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose2 {
    /// Metres.
    pub x: f64,
    /// Metres.
    pub y: f64,
    /// Radians, counter-clockwise from +x.
    pub yaw: f64,
}

impl Pose2 {
    pub const fn new(x: f64, y: f64, yaw: f64) -> Self {
        Self { x, y, yaw }
    }

    pub fn position(&self) -> Vec2 {
        Vec2::new(self.x, self.y)
    }

    /// `self ∘ local`: the pose `local`, given in this pose's frame, expressed in the outer frame.
    pub fn compose(&self, local: &Pose2) -> Pose2 {
        let (s, c) = self.yaw.sin_cos();
        Pose2 {
            x: self.x + c * local.x - s * local.y,
            y: self.y + s * local.x + c * local.y,
            yaw: wrap_angle(self.yaw + local.yaw),
        }
    }

    /// The pose `other` (outer frame) expressed in this pose's frame: the inverse of [`compose`].
    ///
    /// [`compose`]: Pose2::compose
    pub fn relative(&self, other: &Pose2) -> Pose2 {
        let (s, c) = self.yaw.sin_cos();
        let (dx, dy) = (other.x - self.x, other.y - self.y);
        Pose2 {
            x: c * dx + s * dy,
            y: -s * dx + c * dy,
            yaw: wrap_angle(other.yaw - self.yaw),
        }
    }

    /// A point of the outer frame expressed in this pose's frame.
    pub fn to_local(&self, p: Vec2) -> Vec2 {
        let (s, c) = self.yaw.sin_cos();
        let d = p - self.position();
        Vec2::new(c * d.x + s * d.y, -s * d.x + c * d.y)
    }

    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.yaw.is_finite()
    }
}

/// Wraps an angle into (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let r = a.rem_euclid(TAU);
    if r > PI { r - TAU } else { r }
}

/// A vehicle's footprint: centre, heading and (length along the heading, width).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OrientedBox {
    pub center: Vec2,
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
}

/// The four corners of a box in the order front-left, front-right, rear-right, rear-left.
pub type Corners = [Vec2; 4];

impl OrientedBox {
    pub fn new(center: Vec2, yaw: f64, length: f64, width: f64) -> Self {
        Self {
            center,
            yaw,
            length,
            width,
        }
    }

    /// Unit vectors along the heading and to the left of it.
    #[inline]
    pub fn axes(&self) -> (Vec2, Vec2) {
        let (s, c) = self.yaw.sin_cos();
        (Vec2::new(c, s), Vec2::new(-s, c))
    }

    /// Corners FL, FR, RR, RL (METRICS.md).
    pub fn corners(&self) -> Corners {
        let (f, l) = self.axes();
        let (hl, hw) = (0.5 * self.length, 0.5 * self.width);
        let c = self.center;
        [
            c + f * hl + l * hw,
            c + f * hl - l * hw,
            c - f * hl - l * hw,
            c - f * hl + l * hw,
        ]
    }

    /// Half of the box's diagonal: no point of the box is farther from its centre.
    #[inline]
    pub fn half_diagonal(&self) -> f64 {
        0.5 * self.length.hypot(self.width)
    }

    /// Whether the two closed boxes share at least one point (separating-axis theorem).
    pub fn intersects(&self, other: &OrientedBox) -> bool {
        let d = other.center - self.center;
        let (a0, a1) = self.axes();
        let (b0, b1) = other.axes();
        let (ah, aw) = (0.5 * self.length, 0.5 * self.width);
        let (bh, bw) = (0.5 * other.length, 0.5 * other.width);
        // A tiny tolerance makes exactly touching boxes (shared edge or corner) intersect
        // despite rounding in the corner coordinates, as shapely reports for exact inputs.
        const EPS: f64 = 1e-9;
        for axis in [a0, a1, b0, b1] {
            let ra = ah * axis.dot(&a0).abs() + aw * axis.dot(&a1).abs();
            let rb = bh * axis.dot(&b0).abs() + bw * axis.dot(&b1).abs();
            if d.dot(&axis).abs() > ra + rb + EPS {
                return false;
            }
        }
        true
    }

    /// Length of the part of segment `p`-`q` inside this closed box (Cyrus-Beck clipping in the
    /// box's own axes).
    pub fn clip_segment_length(&self, p: Vec2, q: Vec2) -> f64 {
        self.clip_segment(p, q)
            .map_or(0.0, |(t0, t1)| (t1 - t0).max(0.0) * (q - p).norm())
    }

    /// Whether segment `p`-`q` shares at least one point with this closed box (touching
    /// counts, as `shapely`'s `intersects` says).
    pub fn meets_segment(&self, p: Vec2, q: Vec2) -> bool {
        self.clip_segment(p, q).is_some()
    }

    /// The parameter interval `[t0, t1]` of segment `p + t (q - p)`, `t` in `[0, 1]`, inside this
    /// closed box (Cyrus-Beck clipping in the box's own axes), or `None` when they do not meet.
    fn clip_segment(&self, p: Vec2, q: Vec2) -> Option<(f64, f64)> {
        const EPS: f64 = 1e-9;
        let (f, l) = self.axes();
        let (hl, hw) = (0.5 * self.length + EPS, 0.5 * self.width + EPS);
        let rp = p - self.center;
        let rq = q - self.center;
        let (p0, p1) = (rp.dot(&f), rp.dot(&l));
        let (d0, d1) = (rq.dot(&f) - p0, rq.dot(&l) - p1);
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for (start, delta, half) in [(p0, d0, hl), (p1, d1, hw)] {
            if delta.abs() < 1e-15 {
                if start.abs() > half {
                    return None;
                }
                continue;
            }
            let (mut ta, mut tb) = ((-half - start) / delta, (half - start) / delta);
            if ta > tb {
                std::mem::swap(&mut ta, &mut tb);
            }
            t0 = t0.max(ta);
            t1 = t1.min(tb);
            if t0 > t1 {
                return None;
            }
        }
        Some((t0, t1))
    }
}

/// How the ego was hit, in l5kit's terms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionKind {
    Front,
    Rear,
    Side,
}

impl CollisionKind {
    pub const ALL: [CollisionKind; 3] = [
        CollisionKind::Front,
        CollisionKind::Rear,
        CollisionKind::Side,
    ];

    pub fn as_str(&self) -> &'static str {
        match self {
            CollisionKind::Front => "front",
            CollisionKind::Rear => "rear",
            CollisionKind::Side => "side",
        }
    }
}

/// Classifies a collision between the ego box and an intersecting agent box: the ego side
/// (front, rear, left, right) with the longest overlap with the agent's box wins, ties going to
/// the earlier side in that order; left and right are both SIDE. An agent inside the ego box
/// touches no side and counts as FRONT (l5kit's `argmax` of all zeros).
pub fn classify_collision(ego: &OrientedBox, agent: &OrientedBox) -> CollisionKind {
    let [fl, fr, rr, rl] = ego.corners();
    let sides = [(fl, fr), (rr, rl), (fl, rl), (fr, rr)];
    let mut best = 0;
    let mut best_len = f64::NEG_INFINITY;
    for (i, (p, q)) in sides.into_iter().enumerate() {
        let len = agent.clip_segment_length(p, q);
        // Strictly greater: ties keep the earlier side, like numpy's argmax. Lengths within
        // rounding noise of each other count as ties.
        if len > best_len + 1e-9 {
            best = i;
            best_len = len;
        }
    }
    match best {
        0 => CollisionKind::Front,
        1 => CollisionKind::Rear,
        _ => CollisionKind::Side,
    }
}

/// The l5kit prefilter: two boxes can only touch if their centres are closer than the sum of
/// their half-diagonals.
#[inline]
pub fn may_touch(a: &OrientedBox, b: &OrientedBox) -> bool {
    let r = a.half_diagonal() + b.half_diagonal();
    (a.center - b.center).norm_squared() < r * r
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    fn ego() -> OrientedBox {
        OrientedBox::new(Vec2::zeros(), 0.0, 4.87, 1.85)
    }

    #[test]
    fn compose_and_relative_are_inverse() {
        let a = Pose2::new(3.0, -2.0, 0.7);
        let b = Pose2::new(-1.5, 4.0, -2.9);
        let r = a.relative(&b);
        let back = a.compose(&r);
        assert!((back.x - b.x).abs() < 1e-12 && (back.y - b.y).abs() < 1e-12);
        assert!((wrap_angle(back.yaw - b.yaw)).abs() < 1e-12);
    }

    #[test]
    fn corners_are_in_documented_order() {
        let c = OrientedBox::new(Vec2::new(1.0, 1.0), FRAC_PI_2, 4.0, 2.0).corners();
        // Heading +y: front-left is at +y front and -x (left of +y is -x).
        assert!((c[0] - Vec2::new(0.0, 3.0)).norm() < 1e-12);
        assert!((c[1] - Vec2::new(2.0, 3.0)).norm() < 1e-12);
        assert!((c[2] - Vec2::new(2.0, -1.0)).norm() < 1e-12);
        assert!((c[3] - Vec2::new(0.0, -1.0)).norm() < 1e-12);
    }

    #[test]
    fn identical_box_is_a_side_collision() {
        // Every side lies on the agent's boundary, so each overlaps over its full length; the
        // long sides (4.87 m) beat front and rear (1.85 m), and left comes before right.
        let e = ego();
        assert!(e.intersects(&e));
        assert_eq!(classify_collision(&e, &e), CollisionKind::Side);
    }

    #[test]
    fn box_inside_the_ego_touches_no_side_and_is_front() {
        let inner = OrientedBox::new(Vec2::new(0.3, 0.1), 0.4, 1.0, 0.5);
        assert!(ego().intersects(&inner));
        assert_eq!(classify_collision(&ego(), &inner), CollisionKind::Front);
    }

    #[test]
    fn corner_overlap_picks_the_side_with_the_longer_cut() {
        // Agent over the front-left corner, reaching 1.0 m back along the left side and 0.3 m
        // across the front: left wins.
        let agent = OrientedBox::new(Vec2::new(2.435 + 1.0, 0.925 + 0.5), 0.0, 4.0, 1.6);
        // It spans x in [1.435, 5.435], y in [0.625, 2.225]: front overlap y in [0.625, 0.925]
        // = 0.3 m, left overlap x in [1.435, 2.435] = 1.0 m.
        let e = ego();
        assert!(e.intersects(&agent));
        let [fl, fr, rr, rl] = e.corners();
        assert!((agent.clip_segment_length(fl, fr) - 0.3).abs() < 1e-6);
        assert!((agent.clip_segment_length(fl, rl) - 1.0).abs() < 1e-6);
        assert_eq!(agent.clip_segment_length(rr, rl), 0.0);
        assert_eq!(classify_collision(&e, &agent), CollisionKind::Side);
        // Over the rear-right corner with a wider cut across the rear: rear wins.
        let agent = OrientedBox::new(Vec2::new(-2.435 - 1.9, -0.925 + 0.2), 0.0, 4.0, 1.6);
        // x in [-6.335, -2.335], y in [-1.525, 0.075]: rear cut y in [-0.925, 0.075] = 1.0 m,
        // right cut x in [-2.435, -2.335] = 0.1 m.
        assert_eq!(classify_collision(&e, &agent), CollisionKind::Rear);
    }

    #[test]
    fn t_bone_into_the_left_side_is_side() {
        // A car perpendicular to the ego, its nose 0.4 m into the ego's left flank.
        let agent = OrientedBox::new(Vec2::new(0.0, 0.925 + 2.25 - 0.4), -FRAC_PI_2, 4.5, 1.8);
        assert!(ego().intersects(&agent));
        assert_eq!(classify_collision(&ego(), &agent), CollisionKind::Side);
        // And nose-first into the ego's front bumper: front.
        let agent = OrientedBox::new(
            Vec2::new(2.435 + 2.25 - 0.4, 0.0),
            std::f64::consts::PI,
            4.5,
            1.8,
        );
        assert_eq!(classify_collision(&ego(), &agent), CollisionKind::Front);
    }

    #[test]
    fn touching_boxes_intersect_and_gaps_do_not() {
        // Shared edge behind the ego: shapely's intersects is true, and the shared segment is
        // the ego's whole rear side.
        let behind = OrientedBox::new(Vec2::new(-4.87, 0.0), 0.0, 4.87, 1.85);
        assert!(ego().intersects(&behind));
        assert_eq!(classify_collision(&ego(), &behind), CollisionKind::Rear);
        // Corner to corner only.
        let diag = OrientedBox::new(Vec2::new(4.87, 1.85), 0.0, 4.87, 1.85);
        assert!(ego().intersects(&diag));
        // A millimetre apart.
        let gap = OrientedBox::new(Vec2::new(-4.871, 0.0), 0.0, 4.87, 1.85);
        assert!(!ego().intersects(&gap));
    }

    #[test]
    fn rotated_boxes_use_exact_geometry() {
        // Two boxes rotated by 45 degrees whose axis-aligned bounds overlap but which do not:
        // a square rotated 45 degrees just beyond the ego's front-left corner.
        let d = 0.5f64.sqrt(); // half-diagonal of a 1 m square
        let near_miss = OrientedBox::new(
            Vec2::new(2.435 + d + 0.01, 0.925 + 0.0),
            std::f64::consts::FRAC_PI_4,
            1.0,
            1.0,
        );
        // Its leftmost vertex is at x = 2.445 > 2.435: no contact, although its AABB starts
        // at 2.435 + 0.01 - ... and overlaps the ego's AABB in y.
        assert!(!ego().intersects(&near_miss));
        let hit = OrientedBox::new(
            Vec2::new(2.435 + d - 0.1, 0.0),
            std::f64::consts::FRAC_PI_4,
            1.0,
            1.0,
        );
        assert!(ego().intersects(&hit));
        // Its left vertex pokes 0.1 m into the front bumper at y = 0: the cut along the front
        // side is 2 * 0.1 = 0.2 m long (45-degree flanks).
        let [fl, fr, ..] = ego().corners();
        let cut = hit.clip_segment_length(fl, fr);
        assert!((cut - 0.2).abs() < 1e-6, "front cut {cut}");
        assert_eq!(classify_collision(&ego(), &hit), CollisionKind::Front);
        // A rotated ego: the same configuration turned by 1 rad stays a front collision.
        let rot = Pose2::new(0.0, 0.0, 1.0);
        let e = OrientedBox::new(Vec2::zeros(), 1.0, 4.87, 1.85);
        let c = rot.compose(&Pose2::new(hit.center.x, hit.center.y, hit.yaw));
        let hit_r = OrientedBox::new(c.position(), c.yaw, 1.0, 1.0);
        assert_eq!(classify_collision(&e, &hit_r), CollisionKind::Front);
    }

    #[test]
    fn prefilter_is_conservative() {
        let far = OrientedBox::new(Vec2::new(10.0, 0.0), 0.0, 4.0, 2.0);
        assert!(!may_touch(&ego(), &far));
        let near = OrientedBox::new(Vec2::new(4.0, 0.0), 0.0, 4.0, 2.0);
        assert!(may_touch(&ego(), &near));
    }
}
