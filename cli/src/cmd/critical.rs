//! `drfsearch critical`: the exhaustive 2^M search of many windows of a dataset against one
//! policy, in process, written as critical picks (`drfsearch eval --critical`, `drfsearch
//! augment` read them) and a per-window report of the critical cost and accidents.
//!
//! Windows run in parallel, one policy replica per thread (a trained policy's own forward pass
//! stays single-threaded); each window's combinations are one
//! [`drfsearch_sim::search::run_shard`] call, so its outcome is exactly `drfsearch search`'s.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use drfsearch_sim::augment::CriticalPick;
use drfsearch_sim::rollout::EgoPolicy;
use drfsearch_sim::scenario::ScenarioConfig;
use drfsearch_sim::scene::Scene;
use drfsearch_sim::search::report::{CriticalSummary, Report, ReportRow};
use drfsearch_sim::search::windows::{WindowOutcome, WindowSpec, search_windows};
use drfsearch_worker::policy::table::{FUTURE, HISTORY};

use crate::cmd::search::SearchArgs;
use crate::cmd::submit::{IndexList, parse_list};
use crate::common::{EgoArgs, Steps, table};
use crate::progress::Progress;

/// `drfsearch critical`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Lyft-format zarr dataset (default: the real sample).
    #[arg(long, env = "DRFSEARCH_DATA")]
    pub data: Option<PathBuf>,
    /// Scene indices: a list and/or ranges, e.g. `0-99` or `0,2,5-7` (default: every scene).
    #[arg(long, value_parser = parse_list, env = "DRFSEARCH_SCENES")]
    pub scenes: Option<IndexList>,
    /// A window every N frames of each scene, from frame --history on (default: --steps, so
    /// windows do not overlap).
    #[arg(long, env = "DRFSEARCH_START_EVERY", conflicts_with = "starts")]
    pub start_every: Option<usize>,
    /// Explicit start frames in every scene, e.g. `10,60,110` (starts a scene is too short
    /// for are skipped and counted).
    #[arg(long, value_parser = parse_list, env = "DRFSEARCH_STARTS")]
    pub starts: Option<IndexList>,
    #[command(flatten)]
    pub steps: Steps,
    /// Logged frames the scene must have before a window's start (10 lets `augment --history
    /// 10` cut demonstrations from the picks). The searched window itself keeps 3, as `search`
    /// and `eval --critical` do.
    #[arg(long, default_value_t = 3, env = "DRFSEARCH_HISTORY")]
    pub history: usize,
    #[command(flatten)]
    pub search: SearchArgs,
    #[command(flatten)]
    pub ego: EgoArgs,
    /// Where to write the critical picks (JSON: the dataset with its fingerprint, the policy
    /// and the list of picks; written to a temporary file, then renamed).
    #[arg(long, env = "DRFSEARCH_PICKS_OUT", value_name = "PICKS.json")]
    pub out: PathBuf,
    /// Also write the per-window report (critical cost, accidents, skipped windows) as JSON.
    #[arg(long, env = "DRFSEARCH_REPORT")]
    pub report: Option<PathBuf>,
    /// Only write picks whose critical unroll has an accident.
    #[arg(long, env = "DRFSEARCH_ACCIDENTS_ONLY")]
    pub accidents_only: bool,
    /// Search at most this many windows, in scene then start order (0 = all).
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_MAX_WINDOWS")]
    pub max_windows: usize,
    /// Print the report as JSON on stdout instead of the summary.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

/// The start frames of a scene's windows, and how many requested starts it is too short for.
fn starts_in(scene: &Scene, args: &Args) -> (Vec<usize>, usize) {
    let frames = scene.frames.len();
    let fits = |s: usize| s >= args.history && s + args.steps.count() + FUTURE < frames;
    match &args.starts {
        Some(list) => {
            let all: Vec<usize> = list.0.iter().map(|&s| s as usize).collect();
            let ok: Vec<usize> = all.iter().copied().filter(|&s| fits(s)).collect();
            let bad = all.len() - ok.len();
            (ok, bad)
        }
        None => {
            let every = args.start_every.unwrap_or(args.steps.count()).max(1);
            let ok = (args.history..frames)
                .step_by(every)
                .filter(|&s| fits(s))
                .collect();
            (ok, 0)
        }
    }
}

