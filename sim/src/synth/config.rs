//! What a synthetic dataset looks like: [`SynthConfig`] and its validation.
//!
//! The config is plain serde data with a `Default` that mirrors the real Lyft sample (248
//! frames at 10 Hz, ego speeds in the 6-14 m/s band), so a CLI or a TOML file only names what
//! it changes. [`SynthConfig::validate`] rejects impossible values with the offending field.

use serde::{Deserialize, Serialize};

/// Frames a scene needs at least: 3 history frames, a 40-step window (41 frames) and 10 future
/// frames, the default [`crate::scenario::ScenarioConfig`].
pub const MIN_FRAMES_PER_SCENE: usize = 54;

/// Most frames per scene (one hour at 10 Hz): bounds the map size and memory.
pub const MAX_FRAMES_PER_SCENE: usize = 36_000;

/// An inclusive range `[min, max]` that a per-scene or per-agent value is drawn from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bounds<T> {
    pub min: T,
    pub max: T,
}

impl<T> Bounds<T> {
    pub const fn new(min: T, max: T) -> Self {
        Self { min, max }
    }
}

/// Relative weights of the road layouts; a scene's layout is drawn with these odds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LayoutMix {
    /// A long straight two-way road with 2-4 lanes per direction.
    pub straight: f64,
    /// A signalised four-way intersection of two such roads.
    pub intersection: f64,
}

impl Default for LayoutMix {
    fn default() -> Self {
        Self {
            straight: 0.5,
            intersection: 0.5,
        }
    }
}

/// How to generate a synthetic dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SynthConfig {
    /// Number of scenes.
    pub num_scenes: usize,
    /// Master seed; scene `i` depends only on this seed, `i` and the other fields.
    pub seed: u64,
    /// Recorded 0.1 s frames per scene (248 is about 25 s, like the real sample).
    pub frames_per_scene: usize,
    /// Odds of each road layout.
    pub layouts: LayoutMix,
    /// Lanes per direction, drawn per road (straight roads and both roads of an intersection).
    pub lanes_per_direction: Bounds<usize>,
    /// Traffic density in vehicles per kilometre of lane, drawn per scene; it sets both the
    /// initial spacing and the arrival rate at the road ends.
    pub vehicle_density: Bounds<f64>,
    /// Pedestrians per scene (on the sidewalks near the ego's route).
    pub pedestrians: Bounds<usize>,
    /// The ego's desired (IDM target) speed in m/s, drawn per scene.
    pub ego_speed: Bounds<f64>,
    /// Agents farther than this from the ego (metres, centre to centre) are not recorded in a
    /// frame, as a real perception stack would not see them.
    pub perception_radius: f64,
    /// Seconds simulated before the first recorded frame, so queues and gaps settle.
    pub warmup_s: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            num_scenes: 16,
            seed: 0,
            frames_per_scene: 248,
            layouts: LayoutMix::default(),
            lanes_per_direction: Bounds::new(2, 4),
            vehicle_density: Bounds::new(30.0, 50.0),
            pedestrians: Bounds::new(4, 12),
            ego_speed: Bounds::new(7.0, 13.0),
            perception_radius: 80.0,
            warmup_s: 10.0,
        }
    }
}

/// A config value that cannot work.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("synth config: num_scenes must be at least 1")]
    NoScenes,
    #[error(
        "synth config: frames_per_scene = {frames} must be within {min}..={max} (a 40-step window with history and future needs {min})"
    )]
    FramesPerScene {
        frames: usize,
        min: usize,
        max: usize,
    },
    #[error("synth config: {field}.min = {min} is above {field}.max = {max}")]
    EmptyRange {
        field: &'static str,
        min: f64,
        max: f64,
    },
    #[error("synth config: {field} = {value} is outside {allowed}")]
    OutOfRange {
        field: &'static str,
        value: f64,
        allowed: &'static str,
    },
    #[error(
        "synth config: layouts weights must be finite, non-negative and not all zero (straight {straight}, intersection {intersection})"
    )]
    Layouts { straight: f64, intersection: f64 },
}

