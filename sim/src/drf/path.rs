//! A traffic agent's logged path as a function of arc length (DRF.md section 3): DRF agents keep
//! their logged path and only their speed is simulated.
//!
//! The path is the polyline of the agent's logged positions from the scenario's start frame to
//! its last kept frame (future frames included), with points closer than a minimum spacing to
//! the previous one dropped so that a car standing still does not jitter. Positions are
//! interpolated linearly in arc length and headings between vertex tangents (the mean of the two
//! adjacent chords, exact for a sampled circle). Past the end the path continues straight along
//! its last heading; a path of one point runs along the agent's logged yaw.

use crate::geometry::{Pose2, Vec2, wrap_angle};

/// Default minimum spacing (m) between kept path points.
pub const MIN_SPACING: f64 = 0.5;

/// Arc-length parametrised logged path.
#[derive(Debug, Clone, PartialEq)]
pub struct LoggedPath {
    points: Vec<Vec2>,
    /// Arc length at each point.
    cum: Vec<f64>,
    /// Tangent heading at each point.
    tangent: Vec<f64>,
    /// Heading of the extrapolation past the end (and before the start).
    end_yaw: f64,
    start_yaw: f64,
}

/// Where the last lookup on a path ended, so that the next forward lookup is O(1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PathCursor {
    /// Index of the segment last looked up.
    pub(crate) segment: usize,
}

impl LoggedPath {
    /// A path through `positions` (the first is s = 0); `yaw` is the heading used when the path
    /// has a single point. Non-finite positions are skipped.
    pub fn new(positions: impl IntoIterator<Item = Vec2>, yaw: f64, min_spacing: f64) -> Self {
        // Zero-length segments would have no direction.
        let min_spacing = if min_spacing > 1e-9 {
            min_spacing
        } else {
            1e-9
        };
        let mut points: Vec<Vec2> = Vec::new();
        for p in positions {
            if !(p.x.is_finite() && p.y.is_finite()) {
                continue;
            }
            match points.last() {
                Some(last) if (p - last).norm() < min_spacing => {}
                _ => points.push(p),
            }
        }
        let yaw = if yaw.is_finite() { yaw } else { 0.0 };
        if points.is_empty() {
            points.push(Vec2::zeros());
        }
        let mut cum = Vec::with_capacity(points.len());
        cum.push(0.0);
        let mut dirs = Vec::with_capacity(points.len().saturating_sub(1));
        for w in points.windows(2) {
            let d = w[1] - w[0];
            let len = d.norm();
            cum.push(cum.last().copied().unwrap_or(0.0) + len);
            dirs.push(d / len);
        }
        let n = points.len();
        let tangent: Vec<f64> = (0..n)
            .map(|i| {
                let d = match (i.checked_sub(1).and_then(|k| dirs.get(k)), dirs.get(i)) {
                    (Some(a), Some(b)) => a + b,
                    (Some(a), None) => *a,
                    (None, Some(b)) => *b,
                    (None, None) => return yaw,
                };
                if d.norm_squared() > 0.0 {
                    d.y.atan2(d.x)
                } else {
                    // A hairpin reversal: take the incoming chord.
                    dirs[i - 1].y.atan2(dirs[i - 1].x)
                }
            })
            .collect();
        let end_yaw = dirs.last().map_or(yaw, |d| d.y.atan2(d.x));
        let start_yaw = dirs.first().map_or(yaw, |d| d.y.atan2(d.x));
        LoggedPath {
            points,
            cum,
            tangent,
            end_yaw,
            start_yaw,
        }
    }

    /// Length of the logged part (m).
    pub fn length(&self) -> f64 {
        self.cum.last().copied().unwrap_or(0.0)
    }

    /// Number of kept points.
    pub fn num_points(&self) -> usize {
        self.points.len()
    }

