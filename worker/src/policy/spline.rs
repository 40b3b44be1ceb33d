//! The spline head's geometry: one cubic Bezier segment per dimension (x, y, yaw) over the
//! next second, starting at the ego (0, 0, 0) and interpolating the expert's poses at +0.1,
//! +0.5 and +1.0 s (POLICY.md).
//!
//! With the curve parameter `u` = seconds ahead, the Bernstein basis evaluated at the four
//! control instants (0, 0.1, 0.5, 1.0) forms a constant 4x4 system; it is inverted once. The
//! first control point is always 0 (the curve starts at the ego), so a spline is described by
//! 9 numbers: control points 1..=3, each (x, y, yaw). Their layout in a coefficient vector is
//! `[x1, x2, x3, y1, y2, y3, yaw1, yaw2, yaw3]`.

use std::sync::LazyLock;

use drfsearch_sim::geometry::Pose2;
use nalgebra::{Matrix4, Vector4};

/// Coefficients per spline: 3 free control points times (x, y, yaw).
pub const NUM_COEFFS: usize = 9;

/// The control instants in seconds (= curve parameter `u`) interpolated by the spline.
pub const CONTROL_TIMES: [f64; 4] = [0.0, 0.1, 0.5, 1.0];

/// The future logged frames (steps ahead at 10 Hz) whose poses the spline interpolates.
pub const CONTROL_STEPS: [usize; 3] = [1, 5, 10];

/// The cubic Bernstein basis at `u`.
#[inline]
pub fn bernstein(u: f64) -> [f64; 4] {
    let v = 1.0 - u;
    [v * v * v, 3.0 * u * v * v, 3.0 * u * u * v, u * u * u]
}

/// The inverse of the interpolation matrix `A[j][i] = b_i(u_j)`: control points = `A^-1 y`.
static INTERPOLATION_INVERSE: LazyLock<Matrix4<f64>> = LazyLock::new(|| {
    let mut a = Matrix4::zeros();
    for (j, &u) in CONTROL_TIMES.iter().enumerate() {
        for (i, b) in bernstein(u).into_iter().enumerate() {
            a[(j, i)] = b;
        }
    }
    // The Bernstein basis at distinct instants is a Vandermonde-like system: always invertible.
    a.try_inverse().unwrap_or_else(Matrix4::identity)
});

/// The 9 coefficients of the spline through (0, 0, 0) and `poses` (at +0.1, +0.5, +1.0 s, in
/// the current ego frame). Yaw is treated as a plain number: give relative, wrapped yaws.
pub fn poses_to_coeffs(poses: &[Pose2; 3]) -> [f64; NUM_COEFFS] {
    let inv = &*INTERPOLATION_INVERSE;
    let mut out = [0.0; NUM_COEFFS];
    let dims: [fn(&Pose2) -> f64; 3] = [|p| p.x, |p| p.y, |p| p.yaw];
    for (d, get) in dims.iter().enumerate() {
        let y = Vector4::new(0.0, get(&poses[0]), get(&poses[1]), get(&poses[2]));
        let c = inv * y;
        // c[0] is the start point, 0 up to rounding: the ego is at its own origin.
        out[3 * d] = c[1];
        out[3 * d + 1] = c[2];
        out[3 * d + 2] = c[3];
    }
    out
}

/// The spline's pose at `u` in [0, 1] (seconds ahead), in the ego frame it was planned in.
pub fn eval(coeffs: &[f64; NUM_COEFFS], u: f64) -> Pose2 {
    let b = bernstein(u);
    let dim = |d: usize| b[1] * coeffs[3 * d] + b[2] * coeffs[3 * d + 1] + b[3] * coeffs[3 * d + 2];
    Pose2::new(dim(0), dim(1), dim(2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn round_trip_reproduces_random_control_poses() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..1000 {
            let mut poses = [Pose2::default(); 3];
            for p in &mut poses {
                *p = Pose2::new(
                    rng.random_range(-30.0..30.0),
                    rng.random_range(-10.0..10.0),
                    rng.random_range(-3.0..3.0),
                );
            }
            let c = poses_to_coeffs(&poses);
            for (p, &u) in poses.iter().zip(&CONTROL_TIMES[1..]) {
                let q = eval(&c, u);
                assert!((q.x - p.x).abs() < 1e-9, "x at u={u}: {} vs {}", q.x, p.x);
                assert!((q.y - p.y).abs() < 1e-9, "y at u={u}: {} vs {}", q.y, p.y);
                assert!((q.yaw - p.yaw).abs() < 1e-9, "yaw at u={u}");
            }
            let start = eval(&c, 0.0);
            assert_eq!((start.x, start.y, start.yaw), (0.0, 0.0, 0.0));
        }
    }

    #[test]
    fn straight_constant_speed_motion_has_evenly_spaced_control_points() {
        // x(u) = 10 u: a cubic Bezier reproduces a line with control points at 1/3 and 2/3.
        let poses = [
            Pose2::new(1.0, 0.0, 0.0),
            Pose2::new(5.0, 0.0, 0.0),
            Pose2::new(10.0, 0.0, 0.0),
        ];
        let c = poses_to_coeffs(&poses);
        assert!((c[0] - 10.0 / 3.0).abs() < 1e-9);
        assert!((c[1] - 20.0 / 3.0).abs() < 1e-9);
        assert!((c[2] - 10.0).abs() < 1e-9);
        assert!(c[3..].iter().all(|v| v.abs() < 1e-12));
        assert!((eval(&c, 0.3).x - 3.0).abs() < 1e-9);
    }
}
