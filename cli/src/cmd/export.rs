//! `drfsearch export`: critical picks as OpenSCENARIO XML 1.2 or ScenarioNet scenarios, for
//! replay in other simulators.
//!
//! Every input is resolved and checked before anything is unrolled: the output (refused when
//! it exists, without `--overwrite`), the picks, the dataset (by default the one the picks file
//! names; its fingerprint must be the one `critical` recorded), the ego policy (the one the
//! picks were searched against, when the file says) and every pick's window, agents and
//! combination. Then each pick is unrolled as the search unrolled it and
//! [`drfsearch_export::write_exports`] writes the files and the index, all or nothing.

use std::path::PathBuf;

use anyhow::Context;
use drfsearch_export::{EgoTrajectory, Exported, Format, Provenance};
use drfsearch_sim::augment::CriticalPick;
use drfsearch_sim::scenario::ScenarioConfig;
use drfsearch_sim::search::{SearchConfig, SelectionConfig, unroll_combination};
use drfsearch_sim::source::SceneSource;
use drfsearch_sim::zarr::ZarrDataset;
use serde_json::Value;

use crate::cmd::submit::{IndexList, parse_list};
use crate::common::EgoArgs;
use crate::progress::Progress;

/// `drfsearch export`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Critical picks as JSON: `drfsearch critical`'s output (which names the dataset with its
    /// fingerprint and the policy), `drfsearch results --json` output, or a list of picks.
    #[arg(long, env = "DRFSEARCH_PICKS", value_name = "PICKS.json")]
    pub picks: PathBuf,
    /// Export only these picks, by position in the file from 0 (e.g. `0` or `0,3-5`; default:
    /// every pick).
    #[arg(long, value_parser = parse_list, env = "DRFSEARCH_EXPORT_ONLY")]
    pub only: Option<IndexList>,
    /// The Lyft-format dataset the picks come from (default: the one the picks file names,
    /// else the real sample).
    #[arg(long, env = "DRFSEARCH_DATA")]
    pub data: Option<PathBuf>,
    /// `xosc` (OpenSCENARIO XML 1.2) or `scenarionet` (ScenarioNet's pickled scenario
    /// description, a folder MetaDrive's ScenarioEnv opens).
    #[arg(long, env = "DRFSEARCH_EXPORT_FORMAT")]
    pub format: Format,
    /// The ego trajectory in the export: `simulated` (the policy's, as unrolled against the
    /// critical traffic) or `logged`.
    #[arg(long, default_value = "simulated", env = "DRFSEARCH_EGO_TRAJECTORY")]
    pub ego_trajectory: EgoTrajectory,
    #[command(flatten)]
    pub ego: EgoArgs,
    /// Output folder: one file per pick and `index.json` (written beside it, then renamed).
    #[arg(long, env = "DRFSEARCH_EXPORT_OUT")]
    pub out: PathBuf,
    /// Replace an existing output folder.
    #[arg(long, env = "DRFSEARCH_OVERWRITE")]
    pub overwrite: bool,
    /// Print the index as JSON on stdout.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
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
pub fn read_picks(text: &str, origin: &str) -> anyhow::Result<Vec<(CriticalPick, Origin)>> {
    let picks = CriticalPick::parse_json(text, origin)?;
    let doc: Value = serde_json::from_str(text).with_context(|| origin.to_string())?;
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
    anyhow::ensure!(
        origins.len() == picks.len(),
        "{origin}: {} picks but {} scenes with a critical pick",
        picks.len(),
        origins.len()
    );
    Ok(picks.into_iter().zip(origins).collect())
}

/// Whether the policy `name` (as a loaded policy names itself) is the one `recorded` (a
/// picks file's policy: a policy's own name, or a coordinator's `il-<manifest version>`).
fn same_policy(recorded: &str, name: &str) -> bool {
    recorded == name
        || recorded
            .strip_prefix("il-")
            .is_some_and(|v| name.starts_with("il-") && name.ends_with(&format!(":{v}")))
}