    /// Moves `cursor` to the segment holding `s` (segments `0..n-1`; `n-1` means past the end).
    #[inline]
    fn seek(&self, s: f64, cursor: &mut PathCursor) -> usize {
        let last = self.points.len() - 1;
        let mut i = cursor.segment.min(last);
        while i < last && self.cum[i + 1] <= s {
            i += 1;
        }
        while i > 0 && self.cum[i] > s {
            i -= 1;
        }
        cursor.segment = i;
        i
    }

    /// The pose at arc length `s` (extrapolated straight beyond either end). `cursor` makes
    /// forward lookups O(1); any cursor gives the same answer.
    pub fn pose_at(&self, s: f64, cursor: &mut PathCursor) -> Pose2 {
        let i = self.seek(s, cursor);
        let last = self.points.len() - 1;
        if s < 0.0 {
            let (sn, cs) = self.start_yaw.sin_cos();
            let p = self.points[0] + Vec2::new(cs, sn) * s;
            return Pose2::new(p.x, p.y, self.start_yaw);
        }
        if i >= last {
            let (sn, cs) = self.end_yaw.sin_cos();
            let p = self.points[last] + Vec2::new(cs, sn) * (s - self.cum[last]);
            return Pose2::new(p.x, p.y, self.end_yaw);
        }
        let len = self.cum[i + 1] - self.cum[i];
        let t = ((s - self.cum[i]) / len).clamp(0.0, 1.0);
        let p = self.points[i] + (self.points[i + 1] - self.points[i]) * t;
        let yaw =
            wrap_angle(self.tangent[i] + t * wrap_angle(self.tangent[i + 1] - self.tangent[i]));
        Pose2::new(p.x, p.y, yaw)
    }

    /// The arc length of `point`'s projection onto the path, searching forward from `cursor`
    /// (which it advances) up to `reach` metres of arc past the cursor's segment: the inverse of
    /// [`LoggedPath::pose_at`] for a point on the path, without ambiguity where the path comes
    /// back near itself. Beyond the last point it projects onto the straight extrapolation.
    pub fn locate(&self, point: Vec2, reach: f64, cursor: &mut PathCursor) -> f64 {
        let last = self.points.len() - 1;
        let first = cursor.segment.min(last);
        let limit = self.cum[first] + reach.max(0.0);
        let mut best: Option<(f64, f64, usize)> = None;
        let mut i = first;
        while i < last && self.cum[i] <= limit {
            let (a, b) = (self.points[i], self.points[i + 1]);
            let d = b - a;
            let len = self.cum[i + 1] - self.cum[i];
            let t = ((point - a).dot(&d) / (len * len)).clamp(0.0, 1.0);
            let dist = (a + d * t - point).norm_squared();
            if best.is_none_or(|(bd, _, _)| dist < bd) {
                best = Some((dist, self.cum[i] + t * len, i));
            }
            i += 1;
        }
        // The straight continuation past the last point.
        let (sn, cs) = self.end_yaw.sin_cos();
        let along = (point - self.points[last]).dot(&Vec2::new(cs, sn));
        if along > 0.0 || best.is_none() {
            let foot = self.points[last] + Vec2::new(cs, sn) * along.max(0.0);
            let dist = (foot - point).norm_squared();
            if best.is_none_or(|(bd, _, _)| dist < bd) {
                best = Some((dist, self.cum[last] + along.max(0.0), last));
            }
        }
        let (_, s, seg) = best.unwrap_or((0.0, 0.0, first));
        cursor.segment = seg;
        s
    }

