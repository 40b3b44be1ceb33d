//! Desired behaviours of the DRF-controlled ego: named, documented presets (every parameter in
//! SI units) that users can extend or override from TOML.
//!
//! A behaviour is the ego's own DRF speed controller ([`DrfParams`], the follow-up's defaults
//! unless overridden) plus an optional rule for when a vehicle follows the ego closely. The
//! paper's example, `assertive-when-followed`, counters passiveness: with a vehicle closer than
//! 15 m behind, the ego speeds up toward 15 m/s. `cautious-when-followed` pushes the other way
//! (it eases off toward 6 m/s), which shows the mechanism is general.
//!
//! A behaviour file holds one `[behaviours.<name>]` table per behaviour:
//!
//! ```toml
//! [behaviours.pushy]
//! description = "like assertive-when-followed, reacting from 20 m"
//! preset = "assertive-when-followed"   # optional: start from a built-in behaviour
//! drf = { preset = "follow_up_default", risk_threshold = 12000.0 }
//!
//! [behaviours.pushy.when_followed]
//! gap = 20.0
//! ```
//!
//! Without `preset`, a `when_followed` table must give every one of its parameters; with one,
//! it overrides only what it names. `when_followed = false` removes the rule. Unknown keys,
//! missing parameters and non-finite or out-of-range values are errors that name the behaviour
//! and the field.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::drf::{DrfParams, ParamsError};

/// What the ego does when a vehicle follows it closely (SI units throughout).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FollowedRule {
    /// A vehicle counts as following when the gap from its front to the ego's rear bumper,
    /// along the ego's heading, is below this (m).
    pub gap: f64,
    /// ... and its centre is within this lateral distance of the ego's centre line (m): the
    /// ego's corridor, about half a lane.
    pub corridor_half_width: f64,
    /// ... and its heading is within this angle of the ego's (rad): cross traffic does not
    /// follow.
    pub max_heading_difference: f64,
    /// Speed the ego moves toward while followed (m/s).
    pub target_speed: f64,
    /// Fraction of the gap to `target_speed` closed per 0.1 s step (the follow-up's k_v).
    pub gain: f64,
    /// Largest speed change while followed (m/s^2), in either direction.
    pub max_accel: f64,
}

impl FollowedRule {
    /// The follow-up's rule against passiveness: from 15 m, toward 15 m/s, gain 0.025 per step,
    /// at most 2 m/s^2.
    pub fn assertive() -> Self {
        Self {
            gap: 15.0,
            corridor_half_width: 1.75,
            max_heading_difference: std::f64::consts::FRAC_PI_4,
            target_speed: 15.0,
            gain: 0.025,
            max_accel: 2.0,
        }
    }

    /// The opposite push: from 15 m, ease off toward 6 m/s at most 1 m/s^2.
    pub fn cautious() -> Self {
        Self {
            target_speed: 6.0,
            gain: 0.025,
            max_accel: 1.0,
            ..Self::assertive()
        }
    }

    /// Checks every parameter, naming the first bad one.
    pub fn validate(&self) -> Result<(), ParamsError> {
        let fields = [
            ("when_followed.gap", self.gap, false),
            (
                "when_followed.corridor_half_width",
                self.corridor_half_width,
                false,
            ),
            (
                "when_followed.max_heading_difference",
                self.max_heading_difference,
                false,
            ),
            ("when_followed.target_speed", self.target_speed, true),
            ("when_followed.gain", self.gain, false),
            ("when_followed.max_accel", self.max_accel, false),
        ];
        for (field, value, zero_ok) in fields {
            if !value.is_finite() {
                return Err(ParamsError::NonFinite { field, value });
            }
            if value < 0.0 || (!zero_ok && value == 0.0) {
                return Err(ParamsError::OutOfRange {
                    field,
                    value,
                    rule: if zero_ok { "non-negative" } else { "positive" },
                });
            }
        }
        if self.gain > 1.0 {
            return Err(ParamsError::OutOfRange {
                field: "when_followed.gain",
                value: self.gain,
                rule: "at most 1 (a fraction per step)",
            });
        }
        Ok(())
    }
}

/// A desired behaviour of the DRF-controlled ego.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoBehaviour {
    /// What the behaviour is for, in a sentence.
    pub description: String,
    /// The ego's own DRF speed controller, used whenever the rule below does not apply, and
    /// always to keep the safe distance to the vehicle ahead.
    pub drf: DrfParams,
    /// The rule for a closely following vehicle, if any.
    pub when_followed: Option<FollowedRule>,
}

