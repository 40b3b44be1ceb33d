//! Accuracy of the risk integral against a fine brute-force reference, and the identities
//! between [`super::box_risk`], [`super::perceived_risk`] and [`super::RiskSamples`].

use super::*;
use crate::geometry::Vec2;
use std::f64::consts::FRAC_PI_2;

fn params() -> FieldParams {
    FieldParams::ego_default()
}

/// Risk of a 4.5 x 1.6 car centred at (d, shift) with yaw `yaw` for the DRF.md setting.
fn risk_at(v: f64, d: f64, shift: f64, yaw: f64) -> f64 {
    let b = OrientedBox::new(Vec2::new(d, shift), yaw, 4.5, 1.6);
    perceived_risk(Pose2::default(), v, 0.0, [b], &params())
}

/// The exact integral by brute force: a fine grid of 2-point Gauss cells (n x n) over the
/// box, which resolves the field's width and its cut-offs to far below 0.1 %.
fn reference(field: &Field, b: &OrientedBox, d_la: f64, p: f64, cost: f64, n: usize) -> f64 {
    let (uf, ul) = b.axes();
    let g2 = 1.0 / 3f64.sqrt();
    let (cf, cl) = (0.5 * b.length / n as f64, 0.5 * b.width / n as f64);
    let mut acc = 0.0;
    for i in 0..n {
        for j in 0..n {
            let (mf, ml) = (
                -0.5 * b.length + cf * (2 * i + 1) as f64,
                -0.5 * b.width + cl * (2 * j + 1) as f64,
            );
            for a in [-g2, g2] {
                for bb in [-g2, g2] {
                    let q = b.center + uf * (mf + cf * a) + ul * (ml + cl * bb);
                    acc += field.z(q, d_la, p);
                }
            }
        }
    }
    acc * cf * cl * cost
}

#[test]
fn reproduces_the_documented_magnitudes() {
    let cases = [
        (5.0, 6.0, 0.0, 2.08e4),
        (5.0, 10.0, 0.0, 1.58e4),
        (5.0, 20.0, 0.0, 6.3e3),
        (10.0, 10.0, 0.0, 5.84e4),
        (13.5, 10.0, 0.0, 1.04e5),
        (10.0, 10.0, 0.8, 3.06e4),
        (10.0, 10.0, 1.5, 2.47e3),
        (10.0, 10.0, 2.0, 84.0),
    ];
    for (v, d, shift, want) in cases {
        let got = risk_at(v, d, shift, 0.0);
        assert!(
            (got / want - 1.0).abs() < 0.02,
            "v {v} d {d} shift {shift}: {got} vs {want}"
        );
    }
    assert!(risk_at(10.0, 10.0, 3.5, 0.0) < 1.0);
}