    /// Curvature (1/m) of the arc that leaves `pose` along its heading and passes through the
    /// path point `lookahead` metres further along the path than `s` (pure pursuit).
    pub fn curvature_ahead(
        &self,
        pose: &Pose2,
        s: f64,
        lookahead: f64,
        cursor: &PathCursor,
    ) -> f64 {
        let mut ahead = *cursor;
        let target = self.pose_at(s + lookahead, &mut ahead).position();
        let local = pose.to_local(target);
        let d2 = local.norm_squared();
        if d2 > 1e-12 { 2.0 * local.y / d2 } else { 0.0 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn interpolates_by_arc_length() {
        // An L: 10 m east, then 5 m north.
        let pts = [
            Vec2::new(0.0, 0.0),
            Vec2::new(5.0, 0.0),
            Vec2::new(10.0, 0.0),
            Vec2::new(10.0, 5.0),
        ];
        let path = LoggedPath::new(pts, 0.0, MIN_SPACING);
        assert_eq!(path.length(), 15.0);
        let mut c = PathCursor::default();
        let p = path.pose_at(2.5, &mut c);
        assert!((p.x - 2.5).abs() < 1e-12 && p.y.abs() < 1e-12 && p.yaw.abs() < 1e-12);
        let p = path.pose_at(12.0, &mut c);
        assert!((p.x - 10.0).abs() < 1e-12 && (p.y - 2.0).abs() < 1e-12);
        // At the corner the tangent is the mean of the two chords: 45 degrees.
        let p = path.pose_at(10.0, &mut c);
        assert!((p.yaw - FRAC_PI_2 / 2.0).abs() < 1e-12, "{p:?}");
        // Going back with an advanced cursor gives the same answer as a fresh one.
        let back = path.pose_at(2.5, &mut c);
        assert_eq!(back, path.pose_at(2.5, &mut PathCursor::default()));
    }

    #[test]
    fn extrapolates_along_the_last_heading() {
        let pts = [
            Vec2::new(0.0, 0.0),
            Vec2::new(3.0, 4.0),
            Vec2::new(6.0, 8.0),
        ];
        let path = LoggedPath::new(pts, 0.0, MIN_SPACING);
        let p = path.pose_at(20.0, &mut PathCursor::default());
        assert!((p.x - 12.0).abs() < 1e-9 && (p.y - 16.0).abs() < 1e-9);
        assert!((p.yaw - 4f64.atan2(3.0)).abs() < 1e-12);
        // A parked car: jitter below the spacing collapses to one point, which runs along its
        // logged yaw.
        let jitter = [
            Vec2::new(1.0, 1.0),
            Vec2::new(1.05, 0.98),
            Vec2::new(0.97, 1.02),
        ];
        let path = LoggedPath::new(jitter, FRAC_PI_2, MIN_SPACING);
        assert_eq!(path.num_points(), 1);
        let p = path.pose_at(3.0, &mut PathCursor::default());
        assert!((p.x - 1.0).abs() < 1e-12 && (p.y - 4.0).abs() < 1e-12);
        assert!((p.yaw - FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn curvature_of_a_sampled_circle() {
        // Points every 1.3 m on a circle of radius 25 m turning left, starting heading +x.
        let r = 25.0;
        let pts: Vec<Vec2> = (0..60)
            .map(|k| {
                let a = k as f64 * 1.3 / r;
                Vec2::new(r * a.sin(), r - r * a.cos())
            })
            .collect();
        let path = LoggedPath::new(pts.clone(), 0.0, MIN_SPACING);
        let mut c = PathCursor::default();
        let pose = path.pose_at(13.0, &mut c);
        let k = path.curvature_ahead(&pose, 13.0, 10.0, &c);
        assert!((k * r - 1.0).abs() < 0.01, "curvature {k}");
        // Mirrored: turning right gives the negative curvature.
        let mirrored: Vec<Vec2> = pts.iter().map(|p| Vec2::new(p.x, -p.y)).collect();
        let path = LoggedPath::new(mirrored, 0.0, MIN_SPACING);
        let mut c = PathCursor::default();
        let pose = path.pose_at(13.0, &mut c);
        assert!((path.curvature_ahead(&pose, 13.0, 10.0, &c) + k).abs() < 1e-9);
        // A straight path has zero curvature, also past its end.
        let line = LoggedPath::new([Vec2::new(0.0, 0.0), Vec2::new(10.0, 0.0)], 0.0, 0.5);
        let pose = line.pose_at(8.0, &mut PathCursor::default());
        assert_eq!(
            line.curvature_ahead(&pose, 8.0, 10.0, &PathCursor::default()),
            0.0
        );
    }
}
