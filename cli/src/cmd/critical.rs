//! `drfsearch critical`: the exhaustive 2^M search of many windows of a dataset against one
//! policy, in process, written as critical picks (`drfsearch eval --critical`, `drfsearch
//! augment` read them) and a per-window report of the critical cost and accidents.
//!
//! Windows run in parallel, one policy replica per thread (a trained policy's own forward pass
//! stays single-threaded); each window's combinations are one
//! [`drfsearch_sim::search::run_shard`] call, so its outcome is exactly `drfsearch search`'s.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use drfsearch_sim::augment::CriticalPick;
use drfsearch_sim::rollout::EgoPolicy;
use drfsearch_sim::search::report::{Report, ReportRow};
use drfsearch_sim::search::windows::{WindowOutcome, search_windows};
use drfsearch_worker::policy::table::FUTURE;

use crate::progress::Progress;

pub use drfsearch_worker::policy::options::CriticalArgs as Args;

/// Writes `bytes` to `path` atomically ([`drfsearch_sim::files::write_atomic`]).
fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    drfsearch_sim::files::write_atomic(path, bytes)
        .with_context(|| format!("writing {}", path.display()))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.steps.count() > 0,
        "--steps must be at least 1 (--frames at least 2)"
    );
    anyhow::ensure!(
        args.start_every != Some(0),
        "--start-every must be at least 1"
    );
    let cfg = args.search.config();
    cfg.selection.validate().context("search flags")?;
    let path = drfsearch_sim::dataset::dataset_or_default(args.data.as_deref())?;
    drfsearch_sim::dataset::open("--data", &path)?;
    let sha256 = drfsearch_sim::zarr::fingerprint(&path)?;
    let which = args.scene_indices();
    let scenes = drfsearch_sim::dataset::load_scenes("--scenes", &path, which.as_deref())?;
    let plan = args.plan();
    let (specs, out_of_scene) = plan.specs(&scenes);
    anyhow::ensure!(
        !specs.is_empty(),
        "{}: no window of {} steps with {} history frames and {FUTURE} after fits the chosen \
         scenes and starts ({out_of_scene} starts too close to a scene's end)",
        path.display(),
        args.steps.count(),
        args.history
    );
    let threads = match args.search.threads {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => n,
    }
    .min(specs.len());
    let replicas: Vec<Box<dyn EgoPolicy>> = (0..threads)
        .map(|_| Ok(args.ego.load()?))
        .collect::<anyhow::Result<_>>()?;
    let policies: Vec<&dyn EgoPolicy> = replicas.iter().map(|p| p.as_ref()).collect();
    let ego = policies[0].name();
    let pb = Progress::bar(specs.len() as u64, "windows");
    let t0 = Instant::now();
    let outcomes = search_windows(&specs, &cfg, &policies, &|_| pb.inc(1))?;
    let seconds = t0.elapsed().as_secs_f64();
    pb.finish_and_clear();

    let has_accident =
        |o: &WindowOutcome| o.searched().is_some_and(|s| s.critical.terms.accidents > 0);
    let picks: Vec<CriticalPick> = outcomes
        .iter()
        .filter(|o| !args.accidents_only || has_accident(o))
        .filter_map(WindowOutcome::pick)
        .collect();
    // The picks with where they come from: `export` checks the dataset against the
    // fingerprint and the policy against the name before replaying them.
    let document = serde_json::json!({
        "dataset": {"path": path.display().to_string(), "sha256": sha256},
        "policy": ego,
        "picks": picks,
    });
    write_atomic(&args.out, &serde_json::to_vec_pretty(&document)?)?;
    let searched = outcomes.iter().filter(|o| o.searched().is_some()).count();
    let report = Report {
        dataset: path.display().to_string(),
        ego,
        agents: args.search.agents,
        steps: args.steps.count(),
        windows: outcomes.len(),
        searched,
        skipped: outcomes.len() - searched,
        out_of_scene,
        with_accidents: outcomes.iter().filter(|o| has_accident(o)).count(),
        picks_written: picks.len(),
        seconds,
        rows: outcomes.iter().map(ReportRow::of).collect(),
    };
    if let Some(r) = &args.report {
        write_atomic(r, &serde_json::to_vec_pretty(&report)?)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let mut text = String::new();
        drfsearch_harness::report::critical(
            &mut text,
            &report,
            args.search.allow_fewer,
            &args.out,
            args.report.as_deref(),
        )?;
        print!("{text}");
    }
    Ok(())
}
