//! DRF parameters: the controller's [`DrfParams`], the field-only [`FieldParams`], the named
//! presets of DRF.md section 4 and 5, and their validation.
//!
//! Presets are values, not constants buried in the controller, so that palettes (see
//! [`super::palette`]) can name, override and extend them. Every number here comes from DRF.md.

use serde::{Deserialize, Serialize};

/// Why a preset name or a parameter value was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParamsError {
    #[error("unknown DRF behaviour `{name}`: expected one of {known}")]
    UnknownPreset { name: String, known: String },
    #[error("DRF parameter `{field}` must be finite, got {value}")]
    NonFinite { field: &'static str, value: f64 },
    #[error("DRF parameter `{field}` must be {rule}, got {value}")]
    OutOfRange {
        field: &'static str,
        value: f64,
        rule: &'static str,
    },
    #[error("DRF parameter `desired_speed.choices` must not be empty")]
    NoDesiredSpeeds,
}

/// How an agent's desired speed v_des is chosen (DRF.md section 3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case", deny_unknown_fields)]
pub enum DesiredSpeed {
    /// Always this speed (m/s).
    Fixed { speed: f64 },
    /// The choice nearest to the agent's maximum logged speed (ties: the earlier choice).
    NearestToLoggedMax { choices: Vec<f64> },
}

impl Default for DesiredSpeed {
    /// 30 / 25 / 19.5 mph, nearest to the logged maximum (the follow-up's rule).
    fn default() -> Self {
        DesiredSpeed::NearestToLoggedMax {
            choices: vec![13.5, 11.1, 8.7],
        }
    }
}

impl DesiredSpeed {
    /// v_des for an agent whose logged maximum speed is `logged_max` (m/s).
    pub fn resolve(&self, logged_max: f64) -> f64 {
        match self {
            DesiredSpeed::Fixed { speed } => *speed,
            DesiredSpeed::NearestToLoggedMax { choices } => {
                let mut best = choices.first().copied().unwrap_or(0.0);
                for &c in choices.iter().skip(1) {
                    if (c - logged_max).abs() < (best - logged_max).abs() {
                        best = c;
                    }
                }
                best
            }
        }
    }
}

/// Parameters of one DRF traffic agent: the field's shape, the two heights, the risk threshold
/// and the speed controller's gains. Missing fields in a palette file take the follow-up's
/// defaults ([`DrfParams::follow_up_default`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DrfParams {
    /// Field height p when no lead vehicle is within `lead_range_factor * safe_distance`.
    pub p_keep: f64,
    /// Field height p when a lead vehicle is that close.
    pub p_brake: f64,
    /// Look-ahead time t_la (s).
    pub t_la: f64,
    /// Field width at the car, c (m).
    pub c: f64,
    /// Widening of the field with arc length, m (m/m).
    pub m: f64,
    /// Extra widening per radian of |steering| inside the turn (1/rad).
    pub k_inner: f64,
    /// Extra widening per radian of |steering| outside the turn (1/rad).
    pub k_outer: f64,
    /// SD (m): the look-ahead distance at standstill, d_la = SD + v t_la.
    pub safe_distance: f64,
    /// Risk threshold C_t.
    pub risk_threshold: f64,
    /// Wheelbase L (m) turning steering into a radius and path curvature into steering.
    pub wheelbase: f64,
    /// Cost per square metre of another vehicle's footprint.
    pub vehicle_cost: f64,
    pub desired_speed: DesiredSpeed,
    /// Proportional gain k_v of the speed-keeping cases (per step).
    pub k_v: f64,
    /// Largest speed change per second (m/s^2): dv_max = max_accel * dt.
    pub max_accel: f64,
    /// Half-width of the speed window searched for a target risk (m/s).
    pub search_window: f64,
    /// Speeds are set toward the risk `target_margin * risk_threshold` (1.1: the 10 % margin).
    pub target_margin: f64,
    /// A lead vehicle within `lead_range_factor * safe_distance` selects `p_brake`.
    pub lead_range_factor: f64,
    /// Distance ahead along the logged path (m) of the point the steering angle aims at.
    pub steering_lookahead: f64,
}

impl Default for DrfParams {
    fn default() -> Self {
        Self::follow_up_default()
    }
}

/// The names [`DrfParams::preset`] knows, in a stable order.
pub const PRESET_NAMES: [&str; 4] = [
    "aggressive",
    "cautious",
    "follow_up_default",
    "paper_default",
];