impl EgoBehaviour {
    /// The seed paper's behaviour against passiveness.
    pub fn assertive_when_followed() -> Self {
        Self {
            description: "with a vehicle closer than 15 m behind in the ego's corridor, \
                          accelerate toward 15 m/s (gain 0.025 per step, at most 2 m/s^2); \
                          otherwise drive as the ego's DRF would, keeping the safe distance \
                          to the vehicle ahead"
                .into(),
            drf: DrfParams::follow_up_default(),
            when_followed: Some(FollowedRule::assertive()),
        }
    }

    /// The opposite push: yield to a close follower by easing off.
    pub fn cautious_when_followed() -> Self {
        Self {
            description: "with a vehicle closer than 15 m behind in the ego's corridor, ease \
                          off toward 6 m/s (gain 0.025 per step, at most 1 m/s^2); otherwise \
                          drive as the ego's DRF would"
                .into(),
            drf: DrfParams::follow_up_default(),
            when_followed: Some(FollowedRule::cautious()),
        }
    }

    /// The ego's DRF alone, with no rule: a baseline demonstration.
    pub fn drf_only() -> Self {
        Self {
            description: "the ego's DRF speed controller along its logged path (follow-up \
                          defaults), nothing else"
                .into(),
            drf: DrfParams::follow_up_default(),
            when_followed: None,
        }
    }

    /// Checks every parameter, naming the first bad one.
    pub fn validate(&self) -> Result<(), ParamsError> {
        self.drf.validate()?;
        if let Some(r) = &self.when_followed {
            r.validate()?;
        }
        Ok(())
    }
}

/// The built-in behaviours, by name.
pub const BUILTIN_BEHAVIOURS: [&str; 3] = [
    "assertive-when-followed",
    "cautious-when-followed",
    "drf-only",
];

/// A behaviour with its name, as recorded in provenance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NamedBehaviour {
    pub name: String,
    #[serde(flatten)]
    pub behaviour: EgoBehaviour,
}

/// Why a behaviour could not be found or loaded.
#[derive(Debug, thiserror::Error)]
pub enum BehaviourError {
    #[error("unknown behaviour `{name}`: expected one of {known}")]
    Unknown { name: String, known: String },
    #[error("cannot read behaviour file {path}: {cause}")]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("behaviour file {origin} is not valid TOML: {cause}")]
    Toml {
        origin: String,
        cause: toml::de::Error,
    },
    #[error("behaviour file {origin}: {message}")]
    Layout { origin: String, message: String },
    #[error("behaviour file {origin}, behaviour `{name}`: {message}")]
    Field {
        origin: String,
        name: String,
        message: String,
    },
    #[error("behaviour file {origin}, behaviour `{name}`: {cause}")]
    Invalid {
        origin: String,
        name: String,
        cause: ParamsError,
    },
}

/// The built-in behaviours plus any loaded from files, by name.
#[derive(Debug, Clone, PartialEq)]
pub struct BehaviourSet {
    behaviours: BTreeMap<String, EgoBehaviour>,
}

impl Default for BehaviourSet {
    fn default() -> Self {
        Self::builtin()
    }
}

/// The file layout before presets are applied.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    #[serde(default)]
    behaviours: BTreeMap<String, Map<String, Value>>,
}

/// Names compare without case, with `_` and spaces read as `-`.
fn normalise(name: &str) -> String {
    name.trim().to_ascii_lowercase().replace(['_', ' '], "-")
}

impl BehaviourSet {
    /// The built-in behaviours ([`BUILTIN_BEHAVIOURS`]).
    pub fn builtin() -> Self {
        let behaviours = [
            (
                BUILTIN_BEHAVIOURS[0],
                EgoBehaviour::assertive_when_followed(),
            ),
            (
                BUILTIN_BEHAVIOURS[1],
                EgoBehaviour::cautious_when_followed(),
            ),
            (BUILTIN_BEHAVIOURS[2], EgoBehaviour::drf_only()),
        ]
        .into_iter()
        .map(|(n, b)| (n.to_string(), b))
        .collect();
        Self { behaviours }
    }

    /// The behaviour called `name` (case, `_` and spaces ignored).
    pub fn get(&self, name: &str) -> Result<NamedBehaviour, BehaviourError> {
        let key = normalise(name);
        self.behaviours
            .get(&key)
            .map(|b| NamedBehaviour {
                name: key,
                behaviour: b.clone(),
            })
            .ok_or_else(|| BehaviourError::Unknown {
                name: name.to_string(),
                known: self.names().collect::<Vec<_>>().join(", "),
            })
    }

