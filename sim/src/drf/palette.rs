//! Behaviour palettes: named [`DrfParams`] that users can extend from TOML or JSON files, and
//! the binary palette of the 2^M search (DRF.md section 4: bit i set = agent i aggressive).
//!
//! A palette file has an optional `[binary]` table naming the behaviours for a clear and a set
//! bit, and a `[behaviours.<name>]` table per user behaviour. A behaviour starts from the
//! follow-up's defaults, or from the preset named by its `preset` key, and overrides any of the
//! [`DrfParams`] fields:
//!
//! ```toml
//! [binary]
//! clear = "timid"
//! set = "aggressive"
//!
//! [behaviours.timid]
//! preset = "cautious"
//! risk_threshold = 4000.0
//! desired_speed = { mode = "fixed", speed = 8.0 }
//! ```
//!
//! The built-in presets (`aggressive`, `cautious`, `follow_up_default`, `paper_default`) are
//! always present; a file may redefine them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::params::{DrfParams, PRESET_NAMES, ParamsError, normalise_name};

/// Why a palette could not be loaded or used.
#[derive(Debug, thiserror::Error)]
pub enum PaletteError {
    #[error("cannot read behaviour palette {path}: {cause}")]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("behaviour palette {path}: unknown extension, expected .toml or .json")]
    Extension { path: PathBuf },
    #[error("behaviour palette {origin} is not valid TOML: {cause}")]
    Toml {
        origin: String,
        cause: toml::de::Error,
    },
    #[error("behaviour palette {origin} is not valid JSON: {cause}")]
    Json {
        origin: String,
        cause: serde_json::Error,
    },
    #[error("behaviour palette {origin}: {message}")]
    Layout { origin: String, message: String },
    #[error("behaviour palette {origin}, behaviour `{name}`: {message}")]
    Behaviour {
        origin: String,
        name: String,
        message: String,
    },
    #[error("behaviour palette {origin}, behaviour `{name}`: {cause}")]
    Invalid {
        origin: String,
        name: String,
        cause: ParamsError,
    },
    #[error("behaviour palette {origin}, [binary]: {cause}")]
    Binary { origin: String, cause: ParamsError },
}

/// The behaviours used for a clear and a set combination bit.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BinaryNames {
    pub clear: String,
    pub set: String,
}

impl Default for BinaryNames {
    fn default() -> Self {
        Self {
            clear: "cautious".into(),
            set: "aggressive".into(),
        }
    }
}

/// Named behaviours (built-in presets plus user definitions) and the binary choice.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BehaviourPalette {
    pub binary: BinaryNames,
    /// By normalised name (lower case, `_` for `-` and spaces).
    pub behaviours: BTreeMap<String, DrfParams>,
}

impl Default for BehaviourPalette {
    fn default() -> Self {
        Self::builtin()
    }
}

/// The file layout before presets are applied.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPalette {
    #[serde(default)]
    binary: Option<BinaryNames>,
    #[serde(default)]
    behaviours: BTreeMap<String, Map<String, Value>>,
}

impl BehaviourPalette {
    /// The four presets of DRF.md with the binary choice (cautious, aggressive).
    pub fn builtin() -> Self {
        let behaviours = PRESET_NAMES
            .iter()
            .filter_map(|n| DrfParams::preset(n).ok().map(|p| (n.to_string(), p)))
            .collect();
        Self {
            binary: BinaryNames::default(),
            behaviours,
        }
    }

    /// A behaviour by name (case, `-` and spaces ignored).
    pub fn get(&self, name: &str) -> Result<&DrfParams, ParamsError> {
        self.behaviours
            .get(&normalise_name(name))
            .ok_or_else(|| ParamsError::UnknownPreset {
                name: name.to_string(),
                known: self.names().collect::<Vec<_>>().join(", "),
            })
    }

    /// Adds or replaces a behaviour after validating it.
    pub fn insert(&mut self, name: &str, params: DrfParams) -> Result<(), ParamsError> {
        params.validate()?;
        self.behaviours.insert(normalise_name(name), params);
        Ok(())
    }

