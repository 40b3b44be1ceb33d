//! `SearchSettings` (wire, mostly optional) -> [`BatchSettings`] (resolved), and back.

use drfsearch_proto::v1 as pb;
use drfsearch_sim::drf::{DesiredSpeed, DrfParams};
use drfsearch_sim::metrics::MetricsConfig;
use drfsearch_sim::scenario::ScenarioConfig;
use drfsearch_sim::search::{CostWeights, SelectionConfig};

use super::Violations;
use crate::config::Config;
use crate::settings::BatchSettings;

/// Default radius for agent selection (m): the domain's default, so a request that leaves it
/// unset searches what the in-process search would.
fn default_radius_m() -> f64 {
    drfsearch_sim::search::SelectionConfig::default().radius
}

/// Resolves one behaviour: the preset (or the slot's default) with the overrides on top.
fn behaviour(
    b: Option<&pb::Behaviour>,
    default: &str,
    path: &str,
    v: &mut Violations,
) -> DrfParams {
    let name = b
        .map(|b| b.preset.as_str())
        .filter(|n| !n.trim().is_empty())
        .unwrap_or(default);
    let mut p = match DrfParams::preset(name) {
        Ok(p) => p,
        Err(e) => {
            v.push(format!("{path}.preset"), e.to_string());
            return DrfParams::default();
        }
    };
    if let Some(o) = b.and_then(|b| b.overrides.as_ref()) {
        apply_overrides(&mut p, o, &format!("{path}.overrides"), v);
    }
    if let Err(e) = p.validate() {
        v.push(path.to_string(), e.to_string());
    }
    p
}

