//! Critical picks read for export, with where each comes from, checked against the dataset
//! and the ego they are unrolled with, and unrolled exactly as the search unrolled them
//! (`drfsearch export`): `critical`'s document names one dataset (with its fingerprint) and
//! policy for all its picks, `results --json` a dataset per scene and the batch's policy, a
//! bare list nothing.

use std::path::{Path, PathBuf};

use drfsearch_sim::augment::{CriticalPick, PickError};
use drfsearch_sim::rollout::EgoPolicy;
use drfsearch_sim::scenario::ScenarioConfig;
use drfsearch_sim::search::{SearchConfig, SearchError, SelectionConfig, unroll_combination};
use drfsearch_sim::source::{SceneSource, SourceError};
use drfsearch_sim::zarr::ZarrDataset;
use serde_json::Value;

use crate::{ExportError, Exported, Provenance};

/// Why picks cannot be exported; each names the picks file, the pick or the dataset.
#[derive(Debug, thiserror::Error)]
pub enum PicksError {
    #[error(transparent)]
    Pick(#[from] PickError),
    #[error("{origin}")]
    Json {
        origin: String,
        source: serde_json::Error,
    },
    #[error("{origin}: {picks} picks but {scenes} scenes with a critical pick")]
    Count {
        origin: String,
        picks: usize,
        scenes: usize,
    },
    #[error(
        "{}: the picks come from several datasets ({} and {}): export them with --data \
         and --only, one dataset at a time",
        file.display(), first.display(), other.display()
    )]
    SeveralDatasets {
        file: PathBuf,
        first: PathBuf,
        other: PathBuf,
    },
    #[error(
        "--data {}: not the dataset the picks name (its fingerprint is {sha256}; {origin} was \
         searched on {named} with fingerprint {recorded})",
        path.display()
    )]
    Fingerprint {
        path: PathBuf,
        sha256: String,
        origin: String,
        named: String,
        recorded: String,
    },
    #[error(
        "{origin}: the picks were searched against `{recorded}`, this export would unroll \
         `{name}` (a different ego gives a different unroll): pass --policy with its \
         checkpoint, or --ego"
    )]
    Policy {
        origin: String,
        recorded: String,
        name: String,
    },
    #[error("{}: loading scene {scene}", path.display())]
    Scene {
        path: PathBuf,
        scene: usize,
        source: SourceError,
    },
    #[error("{origin}: pick {index}")]
    Resolve {
        origin: String,
        index: usize,
        source: PickError,
    },
    #[error(transparent)]
    Search(#[from] SearchError),
    #[error(transparent)]
    Export(#[from] ExportError),
}

/// What a picks file says about where its picks come from.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Origin {
    /// The dataset path the file names.
    pub dataset: Option<PathBuf>,
    /// The dataset's fingerprint (`critical` records it).
    pub sha256: Option<String>,
    /// The policy the picks were searched against.
    pub policy: Option<String>,
}

/// The picks of `text` and, for each, where it comes from: `critical`'s document names one
/// dataset (with its fingerprint) and policy for all, `results --json` a dataset per scene and
/// the batch's policy, a bare list nothing.
pub fn read_picks(text: &str, origin: &str) -> Result<Vec<(CriticalPick, Origin)>, PicksError> {
    let picks = CriticalPick::parse_json(text, origin)?;
    let doc: Value = serde_json::from_str(text).map_err(|source| PicksError::Json {
        origin: origin.to_string(),
        source,
    })?;
    let str_at = |v: &Value, path: &[&str]| -> Option<String> {
        path.iter()
            .try_fold(v, |v, k| v.get(k))
            .and_then(Value::as_str)
            .map(str::to_string)
    };
    let origins: Vec<Origin> = if doc.get("picks").is_some() {
        let o = Origin {
            dataset: str_at(&doc, &["dataset", "path"]).map(PathBuf::from),
            sha256: str_at(&doc, &["dataset", "sha256"]),
            policy: str_at(&doc, &["policy"]),
        };
        vec![o; picks.len()]
    } else if let Some(scenes) = doc.get("scenes").and_then(Value::as_array) {
        let policy = str_at(&doc, &["batch", "policy_version"]);
        scenes
            .iter()
            .filter(|s| s.get("critical").and_then(|c| c.get("index")).is_some())
            .map(|s| Origin {
                dataset: str_at(s, &["dataset_path"])
                    .filter(|p| !p.is_empty())
                    .map(PathBuf::from),
                sha256: None,
                policy: policy.clone(),
            })
            .collect()
    } else {
        vec![Origin::default(); picks.len()]
    };
    if origins.len() != picks.len() {
        return Err(PicksError::Count {
            origin: origin.to_string(),
            picks: picks.len(),
            scenes: origins.len(),
        });
    }
    Ok(picks.into_iter().zip(origins).collect())
}