impl DrfParams {
    /// The follow-up's traffic agents (DRF.md section 4).
    pub fn follow_up_default() -> Self {
        Self {
            p_keep: 0.002,
            p_brake: 0.6,
            t_la: 5.0,
            c: 0.4,
            m: 1e-4,
            k_inner: 0.2,
            k_outer: 1.14,
            safe_distance: 12.0,
            risk_threshold: 9000.0,
            wheelbase: 1.6,
            vehicle_cost: 2500.0,
            desired_speed: DesiredSpeed::default(),
            k_v: 0.025,
            max_accel: 4.0,
            search_window: 2.0,
            target_margin: 1.1,
            lead_range_factor: 1.5,
            steering_lookahead: 10.0,
        }
    }

    /// Tolerates risk and keeps short gaps (the grid's risky extreme).
    pub fn aggressive() -> Self {
        Self {
            p_keep: 0.001,
            p_brake: 0.2,
            safe_distance: 5.0,
            risk_threshold: 15000.0,
            ..Self::follow_up_default()
        }
    }

    /// Keeps long gaps and low risk (the grid's careful extreme).
    pub fn cautious() -> Self {
        Self {
            p_keep: 0.004,
            p_brake: 0.8,
            safe_distance: 15.0,
            risk_threshold: 6000.0,
            ..Self::follow_up_default()
        }
    }

    /// The 2020 paper's default column: one height p for both regimes and SD = 0 (the paper's
    /// form of d_la). The paper gives no threshold in these units, so C_t stays the follow-up's.
    pub fn paper_default() -> Self {
        Self {
            p_keep: 0.0064,
            p_brake: 0.0064,
            t_la: 3.5,
            c: 0.5,
            m: 0.001,
            k_inner: 0.0,
            k_outer: 1.3823,
            safe_distance: 0.0,
            wheelbase: 1.9887,
            ..Self::follow_up_default()
        }
    }

    /// A preset by name; `-`, spaces and case are ignored ("Follow-up default" works).
    pub fn preset(name: &str) -> Result<Self, ParamsError> {
        match normalise_name(name).as_str() {
            "aggressive" => Ok(Self::aggressive()),
            "cautious" => Ok(Self::cautious()),
            "follow_up_default" => Ok(Self::follow_up_default()),
            "paper_default" => Ok(Self::paper_default()),
            _ => Err(ParamsError::UnknownPreset {
                name: name.to_string(),
                known: PRESET_NAMES.join(", "),
            }),
        }
    }

    /// The field with height `p` and this agent's shape.
    pub fn field(&self, p: f64) -> FieldParams {
        FieldParams {
            p,
            t_la: self.t_la,
            c: self.c,
            m: self.m,
            k_inner: self.k_inner,
            k_outer: self.k_outer,
            safe_distance: self.safe_distance,
            wheelbase: self.wheelbase,
            vehicle_cost: self.vehicle_cost,
        }
    }

    /// Checks every field, naming the first bad one.
    pub fn validate(&self) -> Result<(), ParamsError> {
        self.field(self.p_keep).validate()?;
        non_negative("p_brake", self.p_brake)?;
        non_negative("risk_threshold", self.risk_threshold)?;
        non_negative("k_v", self.k_v)?;
        positive("max_accel", self.max_accel)?;
        positive("search_window", self.search_window)?;
        positive("target_margin", self.target_margin)?;
        non_negative("lead_range_factor", self.lead_range_factor)?;
        positive("steering_lookahead", self.steering_lookahead)?;
        match &self.desired_speed {
            DesiredSpeed::Fixed { speed } => non_negative("desired_speed.speed", *speed)?,
            DesiredSpeed::NearestToLoggedMax { choices } => {
                if choices.is_empty() {
                    return Err(ParamsError::NoDesiredSpeeds);
                }
                for &c in choices {
                    non_negative("desired_speed.choices", c)?;
                }
            }
        }
        Ok(())
    }
}

/// The field alone (one height p): what [`super::field::Field`] and the risk integrals need.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FieldParams {
    pub p: f64,
    pub t_la: f64,
    pub c: f64,
    pub m: f64,
    pub k_inner: f64,
    pub k_outer: f64,
    pub safe_distance: f64,
    pub wheelbase: f64,
    pub vehicle_cost: f64,
}

impl Default for FieldParams {
    fn default() -> Self {
        Self::ego_default()
    }
}

impl FieldParams {
    /// The ego's field for the aggressive-driving metric (DRF.md section 5).
    pub fn ego_default() -> Self {
        DrfParams::follow_up_default().field(0.002)
    }

    /// Look-ahead distance d_la = SD + v t_la (m).
    #[inline]
    pub fn d_la(&self, speed: f64) -> f64 {
        self.safe_distance + speed * self.t_la
    }

