//! Critical picks: which scenario and combination to replay, as the search reports them.
//!
//! A pick names a scene, the start frame and length of its window, the M DRF agents (their
//! track ids nearest first, or just M to select them again the way the search does) and the
//! combination index. Picks are read from the command line or from JSON: a list of picks, an
//! object with a `picks` list, or the document `drfsearch results --json` prints (its scenes'
//! critical picks).

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::ids::TrackId;
use crate::scenario::{Scenario, ScenarioConfig, ScenarioError};
use crate::scene::Scene;
use crate::search::{SelectionConfig, SelectionError, select_agents};

/// Steps of a pick's window when the input does not say (the search's default).
pub const DEFAULT_STEPS: usize = 40;

fn default_steps() -> usize {
    DEFAULT_STEPS
}

/// One critical scenario: a window, its DRF agents and their combination.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CriticalPick {
    /// Scene index in the dataset.
    pub scene: usize,
    /// Scene-local frame index of step 0.
    pub start_frame: usize,
    /// Simulated steps of the window.
    #[serde(default = "default_steps")]
    pub steps: usize,
    /// The DRF agents, nearest first (bit i of the combination belongs to `agents[i]`). Empty:
    /// select [`CriticalPick::m`] agents again.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub agents: Vec<TrackId>,
    /// M, when `agents` is empty.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub m: Option<usize>,
    /// Combination index: bit i set = agent i aggressive.
    pub combination: u64,
}

/// Why a pick cannot be used.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PickError {
    #[error("{origin}: {message}")]
    Parse { origin: String, message: String },
    #[error(
        "pick scene {scene} frame {start}: start_frame {start} leaves {start} history frames, \
         {needed} are needed"
    )]
    History {
        scene: usize,
        start: usize,
        needed: usize,
    },
    #[error("pick scene {scene} frame {start}: {cause}")]
    Window {
        scene: usize,
        start: usize,
        cause: ScenarioError,
    },
    #[error("pick scene {scene} frame {start}: give `agents` (track ids) or `m`")]
    NoAgents { scene: usize, start: usize },
    #[error(
        "pick scene {scene} frame {start}: combination {combination} is not below 2^{m} = {total}"
    )]
    Combination {
        scene: usize,
        start: usize,
        combination: u64,
        m: usize,
        total: u64,
    },
    #[error("pick scene {scene} frame {start}: agents: {cause}")]
    Selection {
        scene: usize,
        start: usize,
        cause: SelectionError,
    },
    #[error("pick scene {scene} frame {start}: agents: track {track} is not in the start frame")]
    MissingTrack {
        scene: usize,
        start: usize,
        track: TrackId,
    },
}

/// A pick resolved against its scene: the window and the DRF agents.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedPick {
    pub scenario: Scenario,
    pub agents: Vec<TrackId>,
}

impl CriticalPick {
    /// Cuts the pick's window from `scene` with `history` logged frames before it (required:
    /// demonstrations are written with them) and up to `future` after, and finds its agents.
    pub fn resolve(
        &self,
        scene: &Scene,
        history: usize,
        future: usize,
        selection: &SelectionConfig,
    ) -> Result<ResolvedPick, PickError> {
        let (sc, st) = (self.scene, self.start_frame);
        if st < history {
            return Err(PickError::History {
                scene: sc,
                start: st,
                needed: history,
            });
        }
        let cfg = ScenarioConfig {
            start_frame: st,
            steps: self.steps,
            history,
            future,
        };
        let scenario = Scenario::from_scene(scene, &cfg).map_err(|source| PickError::Window {
            scene: sc,
            start: st,
            cause: source,
        })?;
        let agents = if !self.agents.is_empty() {
            if let Some(&track) = self
                .agents
                .iter()
                .find(|id| !scenario.frame(0).agents.iter().any(|a| a.track_id == **id))
            {
                return Err(PickError::MissingTrack {
                    scene: sc,
                    start: st,
                    track,
                });
            }
            self.agents.clone()
        } else {
            let m = self.m.ok_or(PickError::NoAgents {
                scene: sc,
                start: st,
            })?;
            let sel = SelectionConfig {
                agents: m,
                ..*selection
            };
            select_agents(&scenario, &sel).map_err(|source| PickError::Selection {
                scene: sc,
                start: st,
                cause: source,
            })?
        };
        let m = agents.len();
        let total = if m >= 64 { u64::MAX } else { 1u64 << m };
        if m < 64 && self.combination >= total {
            return Err(PickError::Combination {
                scene: sc,
                start: st,
                combination: self.combination,
                m,
                total,
            });
        }
        Ok(ResolvedPick { scenario, agents })
    }