impl SynthConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.num_scenes == 0 {
            return Err(ConfigError::NoScenes);
        }
        if !(MIN_FRAMES_PER_SCENE..=MAX_FRAMES_PER_SCENE).contains(&self.frames_per_scene) {
            return Err(ConfigError::FramesPerScene {
                frames: self.frames_per_scene,
                min: MIN_FRAMES_PER_SCENE,
                max: MAX_FRAMES_PER_SCENE,
            });
        }
        let LayoutMix {
            straight,
            intersection,
        } = self.layouts;
        let weight_ok = |w: f64| w.is_finite() && w >= 0.0;
        if !weight_ok(straight) || !weight_ok(intersection) || straight + intersection <= 0.0 {
            return Err(ConfigError::Layouts {
                straight,
                intersection,
            });
        }
        let lanes = self.lanes_per_direction;
        check_range(
            "lanes_per_direction",
            lanes.min as f64,
            lanes.max as f64,
            1.0,
            4.0,
            "1..=4",
        )?;
        let d = self.vehicle_density;
        check_range(
            "vehicle_density",
            d.min,
            d.max,
            0.0,
            120.0,
            "0..=120 per km",
        )?;
        let p = self.pedestrians;
        check_range(
            "pedestrians",
            p.min as f64,
            p.max as f64,
            0.0,
            200.0,
            "0..=200",
        )?;
        let v = self.ego_speed;
        check_range("ego_speed", v.min, v.max, 1.0, 20.0, "1..=20 m/s")?;
        check_value(
            "perception_radius",
            self.perception_radius,
            5.0,
            2000.0,
            "5..=2000 m",
        )?;
        check_value("warmup_s", self.warmup_s, 0.0, 120.0, "0..=120 s")?;
        Ok(())
    }
}

fn check_value(
    field: &'static str,
    value: f64,
    lo: f64,
    hi: f64,
    allowed: &'static str,
) -> Result<(), ConfigError> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange {
            field,
            value,
            allowed,
        })
    }
}

fn check_range(
    field: &'static str,
    min: f64,
    max: f64,
    lo: f64,
    hi: f64,
    allowed: &'static str,
) -> Result<(), ConfigError> {
    check_value(field, min, lo, hi, allowed)?;
    check_value(field, max, lo, hi, allowed)?;
    if min > max {
        return Err(ConfigError::EmptyRange { field, min, max });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_and_like_the_sample() {
        let cfg = SynthConfig::default();
        assert_eq!(cfg.validate(), Ok(()));
        assert_eq!(cfg.frames_per_scene, 248);
    }

    #[test]
    fn bad_fields_are_named() {
        let mut cfg = SynthConfig {
            frames_per_scene: 20,
            ..SynthConfig::default()
        };
        assert!(matches!(
            cfg.validate(),
            Err(ConfigError::FramesPerScene { frames: 20, .. })
        ));
        cfg.frames_per_scene = 100;
        cfg.ego_speed = Bounds::new(12.0, 8.0);
        let err = cfg.validate().err();
        assert!(
            matches!(
                err,
                Some(ConfigError::EmptyRange {
                    field: "ego_speed",
                    ..
                })
            ),
            "{err:?}"
        );
        assert!(err.is_some_and(|e| e.to_string().contains("ego_speed")));
        cfg.ego_speed = Bounds::new(8.0, 12.0);
        cfg.lanes_per_direction = Bounds::new(2, 6);
        assert!(matches!(
            cfg.validate(),
            Err(ConfigError::OutOfRange {
                field: "lanes_per_direction",
                ..
            })
        ));
        cfg.lanes_per_direction = Bounds::new(2, 3);
        cfg.perception_radius = f64::NAN;
        assert!(matches!(
            cfg.validate(),
            Err(ConfigError::OutOfRange {
                field: "perception_radius",
                ..
            })
        ));
        cfg.perception_radius = 50.0;
        cfg.layouts = LayoutMix {
            straight: 0.0,
            intersection: 0.0,
        };
        assert!(matches!(cfg.validate(), Err(ConfigError::Layouts { .. })));
        cfg.layouts = LayoutMix::default();
        cfg.num_scenes = 0;
        assert_eq!(cfg.validate(), Err(ConfigError::NoScenes));
    }

    #[test]
    fn partial_toml_keeps_defaults() -> Result<(), toml::de::Error> {
        let cfg: SynthConfig =
            toml::from_str("num_scenes = 3\n[ego_speed]\nmin = 6.0\nmax = 9.0\n")?;
        assert_eq!(cfg.num_scenes, 3);
        assert_eq!(cfg.ego_speed, Bounds::new(6.0, 9.0));
        assert_eq!(cfg.frames_per_scene, 248);
        assert!(toml::from_str::<SynthConfig>("num_scene = 3").is_err());
        Ok(())
    }
}
