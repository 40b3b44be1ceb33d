//! The speed that reaches a target risk, in closed form (DRF.md section 2, last point).
//!
//! With the quadrature samples (s_k, g_k) fixed, risk(d) = p * sum over s_k <= d of
//! g_k (d - s_k)^2: continuous, non-decreasing, and quadratic in d between consecutive s_k. So
//! the look-ahead with a given risk is found by walking the samples in order of s with running
//! sums of g, g s and g s^2 and solving one quadratic, with no numerical 1-D search.

use super::params::FieldParams;
use super::risk::RiskSamples;

impl RiskSamples {
    /// The smallest look-ahead `d` in `[d_lo, d_hi]` with `risk(d, p) >= target`: `d_lo` when
    /// the risk there already reaches the target, `d_hi` when even `d_hi` stays below it.
    /// Exact up to rounding. The samples must have been gathered with `d_max >= d_hi`.
    pub fn d_la_for_risk(&mut self, target: f64, p: f64, d_lo: f64, d_hi: f64) -> f64 {
        if d_lo.is_nan() || d_hi.is_nan() || d_hi <= d_lo || target.is_nan() || target <= 0.0 {
            return d_lo;
        }
        if p.is_nan() || p <= 0.0 {
            return d_hi;
        }
        let t = target / p;
        // Running sums over the active samples (s <= current segment start).
        let (mut a0, mut a1, mut a2) = (0.0f64, 0.0f64, 0.0f64);
        self.scratch.clear();
        for (&s, &g) in self.s.iter().zip(&self.g) {
            if s <= d_lo {
                a0 += g;
                a1 += g * s;
                a2 += g * s * s;
            } else if s < d_hi {
                self.scratch.push((s, g));
            }
        }
        self.scratch.sort_unstable_by(|x, y| x.0.total_cmp(&y.0));
        let mut b = d_lo;
        let breaks = self
            .scratch
            .iter()
            .copied()
            .chain(std::iter::once((d_hi, 0.0)));
        for (e, g) in breaks {
            // F(b + u) = a0 u^2 + 2 b1 u + b2 on [b, e], with b2 = F(b) < t.
            let b1 = a0 * b - a1;
            let b2 = (a0 * b * b - 2.0 * a1 * b + a2).max(0.0);
            if b2 >= t {
                return b;
            }
            let u_end = e - b;
            let f_end = a0 * u_end * u_end + 2.0 * b1 * u_end + b2;
            if f_end >= t {
                let rest = t - b2;
                let den = b1.max(0.0) + (b1 * b1 + a0 * rest).max(0.0).sqrt();
                let u = if den > 0.0 { rest / den } else { u_end };
                return (b + u).clamp(b, e);
            }
            a0 += g;
            a1 += g * e;
            a2 += g * e * e;
            b = e;
        }
        d_hi
    }
}

/// The speed in `[v_lo, v_hi]` whose risk first reaches `target` for the field `params` (its
/// `p`, `safe_distance` and `t_la`), in the sense of [`RiskSamples::d_la_for_risk`].
pub fn speed_for_risk(
    samples: &mut RiskSamples,
    target: f64,
    params: &FieldParams,
    v_lo: f64,
    v_hi: f64,
) -> f64 {
    if params.t_la.is_nan() || params.t_la <= 0.0 {
        // Risk does not depend on speed: every speed or none reaches the target.
        return if samples.risk(params.d_la(v_lo), params.p) >= target {
            v_lo
        } else {
            v_hi
        };
    }
    let d = samples.d_la_for_risk(target, params.p, params.d_la(v_lo), params.d_la(v_hi));
    ((d - params.safe_distance) / params.t_la).clamp(v_lo, v_hi)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drf::field::Field;
    use crate::geometry::{OrientedBox, Pose2, Vec2};

    fn scene_samples(params: &FieldParams, steering: f64, d_max: f64) -> RiskSamples {
        let field = Field::new(Pose2::new(0.0, 0.0, 0.0), steering, params);
        let mut samples = RiskSamples::new();
        for b in [
            OrientedBox::new(Vec2::new(18.0, 0.3), 0.05, 4.5, 1.8),
            OrientedBox::new(Vec2::new(27.0, -1.9), 0.0, 4.8, 1.9),
            OrientedBox::new(Vec2::new(40.0, 1.0), 0.8, 4.5, 1.8),
        ] {
            samples.add_box(&field, &b, 0.0, d_max, params.vehicle_cost);
        }
        samples
    }

    /// Bisection on the monotone risk(v) evaluated directly from the samples.
    fn bisect(samples: &RiskSamples, params: &FieldParams, target: f64, lo: f64, hi: f64) -> f64 {
        let risk = |v: f64| samples.risk(params.d_la(v), params.p);
        if risk(lo) >= target {
            return lo;
        }
        if risk(hi) < target {
            return hi;
        }
        let (mut a, mut b) = (lo, hi);
        for _ in 0..200 {
            let m = 0.5 * (a + b);
            if risk(m) >= target { b = m } else { a = m }
        }
        b
    }

    #[test]
    fn closed_form_matches_bisection() {
        let params = FieldParams::ego_default();
        for steering in [0.0, 0.03, -0.08] {
            let mut samples = scene_samples(&params, steering, params.d_la(20.0));
            assert!(samples.len() > 16);
            let top = samples.risk(params.d_la(20.0), params.p);
            for frac in [1e-4, 0.01, 0.1, 0.3, 0.5, 0.77, 0.95, 1.2] {
                let target = frac * top;
                for (lo, hi) in [(0.0, 20.0), (2.0, 6.0), (5.5, 9.5), (12.0, 16.0)] {
                    let want = bisect(&samples, &params, target, lo, hi);
                    let got = speed_for_risk(&mut samples, target, &params, lo, hi);
                    assert!(
                        (got - want).abs() < 1e-6,
                        "steering {steering} target {target} [{lo}, {hi}]: {got} vs {want}"
                    );
                    // And the risk there is the target (when it is reached inside the window).
                    if got > lo && got < hi {
                        let r = samples.risk(params.d_la(got), params.p);
                        assert!((r / target - 1.0).abs() < 1e-9, "{r} vs {target}");
                    }
                }
            }
        }
    }

    #[test]
    fn edge_cases_clamp_to_the_window() {
        let params = FieldParams::ego_default();
        let mut empty = RiskSamples::new();
        assert_eq!(speed_for_risk(&mut empty, 100.0, &params, 1.0, 3.0), 3.0);
        assert_eq!(speed_for_risk(&mut empty, 0.0, &params, 1.0, 3.0), 1.0);
        let mut samples = scene_samples(&params, 0.0, params.d_la(20.0));
        assert_eq!(speed_for_risk(&mut samples, 1e12, &params, 1.0, 3.0), 3.0);
        assert_eq!(speed_for_risk(&mut samples, 1e-9, &params, 4.0, 9.0), 4.0);
    }
}
