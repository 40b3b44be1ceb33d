//! DRF parameters, cost weights and validator thresholds <-> their `drfsearch.v1` messages, and
//! the scenario window a request's `SearchSettings` ask for.
//!
//! On the wire every field of these messages is optional: a request sets the few it overrides,
//! a lease sets them all. [`apply_overrides`] lays a message's set fields over domain values;
//! decoding (`TryFrom`) lays them over the domain's defaults. Resolving a whole
//! `SearchSettings` (presets, M, the server's limits) is the coordinator's business, with one
//! exception: [`window_config`], which a client cutting inline windows must resolve exactly as
//! the coordinator does.

use drfsearch_sim::drf::{BinaryPalette, DesiredSpeed, DrfParams};
use drfsearch_sim::metrics::MetricsConfig;
use drfsearch_sim::scenario::ScenarioConfig;
use drfsearch_sim::search::CostWeights;

use super::Violations;
use crate::v1 as pb;

/// Lays the set fields of `o` over `p`. A non-finite value is left out and reported (paths
/// relative to `o`: `risk_threshold`); the other fields are applied regardless, so a caller
/// can still validate the result and report that too.
pub fn apply_overrides(p: &mut DrfParams, o: &pb::DrfParams) -> Violations {
    let mut v = Violations::default();
    macro_rules! set {
        ($($f:ident),*) => {$(
            if let Some(x) = o.$f {
                if v.finite(|| stringify!($f).to_string(), x) {
                    p.$f = x;
                }
            }
        )*};
    }
    set!(
        p_keep,
        p_brake,
        t_la,
        c,
        m,
        k_inner,
        k_outer,
        safe_distance,
        risk_threshold,
        wheelbase,
        vehicle_cost,
        k_v,
        max_accel,
        search_window,
        target_margin,
        lead_range_factor,
        steering_lookahead
    );
    if let Some(d) = &o.desired_speed {
        match &d.mode {
            Some(pb::desired_speed::Mode::Fixed(s)) => {
                p.desired_speed = DesiredSpeed::Fixed { speed: *s };
            }
            Some(pb::desired_speed::Mode::NearestToLoggedMax(c)) => {
                p.desired_speed = DesiredSpeed::NearestToLoggedMax {
                    choices: c.choices.clone(),
                };
            }
            None => v.push("desired_speed", "set `fixed` or `nearest_to_logged_max`"),
        }
    }
    v
}

/// Every field set: what a lease carries.
impl From<&DrfParams> for pb::DrfParams {
    fn from(p: &DrfParams) -> Self {
        pb::DrfParams {
            p_keep: Some(p.p_keep),
            p_brake: Some(p.p_brake),
            t_la: Some(p.t_la),
            c: Some(p.c),
            m: Some(p.m),
            k_inner: Some(p.k_inner),
            k_outer: Some(p.k_outer),
            safe_distance: Some(p.safe_distance),
            risk_threshold: Some(p.risk_threshold),
            wheelbase: Some(p.wheelbase),
            vehicle_cost: Some(p.vehicle_cost),
            desired_speed: Some(pb::DesiredSpeed {
                mode: Some(match &p.desired_speed {
                    DesiredSpeed::Fixed { speed } => pb::desired_speed::Mode::Fixed(*speed),
                    DesiredSpeed::NearestToLoggedMax { choices } => {
                        pb::desired_speed::Mode::NearestToLoggedMax(pb::DesiredSpeedChoices {
                            choices: choices.clone(),
                        })
                    }
                }),
            }),
            k_v: Some(p.k_v),
            max_accel: Some(p.max_accel),
            search_window: Some(p.search_window),
            target_margin: Some(p.target_margin),
            lead_range_factor: Some(p.lead_range_factor),
            steering_lookahead: Some(p.steering_lookahead),
        }
    }
}

/// Decodes DRF parameters as a lease carries them (every field set) over the follow-up's
/// defaults ([`DrfParams::follow_up_default`]); workers use this. Unlike a request's
/// behaviour, no preset is named and the result is not validated here.
impl TryFrom<&pb::DrfParams> for DrfParams {
    type Error = Violations;

    fn try_from(o: &pb::DrfParams) -> Result<Self, Violations> {
        let mut p = DrfParams::follow_up_default();
        apply_overrides(&mut p, o).into_result(())?;
        Ok(p)
    }
}

/// The binary palette a lease or a training job carries as two behaviours, `cautious` for a
/// clear combination bit and `aggressive` for a set one, each decoded as [`DrfParams`] are
/// (paths `cautious.*` and `aggressive.*`; a missing one is a violation: leases and jobs state
/// both). Workers and trainers read their palette through this one function.
pub fn binary_palette(
    cautious: Option<&pb::DrfParams>,
    aggressive: Option<&pb::DrfParams>,
) -> Result<BinaryPalette, Violations> {
    let mut v = Violations::default();
    let mut side = |wire: Option<&pb::DrfParams>, field: &str| match wire {
        None => {
            v.push(field, "required");
            DrfParams::default()
        }
        Some(w) => DrfParams::try_from(w).unwrap_or_else(|e| {
            v.extend_under(field, e);
            DrfParams::default()
        }),
    };
    let clear = side(cautious, "cautious");
    let set = side(aggressive, "aggressive");
    v.into_result(BinaryPalette { clear, set })
}

