//! The resolved search settings of a batch, [`BatchSettings`]: what every shard of it is
//! unrolled with, and how a request's `SearchSettings` resolve to them.
//!
//! Requests leave most fields unset; [`BatchSettings::resolve`] fills them (presets, overrides,
//! defaults) and checks them against this coordinator's limits ([`Config`]), which is why it
//! lives here and not with the wire conversions in `drfsearch_proto::convert` (those it uses for
//! the pieces: DRF overrides, validator thresholds, the window). The result is stored with the
//! batch as the explicit `SearchSettings` message (`From<&BatchSettings>`, every field set), so
//! leases, GetBatch and restarts read exactly what was accepted. The serde derives remain for
//! reading databases written before that (`settings_json`, converted by the migration).

use drfsearch_proto::convert::Violations;
use drfsearch_proto::convert::params::{apply_overrides, window_config};
use drfsearch_proto::v1 as pb;
use drfsearch_sim::drf::DrfParams;
use drfsearch_sim::metrics::MetricsConfig;
use drfsearch_sim::scenario::ScenarioConfig;
use drfsearch_sim::search::{CostWeights, SelectionConfig};
use serde::{Deserialize, Serialize};

use crate::config::Config;

/// Everything a shard of a batch needs besides its scenario and range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchSettings {
    /// M, radius and whether fewer agents are acceptable (`max_agents` = the server's limit).
    pub selection: SelectionConfig,
    /// The behaviour of an agent whose combination bit is set.
    pub aggressive: DrfParams,
    /// The behaviour of an agent whose combination bit is clear.
    pub cautious: DrfParams,
    pub cost_weights: CostWeights,
    pub metrics: MetricsConfig,
    /// Simulated steps per window.
    pub steps: usize,
    /// Logged frames kept before a dataset window.
    pub history: usize,
    /// Logged frames kept after a dataset window.
    pub future: usize,
    /// How many of a scene's most critical combinations keep their per-frame series in the
    /// database (`None`: all).
    #[serde(default)]
    pub keep_series: Option<u32>,
}

/// Default radius for agent selection (m): the domain's default, so a request that leaves it
/// unset searches what the in-process search would.
fn default_radius_m() -> f64 {
    SelectionConfig::default().radius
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
        v.extend_under(&format!("{path}.overrides"), apply_overrides(&mut p, o));
    }
    if let Err(e) = p.validate() {
        v.push(path.to_string(), e.to_string());
    }
    p
}

impl BatchSettings {
    /// Resolves a request's settings against the server's limits, reporting every bad field
    /// (paths from the request: `settings.agents`).
    pub fn resolve(s: Option<&pb::SearchSettings>, cfg: &Config) -> Result<Self, Violations> {
        let mut v = Violations::default();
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
        // The same resolution a client cutting inline windows uses.
        let window = window_config(Some(s));
        if window.steps > cfg.max_steps as usize {
            v.push(
                "settings.steps",
                format!("{} is above the limit of {}", window.steps, cfg.max_steps),
            );
        }
        let palette = s.palette.as_ref();
        let aggressive = behaviour(
            palette.and_then(|p| p.aggressive.as_ref()),
            "aggressive",
            "settings.palette.aggressive",
            &mut v,
        );
        let cautious = behaviour(
            palette.and_then(|p| p.cautious.as_ref()),
            "cautious",
            "settings.palette.cautious",
            &mut v,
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
        let metrics = match s.metrics.as_ref().map(MetricsConfig::try_from) {
            None => MetricsConfig::default(),
            Some(Ok(m)) => m,
            Some(Err(e)) => {
                v.extend_under("settings.metrics", e);
                MetricsConfig::default()
            }
        };
        if s.keep_series == Some(0) {
            v.push(
                "settings.keep_series",
                "must be at least 1 (the critical pick); leave it unset to keep every \
                 combination's per-frame series",
            );
        }
        v.into_result(BatchSettings {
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
            steps: window.steps,
            history: window.history,
            future: window.future,
            keep_series: s.keep_series,
        })
    }

    /// The window cut from each dataset scene (`start_frame` 0: each reference sets its own).
    pub fn window(&self) -> ScenarioConfig {
        drfsearch_sim::source::window_config(self.steps, self.history, self.future)
    }
}

/// The resolved settings as a request would state them explicitly.
impl From<&BatchSettings> for pb::SearchSettings {
    fn from(b: &BatchSettings) -> Self {
        let explicit = |p: &DrfParams| pb::Behaviour {
            preset: "follow_up_default".into(),
            overrides: Some(pb::DrfParams::from(p)),
        };
        pb::SearchSettings {
            agents: b.selection.agents as u32,
            radius_m: b.selection.radius,
            allow_fewer: b.selection.allow_fewer,
            palette: Some(pb::Palette {
                aggressive: Some(explicit(&b.aggressive)),
                cautious: Some(explicit(&b.cautious)),
            }),
            cost_weights: Some(pb::CostWeights::from(&b.cost_weights)),
            steps: b.steps as u32,
            history: Some(b.history as u32),
            future: Some(b.future as u32),
            metrics: Some(pb::MetricsConfig::from(&b.metrics)),
            keep_series: b.keep_series,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_resolve_to_the_paper_palette() {
        let s = BatchSettings::resolve(None, &Config::default()).expect("valid");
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
        let s = BatchSettings::resolve(Some(&req), &Config::default()).expect("valid");
        assert_eq!(s.aggressive.risk_threshold, 20000.0);
        assert_eq!(s.aggressive.t_la, DrfParams::paper_default().t_la);
        let explicit = pb::SearchSettings::from(&s);
        let again = BatchSettings::resolve(Some(&explicit), &Config::default()).expect("valid");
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
            metrics: Some(pb::MetricsConfig {
                speed_margin: Some(0.0),
                ..Default::default()
            }),
            keep_series: Some(0),
            ..Default::default()
        };
        let v = BatchSettings::resolve(Some(&req), &Config::default()).expect_err("rejected");
        let fields: Vec<_> = v.0.iter().map(|f| f.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "settings.agents",
                "settings.radius_m",
                "settings.palette.aggressive.preset",
                "settings.palette.cautious",
                "settings.cost_weights.distance",
                "settings.metrics.speed_margin",
                "settings.keep_series"
            ]
        );
    }
}