    /// Every behaviour, sorted by name.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &EgoBehaviour)> {
        self.behaviours.iter().map(|(n, b)| (n.as_str(), b))
    }

    /// The behaviour names, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.behaviours.keys().map(String::as_str)
    }

    /// Adds (or replaces) the behaviours of a TOML file.
    pub fn load(&mut self, path: &Path) -> Result<(), BehaviourError> {
        let text = std::fs::read_to_string(path).map_err(|source| BehaviourError::Io {
            path: path.to_path_buf(),
            cause: source,
        })?;
        self.merge_toml(&text, &path.display().to_string())
    }

    /// Adds (or replaces) the behaviours of TOML text; `origin` names it in errors.
    pub fn merge_toml(&mut self, text: &str, origin: &str) -> Result<(), BehaviourError> {
        let value: Value = toml::from_str(text).map_err(|source| BehaviourError::Toml {
            origin: origin.to_string(),
            cause: source,
        })?;
        let raw: RawFile = serde_json::from_value(value).map_err(|e| BehaviourError::Layout {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        let mut added = Vec::with_capacity(raw.behaviours.len());
        for (name, fields) in raw.behaviours {
            let b = self.parse_one(&name, fields, origin)?;
            added.push((normalise(&name), b));
        }
        // Nothing is added unless the whole file is valid.
        self.behaviours.extend(added);
        Ok(())
    }

    fn parse_one(
        &self,
        name: &str,
        mut fields: Map<String, Value>,
        origin: &str,
    ) -> Result<EgoBehaviour, BehaviourError> {
        let bad = |message: String| BehaviourError::Field {
            origin: origin.to_string(),
            name: name.to_string(),
            message,
        };
        let base = match fields.remove("preset") {
            None => None,
            Some(Value::String(p)) => Some(
                self.get(&p)
                    .map_err(|e| bad(format!("preset: {e}")))?
                    .behaviour,
            ),
            Some(other) => return Err(bad(format!("`preset` must be a string, got {other}"))),
        };
        let description = match fields.remove("description") {
            None => base
                .as_ref()
                .map(|b| b.description.clone())
                .unwrap_or_default(),
            Some(Value::String(d)) => d,
            Some(other) => {
                return Err(bad(format!("`description` must be a string, got {other}")));
            }
        };
        let drf = match fields.remove("drf") {
            None => base
                .as_ref()
                .map_or_else(DrfParams::follow_up_default, |b| b.drf.clone()),
            Some(Value::Object(mut t)) => {
                let start = match t.remove("preset") {
                    None => base
                        .as_ref()
                        .map_or_else(DrfParams::follow_up_default, |b| b.drf.clone()),
                    Some(Value::String(p)) => {
                        DrfParams::preset(&p).map_err(|e| bad(format!("drf.preset: {e}")))?
                    }
                    Some(other) => {
                        return Err(bad(format!("`drf.preset` must be a string, got {other}")));
                    }
                };
                reject_non_finite("drf", &t).map_err(bad)?;
                let mut merged = to_object(&start).map_err(|e| bad(format!("drf: {e}")))?;
                merged.extend(t);
                serde_json::from_value(Value::Object(merged))
                    .map_err(|e| bad(format!("drf: {e}")))?
            }
            Some(other) => return Err(bad(format!("`drf` must be a table, got {other}"))),
        };
        let when_followed = match fields.remove("when_followed") {
            None => base.as_ref().and_then(|b| b.when_followed.clone()),
            Some(Value::Bool(false)) => None,
            Some(Value::Object(t)) => {
                reject_non_finite("when_followed", &t).map_err(bad)?;
                // Overrides of the base rule, or (without one) a rule given in full.
                let mut merged = match base.as_ref().and_then(|b| b.when_followed.as_ref()) {
                    Some(r) => to_object(r).map_err(|e| bad(format!("when_followed: {e}")))?,
                    None => Map::new(),
                };
                merged.extend(t);
                Some(
                    serde_json::from_value(Value::Object(merged))
                        .map_err(|e| bad(format!("when_followed: {e}")))?,
                )
            }
            Some(other) => {
                return Err(bad(format!(
                    "`when_followed` must be a table or false, got {other}"
                )));
            }
        };
        if let Some(k) = fields.keys().next() {
            return Err(bad(format!(
                "unknown key `{k}` (expected description, preset, drf, when_followed)"
            )));
        }
        let b = EgoBehaviour {
            description,
            drf,
            when_followed,
        };
        b.validate().map_err(|source| BehaviourError::Invalid {
            origin: origin.to_string(),
            name: name.to_string(),
            cause: source,
        })?;
        Ok(b)
    }

    /// Every behaviour as a TOML file that [`BehaviourSet::load`] reads back.
    pub fn to_toml_string(&self) -> Result<String, toml::ser::Error> {
        #[derive(Serialize)]
        struct Out<'a> {
            behaviours: &'a BTreeMap<String, EgoBehaviour>,
        }
        toml::to_string(&Out {
            behaviours: &self.behaviours,
        })
    }
}

