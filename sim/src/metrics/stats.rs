//! Paired comparisons of failure rates on the same windows: what Table 2 needs to say whether one
//! policy fails less than another, and what the window count could have shown.
//!
//! - [`mcnemar_exact`]: the exact two-sided McNemar test on the discordant windows (failing for
//!   one policy only);
//! - [`wilson`]: the Wilson score interval of one rate;
//! - [`paired_difference`]: the difference of two paired rates with the Agresti-Min interval
//!   (a Wald interval after adding 1/2 to each of the four cells, which keeps its coverage near
//!   nominal down to a handful of discordant windows);
//! - [`Power`]: the smallest effect a window count can detect, exactly (every discordant window
//!   one way) and by Connor's sample-size formula for paired proportions.
//!
//! Written here rather than taken from a statistics crate: each is a few lines over a normal
//! quantile ([`normal_quantile`], Acklam's approximation), and the binomial tail is summed in log
//! space so that thousands of windows neither overflow nor underflow.

use serde::{Deserialize, Serialize};

/// Exact two-sided McNemar test: with `b` and `c` the discordant counts (pairs failing only
/// under A, only under B), p = min(1, 2 * P[X <= min(b, c)]) for X ~ Binomial(b + c, 1/2), and
/// 1 without discordant pairs. The binomial terms are summed in log space (log-sum-exp), so
/// b + c of many thousands neither overflows nor underflows to a wrong 0.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k = b.min(c);
    // ln C(n, j) for j = 0..=k, by C(n, j + 1) = C(n, j) * (n - j) / (j + 1).
    let mut terms = Vec::with_capacity(k + 1);
    let mut ln_c = 0.0f64;
    for j in 0..=k {
        terms.push(ln_c);
        ln_c += ((n - j) as f64).ln() - ((j + 1) as f64).ln();
    }
    let max = terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let ln_sum = max + terms.iter().map(|t| (t - max).exp()).sum::<f64>().ln();
    let ln_p = std::f64::consts::LN_2 + ln_sum - n as f64 * std::f64::consts::LN_2;
    ln_p.exp().min(1.0)
}

/// The standard normal quantile: x with P[Z <= x] = p, for p in (0, 1) (Acklam's rational
/// approximation, relative error below 1.2e-9). Infinite at 0 and 1, NaN outside.
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    const LOW: f64 = 0.02425;
    if p.is_nan() || !(0.0..=1.0).contains(&p) {
        return f64::NAN;
    }
    if p == 0.0 {
        return f64::NEG_INFINITY;
    }
    if p == 1.0 {
        return f64::INFINITY;
    }
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - LOW {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// A rate with its confidence interval (fractions in [0, 1]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    pub estimate: f64,
    pub low: f64,
    pub high: f64,
}

/// The Wilson score interval of `k` failures in `n` windows at confidence `level` (e.g. 0.95).
/// Without windows: the estimate 0 in [0, 1].
pub fn wilson(k: usize, n: usize, level: f64) -> Interval {
    if n == 0 {
        return Interval {
            estimate: 0.0,
            low: 0.0,
            high: 1.0,
        };
    }
    let z = normal_quantile(0.5 + 0.5 * level);
    let (nf, p) = (n as f64, k as f64 / n as f64);
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * nf)) / (1.0 + z2 / nf);
    let half = z / (1.0 + z2 / nf) * (p * (1.0 - p) / nf + z2 / (4.0 * nf * nf)).sqrt();
    Interval {
        estimate: p,
        low: (centre - half).max(0.0),
        high: (centre + half).min(1.0),
    }
}