/// Whether the policy `name` (as a loaded policy names itself) is the one `recorded` (a
/// picks file's policy: a policy's own name, or a coordinator's `il-<manifest version>`).
pub fn same_policy(recorded: &str, name: &str) -> bool {
    recorded == name
        || recorded
            .strip_prefix("il-")
            .is_some_and(|v| name.starts_with("il-") && name.ends_with(&format!(":{v}")))
}

/// The dataset the picks name, when they name one (all the same one); `file` is the picks
/// file, for the error.
pub fn named_dataset(
    file: &Path,
    picks: &[(CriticalPick, Origin)],
) -> Result<Option<PathBuf>, PicksError> {
    let named: Vec<&PathBuf> = picks
        .iter()
        .filter_map(|(_, o)| o.dataset.as_ref())
        .collect();
    let Some(first) = named.first() else {
        return Ok(None);
    };
    if let Some(other) = named.iter().find(|p| p != &first) {
        return Err(PicksError::SeveralDatasets {
            file: file.to_path_buf(),
            first: first.to_path_buf(),
            other: other.to_path_buf(),
        });
    }
    Ok(Some((*first).clone()))
}

/// Checks that the dataset at `path` (fingerprint `sha256`) and the ego named `name` are the
/// ones the picks of `origin` were searched with, when the file says.
pub fn check_origin(
    picks: &[(CriticalPick, Origin)],
    origin: &str,
    path: &Path,
    sha256: &str,
    name: &str,
) -> Result<(), PicksError> {
    if let Some((_, o)) = picks
        .iter()
        .find(|(_, o)| o.sha256.as_ref().is_some_and(|s| s != sha256))
    {
        return Err(PicksError::Fingerprint {
            path: path.to_path_buf(),
            sha256: sha256.to_string(),
            origin: origin.to_string(),
            named: o
                .dataset
                .as_ref()
                .map_or("?".to_string(), |p| p.display().to_string()),
            recorded: o.sha256.clone().unwrap_or_default(),
        });
    }
    if let Some(recorded) = picks
        .iter()
        .find_map(|(_, o)| o.policy.as_deref().filter(|r| !same_policy(r, name)))
    {
        return Err(PicksError::Policy {
            origin: origin.to_string(),
            recorded: recorded.to_string(),
            name: name.to_string(),
        });
    }
    Ok(())
}

/// Where the exported unrolls come from and what they record beside each pick.
#[derive(Debug, Clone)]
pub struct Unrolls<'a> {
    /// The picks file, as errors name it.
    pub origin: &'a str,
    pub dataset: &'a Path,
    pub dataset_sha256: &'a str,
    pub ego_trajectory: crate::EgoTrajectory,
    pub project_version: &'a str,
    pub created: &'a str,
}