    /// Checks every field, naming the first bad one.
    pub fn validate(&self) -> Result<(), ParamsError> {
        non_negative("p", self.p)?;
        non_negative("t_la", self.t_la)?;
        positive("c", self.c)?;
        non_negative("m", self.m)?;
        non_negative("k_inner", self.k_inner)?;
        non_negative("k_outer", self.k_outer)?;
        non_negative("safe_distance", self.safe_distance)?;
        positive("wheelbase", self.wheelbase)?;
        non_negative("vehicle_cost", self.vehicle_cost)?;
        Ok(())
    }
}

/// Lower case with `-` and spaces as `_`.
pub(crate) fn normalise_name(name: &str) -> String {
    name.trim()
        .chars()
        .map(|c| match c {
            '-' | ' ' => '_',
            c => c.to_ascii_lowercase(),
        })
        .collect()
}

fn finite(field: &'static str, value: f64) -> Result<(), ParamsError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(ParamsError::NonFinite { field, value })
    }
}

fn non_negative(field: &'static str, value: f64) -> Result<(), ParamsError> {
    finite(field, value)?;
    if value >= 0.0 {
        Ok(())
    } else {
        Err(ParamsError::OutOfRange {
            field,
            value,
            rule: "non-negative",
        })
    }
}

fn positive(field: &'static str, value: f64) -> Result<(), ParamsError> {
    finite(field, value)?;
    if value > 0.0 {
        Ok(())
    } else {
        Err(ParamsError::OutOfRange {
            field,
            value,
            rule: "positive",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_carry_the_documented_values() {
        let a = DrfParams::preset("aggressive").expect("preset");
        assert_eq!(
            (a.p_keep, a.p_brake, a.safe_distance, a.risk_threshold),
            (0.001, 0.2, 5.0, 15000.0)
        );
        let c = DrfParams::preset("Cautious").expect("preset");
        assert_eq!(
            (c.p_keep, c.p_brake, c.safe_distance, c.risk_threshold),
            (0.004, 0.8, 15.0, 6000.0)
        );
        let f = DrfParams::preset("follow-up default").expect("preset");
        assert_eq!(
            (f.p_keep, f.p_brake, f.k_outer, f.wheelbase),
            (0.002, 0.6, 1.14, 1.6)
        );
        let p = DrfParams::preset("paper_default").expect("preset");
        assert_eq!(
            (p.p_keep, p.t_la, p.k_outer, p.wheelbase),
            (0.0064, 3.5, 1.3823, 1.9887)
        );
        for name in PRESET_NAMES {
            DrfParams::preset(name)
                .expect("known")
                .validate()
                .expect("valid");
        }
        let e = FieldParams::ego_default();
        assert_eq!(
            (e.p, e.t_la, e.safe_distance, e.k_inner),
            (0.002, 5.0, 12.0, 0.2)
        );
    }

    #[test]
    fn unknown_preset_lists_the_known_ones() {
        let err = DrfParams::preset("reckless").expect_err("unknown");
        let msg = err.to_string();
        assert!(
            msg.contains("reckless") && msg.contains("cautious"),
            "{msg}"
        );
    }

    #[test]
    fn validation_names_the_field() {
        let bad = DrfParams {
            c: 0.0,
            ..DrfParams::default()
        };
        assert_eq!(
            bad.validate(),
            Err(ParamsError::OutOfRange {
                field: "c",
                value: 0.0,
                rule: "positive"
            })
        );
        let bad = DrfParams {
            p_brake: f64::NAN,
            ..DrfParams::default()
        };
        assert!(matches!(
            bad.validate(),
            Err(ParamsError::NonFinite {
                field: "p_brake",
                ..
            })
        ));
        let bad = DrfParams {
            safe_distance: -1.0,
            ..DrfParams::default()
        };
        assert!(
            bad.validate()
                .expect_err("negative")
                .to_string()
                .contains("safe_distance")
        );
        let bad = DrfParams {
            desired_speed: DesiredSpeed::NearestToLoggedMax { choices: vec![] },
            ..DrfParams::default()
        };
        assert_eq!(bad.validate(), Err(ParamsError::NoDesiredSpeeds));
    }

    #[test]
    fn desired_speed_is_the_nearest_choice() {
        let d = DesiredSpeed::default();
        assert_eq!(d.resolve(0.0), 8.7);
        assert_eq!(d.resolve(10.0), 11.1);
        assert_eq!(d.resolve(12.2), 11.1);
        assert_eq!(d.resolve(12.4), 13.5);
        assert_eq!(d.resolve(30.0), 13.5);
        assert_eq!(DesiredSpeed::Fixed { speed: 7.0 }.resolve(30.0), 7.0);
    }
}