    /// The behaviour names, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.behaviours.keys().map(String::as_str)
    }

    /// The binary palette named by `binary`.
    pub fn binary_palette(&self) -> Result<BinaryPalette, ParamsError> {
        Ok(BinaryPalette {
            clear: self.get(&self.binary.clear)?.clone(),
            set: self.get(&self.binary.set)?.clone(),
        })
    }

    /// Reads a `.toml` or `.json` palette file.
    pub fn load(path: &Path) -> Result<Self, PaletteError> {
        let text = std::fs::read_to_string(path).map_err(|source| PaletteError::Io {
            path: path.to_path_buf(),
            cause: source,
        })?;
        let origin = path.display().to_string();
        match path.extension().and_then(|e| e.to_str()) {
            Some(e) if e.eq_ignore_ascii_case("toml") => Self::parse_toml(&text, origin),
            Some(e) if e.eq_ignore_ascii_case("json") => Self::parse_json(&text, origin),
            _ => Err(PaletteError::Extension {
                path: path.to_path_buf(),
            }),
        }
    }

    /// Parses a palette from TOML text.
    pub fn from_toml_str(text: &str) -> Result<Self, PaletteError> {
        Self::parse_toml(text, "<toml>".into())
    }

    /// Parses a palette from JSON text.
    pub fn from_json_str(text: &str) -> Result<Self, PaletteError> {
        Self::parse_json(text, "<json>".into())
    }

    /// The whole palette as TOML (every behaviour in full), readable by [`from_toml_str`].
    ///
    /// [`from_toml_str`]: BehaviourPalette::from_toml_str
    pub fn to_toml_string(&self) -> Result<String, toml::ser::Error> {
        toml::to_string(self)
    }

    fn parse_toml(text: &str, origin: String) -> Result<Self, PaletteError> {
        let value: Value = toml::from_str(text).map_err(|source| PaletteError::Toml {
            origin: origin.clone(),
            cause: source,
        })?;
        Self::from_value(value, origin)
    }

    fn parse_json(text: &str, origin: String) -> Result<Self, PaletteError> {
        let value: Value = serde_json::from_str(text).map_err(|source| PaletteError::Json {
            origin: origin.clone(),
            cause: source,
        })?;
        Self::from_value(value, origin)
    }

    fn from_value(value: Value, origin: String) -> Result<Self, PaletteError> {
        let raw: RawPalette = serde_json::from_value(value).map_err(|e| PaletteError::Layout {
            origin: origin.clone(),
            message: e.to_string(),
        })?;
        let mut palette = Self::builtin();
        for (name, mut fields) in raw.behaviours {
            let bad = |message: String| PaletteError::Behaviour {
                origin: origin.clone(),
                name: name.clone(),
                message,
            };
            let base = match fields.remove("preset") {
                None => DrfParams::follow_up_default(),
                Some(Value::String(p)) => DrfParams::preset(&p).map_err(|e| bad(e.to_string()))?,
                Some(other) => return Err(bad(format!("`preset` must be a string, got {other}"))),
            };
            let Value::Object(mut merged) =
                serde_json::to_value(&base).map_err(|e| bad(e.to_string()))?
            else {
                return Err(bad("parameters do not serialise to a table".into()));
            };
            merged.extend(fields);
            let params: DrfParams =
                serde_json::from_value(Value::Object(merged)).map_err(|e| bad(e.to_string()))?;
            palette
                .insert(&name, params)
                .map_err(|source| PaletteError::Invalid {
                    origin: origin.clone(),
                    name: name.clone(),
                    cause: source,
                })?;
        }
        if let Some(b) = raw.binary {
            palette.binary = b;
        }
        palette
            .binary_palette()
            .map_err(|source| PaletteError::Binary {
                origin: origin.clone(),
                cause: source,
            })?;
        Ok(palette)
    }
}

/// The two behaviours of the 2^M search: combination index j gives agent i (agents ordered by
/// distance to the ego at the first frame, nearest first) `set` when bit i of j is set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BinaryPalette {
    pub clear: DrfParams,
    pub set: DrfParams,
}

impl Default for BinaryPalette {
    /// Clear bit = cautious, set bit = aggressive.
    fn default() -> Self {
        Self {
            clear: DrfParams::cautious(),
            set: DrfParams::aggressive(),
        }
    }
}

impl BinaryPalette {
    /// The behaviour of agent `agent` in combination `combination` (agents from 64 on have no
    /// bit and get `clear`).
    pub fn for_agent(&self, combination: u64, agent: usize) -> &DrfParams {
        if agent < 64 && (combination >> agent) & 1 == 1 {
            &self.set
        } else {
            &self.clear
        }
    }