/// Rate of A minus rate of B on `n` paired windows, `b` failing only under A and `c` only
/// under B: the estimate (b - c) / n with the Agresti-Min interval at `level`.
pub fn paired_difference(b: usize, c: usize, n: usize, level: f64) -> Interval {
    if n == 0 {
        return Interval {
            estimate: 0.0,
            low: -1.0,
            high: 1.0,
        };
    }
    let z = normal_quantile(0.5 + 0.5 * level);
    let m = n as f64 + 2.0;
    let (pb, pc) = ((b as f64 + 0.5) / m, (c as f64 + 0.5) / m);
    let d = pb - pc;
    let half = z * ((pb + pc - d * d) / m).sqrt();
    Interval {
        estimate: (b as f64 - c as f64) / n as f64,
        low: (d - half).max(-1.0),
        high: (d + half).min(1.0),
    }
}

/// What a paired comparison on `windows` windows can detect at two-sided significance `alpha`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Power {
    pub windows: usize,
    pub alpha: f64,
    pub power: f64,
    /// The fewest discordant windows, all favouring one policy, for which the exact McNemar
    /// test gives p < alpha (8 at alpha = 0.01): no smaller difference in failing windows is
    /// ever significant.
    pub min_discordant: usize,
    /// The discordant rate the approximate figure assumes (fraction of the windows).
    pub discordant_rate: f64,
    /// The smallest difference of the two failure rates (fraction of the windows) detected with
    /// probability `power` when that fraction of windows is discordant (Connor 1987); `None`
    /// when no difference up to the discordant rate is.
    pub min_difference: Option<f64>,
}