impl From<&CostWeights> for pb::CostWeights {
    fn from(w: &CostWeights) -> Self {
        pb::CostWeights {
            distance: Some(w.distance),
            accidents: Some(w.accidents),
        }
    }
}

impl From<&MetricsConfig> for pb::MetricsConfig {
    fn from(m: &MetricsConfig) -> Self {
        pb::MetricsConfig {
            max_displacement: Some(m.max_displacement),
            max_distance_to_reference: Some(m.max_distance_to_reference),
            reference_fraction: Some(m.reference_fraction),
            speed_margin: Some(m.speed_margin),
            speed_violation_s: Some(m.speed_violation_s),
        }
    }
}

/// Decodes validator thresholds, the domain's defaults for unset fields.
impl TryFrom<&pb::MetricsConfig> for MetricsConfig {
    type Error = Violations;

    fn try_from(m: &pb::MetricsConfig) -> Result<Self, Violations> {
        let mut v = Violations::default();
        let mut out = MetricsConfig::default();
        for (name, val, slot) in [
            (
                "max_displacement",
                m.max_displacement,
                &mut out.max_displacement,
            ),
            (
                "max_distance_to_reference",
                m.max_distance_to_reference,
                &mut out.max_distance_to_reference,
            ),
            ("speed_margin", m.speed_margin, &mut out.speed_margin),
            (
                "speed_violation_s",
                m.speed_violation_s,
                &mut out.speed_violation_s,
            ),
        ] {
            if let Some(x) = val {
                if x.is_finite() && x > 0.0 {
                    *slot = x;
                } else {
                    v.push(name, format!("must be finite and positive, got {x}"));
                }
            }
        }
        if let Some(x) = m.reference_fraction {
            if x.is_finite() && x > 0.0 && x <= 1.0 {
                out.reference_fraction = x;
            } else {
                v.push("reference_fraction", format!("must be in (0, 1], got {x}"));
            }
        }
        v.into_result(out)
    }
}

/// The window (steps, history, future; `start_frame` 0) that `settings` ask for, unset fields
/// taking the domain's defaults ([`ScenarioConfig::default`]). The coordinator resolves a
/// request's window with this too, so a client cutting inline windows cuts the same ones; the
/// coordinator's own limits (`max_steps`) are checked by the coordinator.
pub fn window_config(settings: Option<&pb::SearchSettings>) -> ScenarioConfig {
    let d = ScenarioConfig::default();
    let Some(s) = settings else {
        return drfsearch_sim::source::window_config(d.steps, d.history, d.future);
    };
    drfsearch_sim::source::window_config(
        if s.steps == 0 {
            d.steps
        } else {
            s.steps as usize
        },
        s.history.map_or(d.history, |h| h as usize),
        s.future.map_or(d.future, |f| f as usize),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_palette_decodes_each_side_and_names_the_missing_or_bad_one() {
        let (c, a) = (
            pb::DrfParams::from(&DrfParams::cautious()),
            pb::DrfParams::from(&DrfParams::aggressive()),
        );
        let p = binary_palette(Some(&c), Some(&a)).expect("both sides");
        assert_eq!(
            (p.clear, p.set),
            (DrfParams::cautious(), DrfParams::aggressive())
        );
        let bad = pb::DrfParams {
            risk_threshold: Some(f64::NAN),
            ..a.clone()
        };
        let e = binary_palette(None, Some(&bad)).expect_err("one missing, one bad");
        let fields: Vec<&str> = e.0.iter().map(|f| f.field.as_str()).collect();
        assert_eq!(fields, ["cautious", "aggressive.risk_threshold"], "{e}");
    }

    #[test]
    fn params_round_trip_through_a_lease() {
        for p in [DrfParams::aggressive(), DrfParams::cautious()] {
            let wire = pb::DrfParams::from(&p);
            assert_eq!(DrfParams::try_from(&wire).expect("decodes"), p);
        }
        let w = CostWeights::default();
        assert_eq!(pb::CostWeights::from(&w).distance, Some(w.distance));
        let m = MetricsConfig::default();
        assert_eq!(
            MetricsConfig::try_from(&pb::MetricsConfig::from(&m)).expect("decodes"),
            m
        );
    }

    #[test]
    fn bad_overrides_name_their_fields() {
        let o = pb::DrfParams {
            c: Some(f64::NAN),
            desired_speed: Some(pb::DesiredSpeed { mode: None }),
            ..Default::default()
        };
        let v = DrfParams::try_from(&o)
            .expect_err("rejected")
            .under("cautious");
        let fields: Vec<_> = v.0.iter().map(|f| f.field.as_str()).collect();
        assert_eq!(fields, ["cautious.c", "cautious.desired_speed"]);
        let m = pb::MetricsConfig {
            reference_fraction: Some(1.5),
            speed_margin: Some(-1.0),
            ..Default::default()
        };
        let v = MetricsConfig::try_from(&m).expect_err("rejected");
        let fields: Vec<_> = v.0.iter().map(|f| f.field.as_str()).collect();
        assert_eq!(fields, ["speed_margin", "reference_fraction"]);
    }

    #[test]
    fn windows_default_like_the_domain() {
        assert_eq!(window_config(None), ScenarioConfig::default());
        let s = pb::SearchSettings {
            steps: 20,
            history: Some(0),
            ..Default::default()
        };
        let w = window_config(Some(&s));
        assert_eq!(
            (w.start_frame, w.steps, w.history, w.future),
            (0, 20, 0, 10)
        );
    }
}