/// TOML's `nan` and `inf` become JSON nulls on the way to serde: name the field instead of
/// reporting a type error.
fn reject_non_finite(prefix: &str, table: &Map<String, Value>) -> Result<(), String> {
    for (k, v) in table {
        match v {
            Value::Null => {
                return Err(format!("`{prefix}.{k}` must be a finite number"));
            }
            Value::Object(inner) => reject_non_finite(&format!("{prefix}.{k}"), inner)?,
            _ => {}
        }
    }
    Ok(())
}

fn to_object<T: Serialize>(v: &T) -> Result<Map<String, Value>, String> {
    match serde_json::to_value(v).map_err(|e| e.to_string())? {
        Value::Object(m) => Ok(m),
        other => Err(format!("expected a table, got {other}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtins_are_valid_and_named() {
        let set = BehaviourSet::builtin();
        for (name, b) in set.iter() {
            b.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(!b.description.is_empty());
        }
        let a = set.get("Assertive_when followed").expect("known");
        assert_eq!(a.name, "assertive-when-followed");
        let rule = a.behaviour.when_followed.expect("rule");
        assert_eq!(
            (rule.gap, rule.target_speed, rule.gain, rule.max_accel),
            (15.0, 15.0, 0.025, 2.0)
        );
        let err = set.get("reckless").expect_err("unknown").to_string();
        assert!(
            err.contains("reckless") && err.contains("cautious-when-followed"),
            "{err}"
        );
    }

    #[test]
    fn toml_overrides_a_preset_and_round_trips() {
        let mut set = BehaviourSet::builtin();
        set.merge_toml(
            r#"
            [behaviours.pushy]
            preset = "assertive-when-followed"
            description = "from 20 m"
            drf = { risk_threshold = 12000.0 }
            when_followed = { gap = 20.0 }
            "#,
            "test",
        )
        .expect("valid");
        let p = set.get("pushy").expect("added").behaviour;
        let rule = p.when_followed.clone().expect("rule");
        assert_eq!((rule.gap, rule.target_speed), (20.0, 15.0));
        assert_eq!(p.drf.risk_threshold, 12000.0);
        assert_eq!(p.drf.p_keep, DrfParams::follow_up_default().p_keep);
        let text = set.to_toml_string().expect("toml");
        let mut back = BehaviourSet {
            behaviours: BTreeMap::new(),
        };
        back.merge_toml(&text, "round trip").expect("reads back");
        assert_eq!(back, set);
    }

    #[test]
    fn bad_files_name_the_behaviour_and_field() {
        let err = |text: &str| {
            BehaviourSet::builtin()
                .merge_toml(text, "f.toml")
                .expect_err("invalid")
                .to_string()
        };
        // No preset: the rule must be complete.
        let e = err("[behaviours.x.when_followed]\ngap = 10.0\n");
        assert!(
            e.contains("`x`") && e.contains("corridor_half_width"),
            "{e}"
        );
        let e = err("[behaviours.x]\npreset = \"assertive-when-followed\"\n\
             when_followed = { target_speed = nan }\n");
        assert!(
            e.contains("when_followed.target_speed") && e.contains("finite"),
            "{e}"
        );
        let e = err("[behaviours.x]\ndrf = { risk_threshold = inf }\n");
        assert!(e.contains("risk_threshold"), "{e}");
        let e = err("[behaviours.x]\npreset = \"nope\"\n");
        assert!(e.contains("nope"), "{e}");
        let e = err("[behaviours.x]\nspeed = 3.0\n");
        assert!(e.contains("unknown key `speed`"), "{e}");
        let e = err("[behaviours.x]\npreset = \"drf-only\"\nwhen_followed = { gap = -1.0 }\n");
        assert!(
            e.contains("corridor_half_width"),
            "no base rule to override: {e}"
        );
        // A failed file adds nothing.
        let mut set = BehaviourSet::builtin();
        let before = set.clone();
        assert!(
            set.merge_toml(
                "[behaviours.a]\npreset = \"drf-only\"\n[behaviours.b]\nspeed = 1.0\n",
                "f"
            )
            .is_err()
        );
        assert_eq!(set, before);
    }
}