fn load_scenes(path: &Path, which: Option<&IndexList>) -> anyhow::Result<Vec<Scene>> {
    let ds = crate::dataset::open("--data", path)?;
    let n = ds.num_scenes();
    let indices: Vec<usize> = match which {
        Some(list) => list.0.iter().map(|&i| i as usize).collect(),
        None => (0..n).collect(),
    };
    indices
        .into_iter()
        .map(|i| {
            anyhow::ensure!(
                i < n,
                "--scenes: scene {i} is not in {} ({n} scenes)",
                path.display()
            );
            ds.load_scene(i)
                .with_context(|| format!("{}: loading scene {i}", path.display()))
        })
        .collect()
}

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
    let path = crate::dataset::dataset_or_default(args.data.as_deref())?;
    crate::dataset::open("--data", &path)?;
    let sha256 = drfsearch_sim::zarr::fingerprint(&path)?;
    let scenes = load_scenes(&path, args.scenes.as_ref())?;
    let mut specs = Vec::new();
    let mut out_of_scene = 0;
    for scene in &scenes {
        let (starts, bad) = starts_in(scene, &args);
        out_of_scene += bad;
        specs.extend(starts.into_iter().map(|start_frame| WindowSpec {
            scene,
            window: ScenarioConfig {
                start_frame,
                steps: args.steps.count(),
                // What `search`, default batches and `eval --critical` keep, so a pick replays bit
                // for bit there (a DRF agent's speed limit reads every kept frame).
                history: HISTORY,
                future: FUTURE,
            },
        }));
    }
    if args.max_windows > 0 {
        specs.truncate(args.max_windows);
    }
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
        .map(|_| args.ego.load())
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
        print_summary(&report, &args);
    }
    Ok(())
}

/// Windows listed in the summary table (the most critical first).
const LISTED: usize = 20;

fn print_summary(r: &Report, args: &Args) {
    let mut hits: Vec<(&ReportRow, &CriticalSummary)> = r
        .rows
        .iter()
        .filter_map(|row| row.critical.as_ref().map(|c| (row, c)))
        .filter(|(_, c)| c.accidents > 0)
        .collect();
    hits.sort_by(|a, b| a.1.cost.total_cmp(&b.1.cost));
    if !hits.is_empty() {
        let mut t = table(&[
            "scene",
            "start",
            "combination",
            "J",
            "accidents",
            "fails",
            "combinations with accidents",
        ]);
        for (row, c) in hits.iter().take(LISTED) {
            t.add_row(vec![
                row.scene.to_string(),
                row.start_frame.to_string(),
                c.combination.to_string(),
                format!("{:.2}", c.cost),
                c.accidents.to_string(),
                c.failures.join(" "),
                format!("{}/{}", c.combinations_with_accidents, c.combinations),
            ]);
        }
        println!("{t}");
        if hits.len() > LISTED {
            println!(
                "({} more windows with an accident in the report)",
                hits.len() - LISTED
            );
        }
    }
    println!(
        "{} windows of {} steps against {} (M = {}): {} searched, {} skipped ({}){}; {} \
         critical picks with an accident; {:.1} s ({:.2} windows/s)",
        r.windows,
        r.steps,
        r.ego,
        r.agents,
        r.searched,
        r.skipped,
        if args.search.allow_fewer {
            "no candidate agent".to_string()
        } else {
            format!("fewer than {} candidate agents", r.agents)
        },
        if r.out_of_scene > 0 {
            format!(", {} starts outside their scene", r.out_of_scene)
        } else {
            String::new()
        },
        r.with_accidents,
        r.seconds,
        r.windows as f64 / r.seconds.max(1e-9)
    );
    println!(
        "{} picks written to {}",
        r.picks_written,
        args.out.display()
    );
    if let Some(p) = &args.report {
        println!("report written to {}", p.display());
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        args: Args,
    }

    fn args(flags: &[&str]) -> Args {
        let mut argv = vec!["critical", "--out", "p.json"];
        argv.extend_from_slice(flags);
        Cli::parse_from(argv).args
    }

    fn scene(frames: usize) -> Scene {
        Scene {
            index: 0,
            host: String::new(),
            frames: (0..frames)
                .map(|t| drfsearch_sim::scene::LoggedFrame {
                    frame_index: t,
                    timestamp_ns: t as i64 * 100_000_000,
                    ego: Default::default(),
                    ego_speed: 0.0,
                    agents: Vec::new(),
                })
                .collect(),
        }
    }

    /// Windows need `history` frames before the start and `steps + 10` after it.
    #[test]
    fn starts_fit_history_and_future() {
        let s = scene(100);
        let every = args(&["--steps", "40", "--start-every", "20"]);
        assert_eq!(starts_in(&s, &every), (vec![3, 23, 43], 0));
        assert_eq!(
            starts_in(&s, &args(&["--steps", "20"])).0,
            vec![3, 23, 43, 63]
        );
        let list = args(&["--steps", "40", "--starts", "0,2-4,49,50", "--history", "3"]);
        assert_eq!(starts_in(&s, &list), (vec![3, 4, 49], 3));
    }
}