/// Resolves every pick against its scene first (the window exactly as the search cut it, so
/// the unroll is the pick's), then unrolls each with `policy`; `on_pick` after each unroll.
pub fn unroll_picks(
    picks: &[(CriticalPick, Origin)],
    u: &Unrolls<'_>,
    policy: &dyn EgoPolicy,
    on_pick: &mut dyn FnMut(),
) -> Result<Vec<Exported>, PicksError> {
    let window = ScenarioConfig::default();
    let key = u.dataset.display().to_string();
    let mut source = SceneSource::default();
    let resolved = picks
        .iter()
        .enumerate()
        .map(|(index, (p, _))| {
            let scene = source
                .scene_in(&key, p.scene as u32, || ZarrDataset::open(u.dataset))
                .map_err(|source| PicksError::Scene {
                    path: u.dataset.to_path_buf(),
                    scene: p.scene,
                    source,
                })?;
            p.resolve(
                scene,
                window.history,
                window.future,
                &SelectionConfig::default(),
            )
            .map_err(|source| PicksError::Resolve {
                origin: u.origin.to_string(),
                index,
                source,
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let cfg = SearchConfig::default();
    let name = policy.name();
    let mut exports = Vec::with_capacity(picks.len());
    for ((p, _), r) in picks.iter().zip(&resolved) {
        let rollout = unroll_combination(&r.scenario, &r.agents, &cfg, policy, p.combination)?;
        exports.push(Exported::new(
            &r.scenario,
            &rollout,
            Provenance {
                dataset: u.dataset.display().to_string(),
                dataset_sha256: u.dataset_sha256.to_string(),
                scene: p.scene,
                start_frame: p.start_frame,
                steps: p.steps,
                agents: r.agents.clone(),
                combination: p.combination,
                policy: name.clone(),
                ego_trajectory: u.ego_trajectory,
                project_version: u.project_version.to_string(),
                created: u.created.to_string(),
            },
        )?);
        on_pick();
    }
    Ok(exports)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_origin_of_picks_is_read_from_each_kind_of_file() {
        let critical = r#"{"dataset": {"path": "/d/train.zarr", "sha256": "ab"}, "policy": "replay",
            "picks": [{"scene": 0, "start_frame": 10, "agents": [3], "combination": 1}]}"#;
        let p = read_picks(critical, "c.json").expect("critical");
        assert_eq!(p.len(), 1);
        assert_eq!(
            p[0].1,
            Origin {
                dataset: Some(PathBuf::from("/d/train.zarr")),
                sha256: Some("ab".into()),
                policy: Some("replay".into()),
            }
        );
        let results = r#"{"batch": {"steps": 30, "policy_version": "il-49ff"},
            "scenes": [
              {"scene_index": 0, "start_frame": 40, "agents": [3, 4], "dataset_path": "/a.zarr",
               "critical": {"index": 2, "cost": 1.0}},
              {"scene_index": 0, "start_frame": 50, "agents": [3], "dataset_path": "/b.zarr",
               "critical": null},
              {"scene_index": 1, "start_frame": 60, "agents": [5], "dataset_path": "/c.zarr",
               "critical": {"index": 1, "cost": 2.0}}]}"#;
        let r = read_picks(results, "r.json").expect("results");
        let origins: Vec<_> = r
            .iter()
            .map(|(p, o)| (p.start_frame, o.dataset.clone()))
            .collect();
        assert_eq!(
            origins,
            [
                (40, Some(PathBuf::from("/a.zarr"))),
                (60, Some(PathBuf::from("/c.zarr")))
            ]
        );
        assert_eq!(r[0].1.policy.as_deref(), Some("il-49ff"));
        let list = r#"[{"scene": 0, "start_frame": 10, "m": 2, "combination": 3}]"#;
        assert_eq!(
            read_picks(list, "l.json").expect("list")[0].1,
            Origin::default()
        );
    }

    #[test]
    fn a_coordinator_version_names_the_checkpoint_it_was_published_from() {
        assert!(same_policy("replay", "replay"));
        assert!(same_policy(
            "il-49ff2d24f5e740af",
            "il-spline:49ff2d24f5e740af"
        ));
        assert!(!same_policy("il-49ff2d24f5e740af", "il-spline:0000"));
        assert!(!same_policy("replay", "stop"));
    }
}