#[test]
fn quadrature_is_within_one_percent_of_the_exact_integral() {
    let pr = params();
    let cost = pr.vehicle_cost;
    // (steering, speed, box centre, yaw, length, width)
    let cases = [
        (0.0, 10.0, (10.0, 0.0), 0.0, 4.5, 1.6),
        (0.0, 10.0, (10.0, 0.8), 0.0, 4.5, 1.6),
        (0.0, 10.0, (10.0, 1.5), 0.0, 4.5, 1.6),
        (0.0, 10.0, (10.0, 2.0), 0.0, 4.5, 1.6),
        (0.0, 10.0, (10.0, -1.2), 0.0, 4.87, 1.85),
        (0.0, 5.0, (15.0, 0.3), 0.5, 4.5, 1.6),
        (0.0, 5.0, (15.0, 0.0), FRAC_PI_2, 4.5, 1.6),
        (0.0, 5.0, (15.0, 1.0), 1.0, 4.5, 1.6),
        (0.0, 8.0, (20.0, 0.0), 0.3, 12.0, 2.5),
        (0.0, 8.0, (25.0, 0.5), FRAC_PI_2, 12.0, 2.5),
        // Straddling the end of the field (d_la = 37).
        (0.0, 5.0, (36.0, 0.0), 0.0, 4.5, 1.6),
        (0.0, 5.0, (34.0, 0.2), 0.2, 4.5, 1.6),
        // Curved fields, left and right, on and off the arc.
        (0.1, 10.0, (12.0, 0.9), 0.1, 4.5, 1.6),
        (0.1, 10.0, (12.0, 1.7), 0.1, 4.5, 1.6),
        (-0.2, 8.0, (10.0, -3.0), -0.6, 4.5, 1.6),
        (0.4, 8.0, (2.0, 6.0), 2.0, 4.5, 1.8),
        (0.4, 8.0, (0.5, 7.5), 2.5, 4.5, 1.8),
        (-0.01, 13.5, (30.0, -2.3), -0.19, 4.5, 1.6),
    ];
    for (k, &(delta, v, (x, y), yaw, l, w)) in cases.iter().enumerate() {
        let field = Field::new(Pose2::new(0.0, 0.0, 0.0), delta, &pr);
        let b = OrientedBox::new(Vec2::new(x, y), yaw, l, w);
        let d_la = pr.d_la(v);
        let got = box_risk(&field, &b, d_la, pr.p, cost);
        let want = reference(&field, &b, d_la, pr.p, cost, 300);
        assert!(want > 1.0, "case {k}: reference {want} too small to test");
        assert!(
            (got / want - 1.0).abs() < 0.01,
            "case {k}: quadrature {got} vs reference {want}"
        );
        // Samples chosen for a window of look-aheads around or below d_la are as accurate
        // at d_la.
        for (d_min, d_max) in [(d_la - 8.0, d_la + 8.0), ((d_la - 20.0).max(0.0), d_la)] {
            let mut samples = RiskSamples::new();
            samples.add_box(&field, &b, d_min, d_max, cost);
            let got = samples.risk(d_la, pr.p);
            assert!(
                (got / want - 1.0).abs() < 0.01,
                "case {k}, window [{d_min}, {d_max}]: {got} vs reference {want}"
            );
        }
    }
}

/// Random boxes around fields from straight to very sharp turns (R down to 2 m, as a
/// slow agent's pure-pursuit steering gives on a kinked logged path), cars to buses, many
/// straddling the car or the arc's seam: the adaptive rule stays within 1 % of the fine
/// reference wherever the box's risk is not negligible (above 1e-4 of the risk of the same
/// box centred on the path at the car). (Before the seam split and the tighter bounds, 4 %
/// of such boxes missed by 1-100 %.)
#[test]
fn random_boxes_match_the_reference_on_sharp_and_gentle_turns() {
    use rand::{Rng, SeedableRng};
    let pr = params();
    let cost = pr.vehicle_cost;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (mut tested, mut draws) = (0, 0);
    while tested < 40 {
        draws += 1;
        assert!(
            draws < 1000,
            "only {tested} boxes with a non-negligible risk"
        );
        let delta: f64 = match draws % 4 {
            0 => 0.0,
            1 => rng.random_range(-0.05..0.05),
            2 => rng.random_range(-0.3..0.3),
            _ => rng.random_range(0.5..0.7) * if rng.random_bool(0.5) { 1.0 } else { -1.0 },
        };
        let v = rng.random_range(0.0..15.0);
        let d_la = pr.d_la(v);
        let field = Field::new(Pose2::default(), delta, &pr);
        let (l, w) = if rng.random_bool(0.2) {
            (rng.random_range(8.0..12.0), rng.random_range(2.4..2.8))
        } else {
            (rng.random_range(3.5..5.0), rng.random_range(1.6..2.0))
        };
        let centre = Vec2::new(rng.random_range(-5.0..d_la), rng.random_range(-8.0..8.0));
        let b = OrientedBox::new(centre, rng.random_range(-3.2..3.2), l, w);
        let scale = pr.p * cost * d_la * d_la * l * w;
        if reference(&field, &b, d_la, pr.p, cost, 40) < 0.5e-4 * scale {
            continue;
        }
        let want = reference(&field, &b, d_la, pr.p, cost, 240);
        if want < 1e-4 * scale {
            continue;
        }
        tested += 1;
        let got = box_risk(&field, &b, d_la, pr.p, cost);
        assert!(
            (got / want - 1.0).abs() < 0.01,
            "draw {draws}: delta {delta} v {v} box {b:?}: {got} vs reference {want}"
        );
    }
}