fn apply_overrides(p: &mut DrfParams, o: &pb::DrfParams, path: &str, v: &mut Violations) {
    macro_rules! set {
        ($($f:ident),*) => {$(
            if let Some(x) = o.$f {
                if v.finite(|| format!("{path}.{}", stringify!($f)), x) {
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
            None => v.push(
                format!("{path}.desired_speed"),
                "set `fixed` or `nearest_to_logged_max`",
            ),
        }
    }
}

/// Every field set: what a lease carries.
pub fn params_to_pb(p: &DrfParams) -> pb::DrfParams {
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

/// Decodes fully resolved DRF parameters (as a lease carries them) on top of the follow-up's
/// defaults; workers use this.
pub fn params_from_pb(o: &pb::DrfParams, path: &str, v: &mut Violations) -> DrfParams {
    let mut p = DrfParams::follow_up_default();
    apply_overrides(&mut p, o, path, v);
    p
}

pub fn weights_to_pb(w: &CostWeights) -> pb::CostWeights {
    pb::CostWeights {
        distance: Some(w.distance),
        accidents: Some(w.accidents),
    }
}

pub fn metrics_config_to_pb(m: &MetricsConfig) -> pb::MetricsConfig {
    pb::MetricsConfig {
        max_displacement: Some(m.max_displacement),
        max_distance_to_reference: Some(m.max_distance_to_reference),
        reference_fraction: Some(m.reference_fraction),
        speed_margin: Some(m.speed_margin),
        speed_violation_s: Some(m.speed_violation_s),
    }
}

/// Decodes validator thresholds, defaults for unset fields.
pub fn metrics_config_from_pb(
    m: Option<&pb::MetricsConfig>,
    path: &str,
    v: &mut Violations,
) -> MetricsConfig {
    let mut out = MetricsConfig::default();
    let Some(m) = m else { return out };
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
                v.push(
                    format!("{path}.{name}"),
                    format!("must be finite and positive, got {x}"),
                );
            }
        }
    }
    if let Some(x) = m.reference_fraction {
        if x.is_finite() && x > 0.0 && x <= 1.0 {
            out.reference_fraction = x;
        } else {
            v.push(
                format!("{path}.reference_fraction"),
                format!("must be in (0, 1], got {x}"),
            );
        }
    }
    out
}

/// Resolves a request's settings against the server's limits, reporting every bad field.
pub fn settings_from_pb(
    s: Option<&pb::SearchSettings>,
    cfg: &Config,
    v: &mut Violations,
) -> BatchSettings {
    let d = pb::SearchSettings::default();
    let s = s.unwrap_or(&d);
    let agents = if s.agents == 0 {
        cfg.default_agents
    } else {
        s.agents
    };
    if agents > cfg.max_agents {
        v.push(
            "settings.agents",
            format!(
                "{agents} is above the limit of {} (2^{agents} combinations per scene)",
                cfg.max_agents
            ),
        );
    }
    let radius = if s.radius_m == 0.0 {
        default_radius_m()
    } else {
        s.radius_m
    };
    if !(radius.is_finite() && radius > 0.0) {
        v.push(
            "settings.radius_m",
            format!("must be finite and positive, got {radius}"),
        );
    }
    let defaults = ScenarioConfig::default();
    let steps = if s.steps == 0 {
        defaults.steps as u32
    } else {
        s.steps
    };
    if steps > cfg.max_steps {
        v.push(
            "settings.steps",
            format!("{steps} is above the limit of {}", cfg.max_steps),
        );
    }
    let palette = s.palette.as_ref();
    let aggressive = behaviour(
        palette.and_then(|p| p.aggressive.as_ref()),
        "aggressive",
        "settings.palette.aggressive",
        v,
    );
    let cautious = behaviour(
        palette.and_then(|p| p.cautious.as_ref()),
        "cautious",
        "settings.palette.cautious",
        v,
    );
    let mut cost_weights = CostWeights::default();
    if let Some(w) = &s.cost_weights {
        if let Some(x) = w.distance
            && v.finite(|| "settings.cost_weights.distance".into(), x)
        {
            cost_weights.distance = x;
        }
        if let Some(x) = w.accidents
            && v.finite(|| "settings.cost_weights.accidents".into(), x)
        {
            cost_weights.accidents = x;
        }
    }
    let metrics = metrics_config_from_pb(s.metrics.as_ref(), "settings.metrics", v);
    BatchSettings {
        selection: SelectionConfig {
            agents: agents as usize,
            radius,
            max_agents: cfg.max_agents as usize,
            allow_fewer: s.allow_fewer,
            ..SelectionConfig::default()
        },
        aggressive,
        cautious,
        cost_weights,
        metrics,
        steps: steps as usize,
        history: s.history.map_or(defaults.history, |h| h as usize),
        future: s.future.map_or(defaults.future, |f| f as usize),
    }
}

/// The resolved settings as a request would state them explicitly.
pub fn settings_to_pb(b: &BatchSettings) -> pb::SearchSettings {
    let explicit = |p: &DrfParams| pb::Behaviour {
        preset: "follow_up_default".into(),
        overrides: Some(params_to_pb(p)),
    };
    pb::SearchSettings {
        agents: b.selection.agents as u32,
        radius_m: b.selection.radius,
        allow_fewer: b.selection.allow_fewer,
        palette: Some(pb::Palette {
            aggressive: Some(explicit(&b.aggressive)),
            cautious: Some(explicit(&b.cautious)),
        }),
        cost_weights: Some(weights_to_pb(&b.cost_weights)),
        steps: b.steps as u32,
        history: Some(b.history as u32),
        future: Some(b.future as u32),
        metrics: Some(metrics_config_to_pb(&b.metrics)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_resolve_to_the_paper_palette() {
        let mut v = Violations::default();
        let s = settings_from_pb(None, &Config::default(), &mut v);
        assert!(v.is_empty(), "{v:?}");
        assert_eq!(s.aggressive, DrfParams::aggressive());
        assert_eq!(s.cautious, DrfParams::cautious());
        assert_eq!(s.selection.agents, 6);
        assert_eq!((s.steps, s.history, s.future), (40, 3, 10));
        assert_eq!(s.cost_weights, CostWeights::default());
    }

    #[test]
    fn overrides_apply_and_round_trip() {
        let req = pb::SearchSettings {
            agents: 3,
            palette: Some(pb::Palette {
                aggressive: Some(pb::Behaviour {
                    preset: "paper-default".into(),
                    overrides: Some(pb::DrfParams {
                        risk_threshold: Some(20000.0),
                        ..Default::default()
                    }),
                }),
                cautious: None,
            }),
            ..Default::default()
        };
        let mut v = Violations::default();
        let s = settings_from_pb(Some(&req), &Config::default(), &mut v);
        assert!(v.is_empty(), "{v:?}");
        assert_eq!(s.aggressive.risk_threshold, 20000.0);
        assert_eq!(s.aggressive.t_la, DrfParams::paper_default().t_la);
        let again = settings_from_pb(Some(&settings_to_pb(&s)), &Config::default(), &mut v);
        assert!(v.is_empty(), "{v:?}");
        assert_eq!(again, s);
    }

    #[test]
    fn bad_settings_name_their_fields() {
        let req = pb::SearchSettings {
            agents: 13,
            radius_m: f64::NAN,
            palette: Some(pb::Palette {
                aggressive: Some(pb::Behaviour {
                    preset: "reckless".into(),
                    overrides: None,
                }),
                cautious: Some(pb::Behaviour {
                    preset: String::new(),
                    overrides: Some(pb::DrfParams {
                        c: Some(-1.0),
                        ..Default::default()
                    }),
                }),
            }),
            cost_weights: Some(pb::CostWeights {
                distance: Some(f64::INFINITY),
                accidents: None,
            }),
            ..Default::default()
        };
        let mut v = Violations::default();
        settings_from_pb(Some(&req), &Config::default(), &mut v);
        let fields: Vec<_> = v.0.iter().map(|f| f.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "settings.agents",
                "settings.radius_m",
                "settings.palette.aggressive.preset",
                "settings.palette.cautious",
                "settings.cost_weights.distance"
            ]
        );
    }
}