    /// The behaviours of agents `0..m` in combination `combination`.
    pub fn assign(&self, combination: u64, m: usize) -> Vec<DrfParams> {
        (0..m)
            .map(|i| self.for_agent(combination, i).clone())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drf::params::DesiredSpeed;

    #[test]
    fn builtin_palette_has_the_presets_and_default_binary() {
        let p = BehaviourPalette::builtin();
        assert_eq!(p.names().count(), 4);
        assert_eq!(
            p.get("Follow-up default").expect("known"),
            &DrfParams::follow_up_default()
        );
        assert!(
            p.get("nope")
                .expect_err("unknown")
                .to_string()
                .contains("aggressive")
        );
        assert_eq!(
            p.binary_palette().expect("binary"),
            BinaryPalette::default()
        );
    }

    #[test]
    fn bits_select_aggressive_agents() {
        let b = BinaryPalette::default();
        // j = 0b101: agents 0 and 2 aggressive, 1 and 3 cautious.
        let a = b.assign(0b101, 4);
        assert_eq!(a[0], DrfParams::aggressive());
        assert_eq!(a[1], DrfParams::cautious());
        assert_eq!(a[2], DrfParams::aggressive());
        assert_eq!(a[3], DrfParams::cautious());
        assert_eq!(b.for_agent(u64::MAX, 70), &DrfParams::cautious());
    }

    #[test]
    fn toml_behaviours_extend_presets() {
        let text = r#"
            [binary]
            clear = "timid"
            set = "aggressive"

            [behaviours.timid]
            preset = "cautious"
            risk_threshold = 4000.0
            desired_speed = { mode = "fixed", speed = 8.0 }

            [behaviours.plain]
            p_keep = 0.003
        "#;
        let p = BehaviourPalette::from_toml_str(text).expect("valid palette");
        let timid = p.get("timid").expect("defined");
        assert_eq!(timid.risk_threshold, 4000.0);
        assert_eq!(timid.safe_distance, 15.0); // from the cautious preset
        assert_eq!(timid.desired_speed, DesiredSpeed::Fixed { speed: 8.0 });
        let plain = p.get("plain").expect("defined");
        assert_eq!(plain.p_keep, 0.003);
        assert_eq!(plain.p_brake, 0.6); // follow-up default
        let bin = p.binary_palette().expect("binary");
        assert_eq!(&bin.clear, timid);
        // Round trip through TOML.
        let again = BehaviourPalette::from_toml_str(&p.to_toml_string().expect("serialise"))
            .expect("reparse");
        assert_eq!(again, p);
    }

    #[test]
    fn json_palette_and_errors_name_the_problem() {
        let p = BehaviourPalette::from_json_str(
            r#"{"behaviours": {"quick": {"preset": "aggressive", "t_la": 4.0}}}"#,
        )
        .expect("valid");
        assert_eq!(p.get("quick").expect("defined").t_la, 4.0);
        let err = BehaviourPalette::from_json_str(r#"{"behaviours": {"x": {"p_kep": 1.0}}}"#)
            .expect_err("unknown field");
        let msg = err.to_string();
        assert!(msg.contains("`x`") && msg.contains("p_kep"), "{msg}");
        let err = BehaviourPalette::from_toml_str("[behaviours.y]\nc = -1.0\n").expect_err("bad");
        assert!(
            matches!(
                &err,
                PaletteError::Invalid { name, cause: ParamsError::OutOfRange { field: "c", .. }, .. }
                    if name == "y"
            ),
            "{err}"
        );
        let err = BehaviourPalette::from_toml_str("[behaviours.z]\npreset = \"wild\"\n")
            .expect_err("bad preset");
        assert!(err.to_string().contains("wild"), "{err}");
        let err = BehaviourPalette::from_toml_str("[binary]\nclear = \"a\"\nset = \"cautious\"\n")
            .expect_err("bad binary");
        assert!(matches!(err, PaletteError::Binary { .. }), "{err}");
        let err = BehaviourPalette::from_toml_str("behaviours = 3").expect_err("layout");
        assert!(matches!(err, PaletteError::Layout { .. }), "{err}");
    }

    #[test]
    fn loads_files_by_extension() {
        let dir = tempfile::tempdir().expect("tempdir");
        let toml_path = dir.path().join("p.toml");
        std::fs::write(&toml_path, "[behaviours.a]\nrisk_threshold = 7000.0\n").expect("write");
        let p = BehaviourPalette::load(&toml_path).expect("load toml");
        assert_eq!(p.get("a").expect("a").risk_threshold, 7000.0);
        let json_path = dir.path().join("p.json");
        std::fs::write(&json_path, r#"{"behaviours":{"b":{"k_v":0.05}}}"#).expect("write");
        assert_eq!(
            BehaviourPalette::load(&json_path)
                .expect("json")
                .get("b")
                .expect("b")
                .k_v,
            0.05
        );
        let other = dir.path().join("p.yaml");
        std::fs::write(&other, "").expect("write");
        assert!(matches!(
            BehaviourPalette::load(&other),
            Err(PaletteError::Extension { .. })
        ));
        assert!(matches!(
            BehaviourPalette::load(&dir.path().join("missing.toml")),
            Err(PaletteError::Io { .. })
        ));
    }
}