#[test]
fn zero_behind_and_far_aside() {
    assert_eq!(risk_at(10.0, -6.0, 0.0, 0.0), 0.0);
    assert_eq!(risk_at(10.0, 10.0, 10.0, 0.0), 0.0);
    assert_eq!(risk_at(10.0, 80.0, 0.0, 0.0), 0.0);
    // Behind a turning car too (its s wraps to almost a full circle, beyond d_la).
    let pr = params();
    let b = OrientedBox::new(Vec2::new(-6.0, 0.0), 0.0, 4.5, 1.6);
    assert_eq!(perceived_risk(Pose2::default(), 10.0, 0.05, [b], &pr), 0.0);
    assert_eq!(perceived_risk(Pose2::default(), 10.0, -0.05, [b], &pr), 0.0);
}

#[test]
fn monotone_in_speed_and_symmetric() {
    for (d, shift, yaw) in [(10.0, 0.0, 0.0), (8.0, 1.1, 0.4), (25.0, -0.5, 1.2)] {
        let mut last = 0.0;
        for k in 0..60 {
            let v = 0.25 * k as f64;
            let r = risk_at(v, d, shift, yaw);
            assert!(r >= last, "d {d} v {v}: {r} < {last}");
            last = r;
            // Mirror image (y -> -y, yaw -> -yaw) on a straight path: same risk.
            let m = risk_at(v, d, -shift, -yaw);
            assert!((r - m).abs() <= 1e-9 * r.max(1.0), "{r} vs {m}");
        }
        assert!(last > 0.0);
    }
    // A left turn and the mirrored right turn see mirrored worlds identically.
    let pr = params();
    let b = OrientedBox::new(Vec2::new(12.0, 2.0), 0.3, 4.5, 1.6);
    let bm = OrientedBox::new(Vec2::new(12.0, -2.0), -0.3, 4.5, 1.6);
    let l = perceived_risk(Pose2::default(), 9.0, 0.15, [b], &pr);
    let r = perceived_risk(Pose2::default(), 9.0, -0.15, [bm], &pr);
    assert!(l > 100.0 && (l - r).abs() <= 1e-9 * l, "{l} vs {r}");
}

#[test]
fn samples_reproduce_the_direct_risk() {
    let pr = params();
    let field = Field::new(Pose2::new(1.0, -2.0, 0.4), 0.07, &pr);
    let boxes = [
        OrientedBox::new(Vec2::new(12.0, 3.5), 0.5, 4.5, 1.8),
        OrientedBox::new(Vec2::new(20.0, 8.0), 0.45, 4.8, 2.0),
        OrientedBox::new(Vec2::new(-5.0, -4.0), 0.4, 4.5, 1.8),
    ];
    let mut samples = RiskSamples::new();
    let d_max = pr.d_la(15.0);
    for b in &boxes {
        samples.add_box(&field, b, 0.0, d_max, pr.vehicle_cost);
    }
    assert!(!samples.is_empty());
    for v in [0.0, 3.0, 7.5, 15.0] {
        let d = pr.d_la(v);
        let direct: f64 = boxes
            .iter()
            .map(|b| box_risk(&field, b, d, pr.p, pr.vehicle_cost))
            .sum();
        let s = samples.risk(d, pr.p);
        assert!(
            (direct - s).abs() <= 1e-9 * direct.max(1.0),
            "{direct} vs {s}"
        );
    }
}
