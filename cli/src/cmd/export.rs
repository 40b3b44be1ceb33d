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

use drfsearch_export::picks::{
    Origin, Unrolls, check_origin, named_dataset, read_picks, unroll_picks,
};
use drfsearch_export::{EgoTrajectory, Format};
use drfsearch_sim::augment::CriticalPick;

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

/// The dataset to unroll the picks on: `--data`, else the one the picks name, else the sample.
fn dataset_path(args: &Args, picks: &[(CriticalPick, Origin)]) -> anyhow::Result<PathBuf> {
    if let Some(p) = &args.data {
        return Ok(p.clone());
    }
    match named_dataset(&args.picks, picks)? {
        Some(p) => Ok(p),
        None => Ok(drfsearch_sim::dataset::dataset_or_default(None)?),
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
    let dataset = drfsearch_sim::dataset::open("--data", &path)?;
    let sha256 = drfsearch_sim::zarr::fingerprint(&path)?;
    let policy = args.ego.load()?;
    check_origin(&picks, &origin, &path, &sha256, &policy.name())?;
    let scene_indices: Vec<usize> = picks.iter().map(|(p, _)| p.scene).collect();
    drfsearch_sim::dataset::check_scenes("--picks", &dataset, scene_indices.iter().copied())?;
    let created = created_now();
    let pb = Progress::bar(picks.len() as u64, "unrolls");
    let unrolls = Unrolls {
        origin: &origin,
        dataset: &path,
        dataset_sha256: &sha256,
        ego_trajectory: args.ego_trajectory,
        project_version: env!("CARGO_PKG_VERSION"),
        created: &created,
    };
    let exports = unroll_picks(&picks, &unrolls, policy.as_ref(), &mut || pb.inc(1))?;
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
