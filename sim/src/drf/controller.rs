//! The velocity-only risk-threshold controller of DRF.md section 3 (the follow-up's
//! "driverController2"), as a pure function of the current speed and the risk samples.
//!
//! One choice goes beyond the reference: speeds below zero are not searched (the window is
//! `[max(v - w, 0), v + w]`), so a stopped car never "finds" a lower risk at a negative speed.

use super::params::DrfParams;
use super::risk::RiskSamples;
use super::speed::speed_for_risk;

/// The case of DRF.md section 3 that decided a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ControlCase {
    /// 1: risk acceptable, at or below the desired speed: approach v_des.
    Keep,
    /// 2a: too risky and even the slowest speed of the window stays too risky: brake by dv_max.
    BrakeHard,
    /// 2b: too risky, but some speed of the window is not: move toward the speed whose risk is
    /// `target_margin * C_t`.
    TrackRisk,
    /// 3: risk acceptable, above the desired speed: slow toward v_des.
    SlowToDesired,
    /// 4: too risky and too fast: brake (saturates at dv_max).
    BrakeOverSpeed,
}

/// What the controller decided for one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// Speed for the next step (m/s, non-negative).
    pub speed: f64,
    pub case: ControlCase,
    /// Risk C at the current speed.
    pub risk: f64,
    /// Field height used (p_keep or p_brake).
    pub p: f64,
}

/// The look-aheads `(d_min, d_max)` the samples for [`next_speed`] must serve at speed `v`:
/// those of the speed window `[max(v - w, 0), v + w]`.
#[inline]
pub fn sample_window(params: &DrfParams, v: f64) -> (f64, f64) {
    let v = v.max(0.0);
    (
        params.safe_distance + (v - params.search_window).max(0.0) * params.t_la,
        params.safe_distance + (v + params.search_window) * params.t_la,
    )
}

/// One step of the controller at speed `v` (m/s) with desired speed `v_des`; `lead_close` says
/// whether a lead vehicle is within `lead_range_factor * safe_distance` on the path. The
/// samples must have been gathered for [`sample_window`]`(params, v)`.
pub fn next_speed(
    samples: &mut RiskSamples,
    v: f64,
    v_des: f64,
    lead_close: bool,
    params: &DrfParams,
    dt: f64,
) -> Decision {
    let v = if v.is_finite() { v.max(0.0) } else { 0.0 };
    let p = if lead_close {
        params.p_brake
    } else {
        params.p_keep
    };
    let field = params.field(p);
    let dv_max = params.max_accel * dt;
    let ct = params.risk_threshold;
    let risk = samples.risk(field.d_la(v), p);
    let keep = |v: f64| v + (params.k_v * (v_des - v)).clamp(-dv_max, dv_max);
    let (speed, case) = if risk <= ct {
        let case = if v <= v_des {
            ControlCase::Keep
        } else {
            ControlCase::SlowToDesired
        };
        (keep(v), case)
    } else if v <= v_des {
        let v_lo = (v - params.search_window).max(0.0);
        if samples.risk(field.d_la(v_lo), p) >= ct {
            (v - dv_max, ControlCase::BrakeHard)
        } else {
            let target = params.target_margin * ct;
            let v_hi = v + params.search_window;
            let v_star = speed_for_risk(samples, target, &field, v_lo, v_hi);
            (
                v + (v_star - v).clamp(-dv_max, dv_max),
                ControlCase::TrackRisk,
            )
        }
    } else {
        // The reference's min(dv_max, window - k_v (v - v_des)): dv_max unless v exceeds v_des
        // by more than window / k_v (80 m/s with the defaults).
        let dv = dv_max
            .min(params.search_window - params.k_v * (v - v_des))
            .max(0.0);
        (v - dv, ControlCase::BrakeOverSpeed)
    };
    Decision {
        speed: speed.max(0.0),
        case,
        risk,
        p,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drf::field::Field;
    use crate::geometry::{OrientedBox, Pose2, Vec2};

    /// Samples of one car `d` metres ahead on a straight path.
    fn car_ahead(params: &DrfParams, d: f64, v: f64) -> RiskSamples {
        let field = Field::new(Pose2::default(), 0.0, &params.field(1.0));
        let mut s = RiskSamples::new();
        let b = OrientedBox::new(Vec2::new(d, 0.0), 0.0, 4.5, 1.8);
        let (d_min, d_max) = sample_window(params, v);
        s.add_box(&field, &b, d_min, d_max, params.vehicle_cost);
        s
    }

    #[test]
    fn free_road_approaches_the_desired_speed() {
        let params = DrfParams::follow_up_default();
        let mut empty = RiskSamples::new();
        let d = next_speed(&mut empty, 5.0, 13.5, false, &params, 0.1);
        assert_eq!(d.case, ControlCase::Keep);
        // k_v (13.5 - 5) = 0.2125 < dv_max = 0.4
        assert!((d.speed - 5.2125).abs() < 1e-12);
        let d = next_speed(&mut empty, 0.0, 13.5, false, &params, 0.1);
        assert!((d.speed - 0.3375).abs() < 1e-12);
        let d = next_speed(&mut empty, 15.0, 13.5, false, &params, 0.1);
        assert_eq!(d.case, ControlCase::SlowToDesired);
        assert!((d.speed - (15.0 - 0.025 * 1.5)).abs() < 1e-12);
    }

    #[test]
    fn too_much_risk_brakes_or_tracks_the_margin() {
        let params = DrfParams::follow_up_default();
        // A car 8 m ahead in the braking regime: hopeless within the window, brake by dv_max.
        let mut s = car_ahead(&params, 8.0, 10.0);
        let d = next_speed(&mut s, 10.0, 13.5, true, &params, 0.1);
        assert_eq!(d.case, ControlCase::BrakeHard);
        assert!((d.speed - 9.6).abs() < 1e-12 && d.risk > params.risk_threshold);
        // Never below zero.
        let mut s = car_ahead(&params, 6.0, 0.2);
        assert_eq!(next_speed(&mut s, 0.2, 13.5, true, &params, 0.1).speed, 0.0);
        // Keep regime, car 40 m ahead at 10 m/s: too risky (d_la 62 m), but not at 8 m/s
        // (d_la 52 m), so the step moves toward the margin speed by at most dv_max.
        let mut s = car_ahead(&params, 40.0, 10.0);
        let d = next_speed(&mut s, 10.0, 13.5, false, &params, 0.1);
        assert!(d.risk > params.risk_threshold, "risk {}", d.risk);
        assert_eq!(d.case, ControlCase::TrackRisk);
        let v_star = speed_for_risk(&mut s, 1.1 * 9000.0, &params.field(0.002), 8.0, 12.0);
        assert!(v_star < 10.0);
        assert!((d.speed - (10.0 - (10.0 - v_star).min(0.4))).abs() < 1e-12);
        // Too fast and too risky: brake by dv_max.
        let d = next_speed(&mut s, 14.0, 13.5, false, &params, 0.1);
        assert_eq!(d.case, ControlCase::BrakeOverSpeed);
        assert!((d.speed - 13.6).abs() < 1e-12);
    }
}