    /// Picks from JSON text: a list of picks, `{"picks": [...]}`, or `drfsearch results --json`
    /// output (scenes without a critical pick are skipped). `origin` names the text in errors.
    pub fn parse_json(text: &str, origin: &str) -> Result<Vec<CriticalPick>, PickError> {
        let bad = |message: String| PickError::Parse {
            origin: origin.to_string(),
            message,
        };
        let value: Value = serde_json::from_str(text)
            .map_err(|e| bad(format!("expected a JSON file of critical picks: {e}")))?;
        let list = |v: Value| -> Result<Vec<CriticalPick>, PickError> {
            let Value::Array(items) = v else {
                return Err(bad("expected a list of picks".into()));
            };
            items
                .into_iter()
                .enumerate()
                .map(|(i, p)| serde_json::from_value(p).map_err(|e| bad(format!("pick {i}: {e}"))))
                .collect()
        };
        match value {
            v @ Value::Array(_) => list(v),
            Value::Object(mut o) => {
                if let Some(p) = o.remove("picks") {
                    return list(p);
                }
                let Some(Value::Array(scenes)) = o.remove("scenes") else {
                    return Err(bad(
                        "expected a list of picks, {\"picks\": [...]} or `results --json` output \
                         (with `scenes`)"
                            .into(),
                    ));
                };
                let steps = o
                    .get("batch")
                    .and_then(|b| b.get("steps"))
                    .and_then(Value::as_u64)
                    .map_or(DEFAULT_STEPS, |s| s as usize);
                let mut out = Vec::new();
                for (i, s) in scenes.iter().enumerate() {
                    let Some(index) = s
                        .get("critical")
                        .and_then(|c| c.get("index"))
                        .and_then(Value::as_u64)
                    else {
                        continue;
                    };
                    let field = |name: &str| {
                        s.get(name).and_then(Value::as_u64).ok_or_else(|| {
                            bad(format!("scenes[{i}].{name}: missing or not a number"))
                        })
                    };
                    let agents = s
                        .get("agents")
                        .and_then(Value::as_array)
                        .ok_or_else(|| bad(format!("scenes[{i}].agents: missing or not a list")))?
                        .iter()
                        .map(|a| a.as_u64().map(TrackId))
                        .collect::<Option<Vec<_>>>()
                        .ok_or_else(|| bad(format!("scenes[{i}].agents: not track ids")))?;
                    out.push(CriticalPick {
                        scene: field("scene_index")? as usize,
                        start_frame: field("start_frame")? as usize,
                        steps,
                        agents,
                        m: None,
                        combination: index,
                    });
                }
                Ok(out)
            }
            _ => Err(bad("expected a JSON list or object".into())),
        }
    }

    /// Reads picks from a JSON file ([`CriticalPick::parse_json`]).
    pub fn load(path: &std::path::Path) -> Result<Vec<CriticalPick>, PickError> {
        let text = std::fs::read_to_string(path).map_err(|e| PickError::Parse {
            origin: path.display().to_string(),
            message: format!("expected a JSON file of critical picks: {e}"),
        })?;
        Self::parse_json(&text, &path.display().to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_lists_and_results_json() {
        let picks = CriticalPick::parse_json(
            r#"[{"scene": 2, "start_frame": 30, "m": 3, "combination": 5},
                {"scene": 0, "start_frame": 12, "steps": 20, "agents": [7, 9], "combination": 1}]"#,
            "t",
        )
        .expect("list");
        assert_eq!(picks[0].steps, DEFAULT_STEPS);
        assert_eq!(picks[0].m, Some(3));
        assert_eq!(picks[1].agents, vec![TrackId(7), TrackId(9)]);
        let wrapped = CriticalPick::parse_json(
            &format!(
                "{{\"picks\": {}}}",
                serde_json::to_string(&picks).expect("json")
            ),
            "t",
        )
        .expect("object");
        assert_eq!(wrapped, picks);
        let results = r#"{"batch": {"steps": 30, "agents": 2},
            "scenes": [
              {"scene_index": 0, "start_frame": 40, "agents": [3, 4],
               "critical": {"index": 2, "cost": 1.0}},
              {"scene_index": 0, "start_frame": 50, "agents": [3], "critical": null}]}"#;
        let r = CriticalPick::parse_json(results, "results.json").expect("results");
        assert_eq!(
            r,
            vec![CriticalPick {
                scene: 0,
                start_frame: 40,
                steps: 30,
                agents: vec![TrackId(3), TrackId(4)],
                m: None,
                combination: 2
            }]
        );
        let e = CriticalPick::parse_json(r#"[{"scene": 1, "start": 3}]"#, "bad.json")
            .expect_err("unknown field");
        assert!(
            e.to_string().contains("bad.json") && e.to_string().contains("pick 0"),
            "{e}"
        );
    }
}