/// The dataset to unroll the picks on: `--data`, else the one the picks name, else the sample.
fn dataset_path(args: &Args, picks: &[(CriticalPick, Origin)]) -> anyhow::Result<PathBuf> {
    if let Some(p) = &args.data {
        return Ok(p.clone());
    }
    let named: Vec<&PathBuf> = picks
        .iter()
        .filter_map(|(_, o)| o.dataset.as_ref())
        .collect();
    match named.first() {
        Some(first) => {
            anyhow::ensure!(
                named.iter().all(|p| p == first),
                "{}: the picks come from several datasets ({} and {}): export them with --data \
                 and --only, one dataset at a time",
                args.picks.display(),
                first.display(),
                named
                    .iter()
                    .find(|p| p != &first)
                    .map_or(String::new(), |p| p.display().to_string())
            );
            Ok((*first).clone())
        }
        None => Ok(crate::dataset::dataset_or_default(None)?),
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    // Every input is checked before anything is unrolled.
    drfsearch_export::files::check_output(&args.out, args.overwrite)?;
    let text = std::fs::read_to_string(&args.picks).map_err(|e| {
        anyhow::anyhow!(
            "--picks {}: expected a JSON file of critical picks: {e}",
            args.picks.display()
        )
    })?;
    let origin = args.picks.display().to_string();
    let mut picks = read_picks(&text, &origin)?;
    if let Some(only) = &args.only {
        let n = picks.len();
        if let Some(bad) = only.0.iter().find(|&&i| i as usize >= n) {
            anyhow::bail!(
                "--only {bad}: {origin} has {n} picks (0-{})",
                n.saturating_sub(1)
            );
        }
        picks = only.0.iter().map(|&i| picks[i as usize].clone()).collect();
    }
    anyhow::ensure!(!picks.is_empty(), "{origin}: no critical picks to export");
    let path = dataset_path(&args, &picks)?;
    let dataset = crate::dataset::open("--data", &path)?;
    let sha256 = drfsearch_sim::zarr::fingerprint(&path)?;
    if let Some((_, o)) = picks
        .iter()
        .find(|(_, o)| o.sha256.as_ref().is_some_and(|s| *s != sha256))
    {
        anyhow::bail!(
            "--data {}: not the dataset the picks name (its fingerprint is {sha256}; {origin} was \
             searched on {} with fingerprint {})",
            path.display(),
            o.dataset
                .as_ref()
                .map_or("?".to_string(), |p| p.display().to_string()),
            o.sha256.as_deref().unwrap_or_default()
        );
    }
    let policy = args.ego.load()?;
    let name = policy.name();
    if let Some(recorded) = picks
        .iter()
        .find_map(|(_, o)| o.policy.as_deref().filter(|r| !same_policy(r, &name)))
    {
        anyhow::bail!(
            "{origin}: the picks were searched against `{recorded}`, this export would unroll \
             `{name}` (a different ego gives a different unroll): pass --policy with its \
             checkpoint, or --ego"
        );
    }
    let scene_indices: Vec<usize> = picks.iter().map(|(p, _)| p.scene).collect();
    crate::dataset::check_scenes("--picks", &dataset, scene_indices.iter().copied())?;
    // The window exactly as the search cut it, so the unroll is the pick's.
    let window = ScenarioConfig::default();
    let key = path.display().to_string();
    let mut source = SceneSource::default();
    let resolved = picks
        .iter()
        .enumerate()
        .map(|(i, (p, _))| {
            let scene = source
                .scene_in(&key, p.scene as u32, || ZarrDataset::open(&path))
                .with_context(|| format!("{}: loading scene {}", path.display(), p.scene))?;
            p.resolve(
                scene,
                window.history,
                window.future,
                &SelectionConfig::default(),
            )
            .with_context(|| format!("{origin}: pick {i}"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;

    let created = created_now();
    let cfg = SearchConfig::default();
    let pb = Progress::bar(picks.len() as u64, "unrolls");
    let mut exports = Vec::with_capacity(picks.len());
    for ((p, _), r) in picks.iter().zip(&resolved) {
        let rollout =
            unroll_combination(&r.scenario, &r.agents, &cfg, policy.as_ref(), p.combination)?;
        exports.push(Exported::new(
            &r.scenario,
            &rollout,
            Provenance {
                dataset: path.display().to_string(),
                dataset_sha256: sha256.clone(),
                scene: p.scene,
                start_frame: p.start_frame,
                steps: p.steps,
                agents: r.agents.clone(),
                combination: p.combination,
                policy: name.clone(),
                ego_trajectory: args.ego_trajectory,
                project_version: env!("CARGO_PKG_VERSION").to_string(),
                created: created.clone(),
            },
        )?);
        pb.inc(1);
    }
    pb.finish_and_clear();
    let index = drfsearch_export::write_exports(&args.out, args.format, &exports, args.overwrite)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&index)?);
    }
    eprintln!(
        "wrote {} {} scenarios ({} entities) and {} to {}",
        index.files.len(),
        args.format,
        index.files.iter().map(|f| f.entities).sum::<usize>(),
        drfsearch_export::files::INDEX,
        args.out.display()
    );
    Ok(())
}

/// Now, as an OpenSCENARIO `dateTime` (UTC, whole seconds).
fn created_now() -> String {
    let now = time::OffsetDateTime::now_utc();
    now.replace_nanosecond(0)
        .unwrap_or(now)
        .format(&time::format_description::well_known::Rfc3339)
        .unwrap_or_else(|_| "1970-01-01T00:00:00Z".to_string())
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