impl Power {
    /// The power of a paired comparison on `windows` windows whose discordant rate is
    /// `discordant_rate` (use the observed one).
    pub fn of(windows: usize, discordant_rate: f64, alpha: f64, power: f64) -> Power {
        let min_discordant = (1..=64)
            .find(|&k| mcnemar_exact(0, k) < alpha)
            .unwrap_or(usize::MAX);
        let psi = discordant_rate.clamp(0.0, 1.0);
        let (za, zb) = (normal_quantile(1.0 - alpha / 2.0), normal_quantile(power));
        let n = windows as f64;
        // Windows Connor's formula needs for a difference d at discordant rate psi; it falls as d
        // grows to its largest possible value, psi (every discordant window one way), so the
        // smallest detectable d is found by bisection.
        let needed =
            |d: f64| (za * psi.sqrt() + zb * (psi - d * d).max(0.0).sqrt()).powi(2) / (d * d);
        let min_difference = if windows == 0 || psi == 0.0 || needed(psi) > n {
            None
        } else {
            let (mut lo, mut hi) = (0.0f64, psi);
            for _ in 0..100 {
                let mid = 0.5 * (lo + hi);
                if needed(mid) > n {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            // At least what the exact test can ever detect.
            Some(hi.max(min_discordant as f64 / n))
        };
        Power {
            windows,
            alpha,
            power,
            min_discordant,
            discordant_rate: psi,
            min_difference,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reference values: b = 0, c = 6: 2 / 2^6; b = 1, c = 9: 2 * 11 / 2^10 = 0.021484375;
    /// b = 3, c = 10: 2 * (1 + 13 + 78 + 286) / 2^13 = 0.0922851...; equal counts: 1.
    #[test]
    fn mcnemar_exact_matches_the_binomial_test() {
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.max(1e-300);
        assert!(close(mcnemar_exact(0, 6), 0.03125));
        assert!(close(mcnemar_exact(6, 0), 0.03125));
        assert!(close(mcnemar_exact(1, 9), 22.0 / 1024.0));
        assert!(close(mcnemar_exact(3, 10), 2.0 * 378.0 / 8192.0));
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        assert_eq!(mcnemar_exact(1, 0), 1.0);
        for n in [1, 2, 7, 50, 1000] {
            assert_eq!(mcnemar_exact(n, n), 1.0, "b = c = {n}");
        }
        // Large n: 2 * 2^-3000 underflows f64 but must be 0 (not NaN); 1400 vs 1600 is about
        // 2.7e-4 (normal approximation with continuity: z = 199 / sqrt(3000) = 3.633).
        assert_eq!(mcnemar_exact(0, 3000), 0.0);
        let p = mcnemar_exact(1400, 1600);
        assert!(p > 2.0e-4 && p < 3.5e-4, "{p}");
        assert!(mcnemar_exact(1500, 1510) > 0.8);
    }

    #[test]
    fn normal_quantiles_match_the_tables() {
        for (p, z) in [
            (0.975, 1.959_963_984_540_054),
            (0.995, 2.575_829_303_548_901),
            (0.8, 0.841_621_233_572_914_3),
            (0.5, 0.0),
            (0.01, -2.326_347_874_040_841),
            (1e-6, -4.753_424_308_822_899),
        ] {
            assert!((normal_quantile(p) - z).abs() < 1e-8, "{p}");
        }
        assert!(normal_quantile(1.5).is_nan());
        assert_eq!(normal_quantile(0.0), f64::NEG_INFINITY);
    }

    /// Wilson (1927) for 10 of 100 at 95 %: [0.0552, 0.1744]; 0 of 50: [0, 0.0714].
    #[test]
    fn wilson_intervals_match_published_values() {
        let i = wilson(10, 100, 0.95);
        assert_eq!(i.estimate, 0.1);
        assert!(
            (i.low - 0.05523).abs() < 5e-5 && (i.high - 0.17437).abs() < 5e-5,
            "{i:?}"
        );
        let z = wilson(0, 50, 0.95);
        assert_eq!(z.low, 0.0);
        assert!((z.high - 0.07135).abs() < 5e-5, "{z:?}");
        assert_eq!(wilson(0, 0, 0.95).high, 1.0);
    }

    /// Agresti and Min (2005): 9 vs 3 discordant in 100 pairs: d = 0.06; the adjusted interval
    /// is centred at (9.5 - 3.5) / 102 with half-width 1.96 sqrt((13/102 - d'^2) / 102).
    #[test]
    fn paired_differences_use_the_adjusted_wald_interval() {
        let i = paired_difference(9, 3, 100, 0.95);
        assert!((i.estimate - 0.06).abs() < 1e-12);
        let d: f64 = 6.0 / 102.0;
        let half = 1.959_963_984_540_054 * ((13.0 / 102.0 - d * d) / 102.0).sqrt();
        assert!((i.low - (d - half)).abs() < 1e-9 && (i.high - (d + half)).abs() < 1e-9);
        // Symmetric, and containing 0 without discordance.
        let s = paired_difference(3, 9, 100, 0.95);
        assert!((s.low + i.high).abs() < 1e-12);
        let none = paired_difference(0, 0, 500, 0.95);
        assert!(none.low < 0.0 && none.high > 0.0 && none.high < 0.01);
    }

    #[test]
    fn power_says_what_the_window_count_can_detect() {
        let p = Power::of(100, 0.2, 0.01, 0.8);
        // 2 / 2^7 = 0.0156 >= 0.01 > 2 / 2^8.
        assert_eq!(p.min_discordant, 8);
        assert_eq!(Power::of(100, 0.2, 0.05, 0.8).min_discordant, 6);
        // Connor's formula at the detected difference gives back the window count.
        let d = p.min_difference.expect("detectable");
        let (za, zb) = (2.575_829_303_548_901, 0.841_621_233_572_914_3);
        let n = (za * 0.2f64.sqrt() + zb * (0.2 - d * d).sqrt()).powi(2) / (d * d);
        assert!((n - 100.0).abs() < 1e-6, "{n}");
        // More windows detect smaller differences; too few detect none.
        let big = Power::of(5000, 0.2, 0.01, 0.8)
            .min_difference
            .expect("detectable");
        assert!(big < d / 5.0, "{big} vs {d}");
        assert_eq!(Power::of(10, 0.1, 0.01, 0.8).min_difference, None);
        assert_eq!(Power::of(100, 0.0, 0.01, 0.8).min_difference, None);
    }
}
