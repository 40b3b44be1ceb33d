//! `drfsearch eval`: closed-loop evaluation of one or two policies. Without `--critical`, the
//! seed paper's Table 1 on log-replay windows of a dataset; with `--critical PICKS.json`, its
//! Table 2 on critical scenarios and their log-replay counterparts, and with `--compare` the
//! windows on which the two policies disagree with exact McNemar p-values.

use std::path::Path;

use crate::progress::Progress;
use drfsearch_harness::report;
use drfsearch_sim::rollout::EgoPolicy;
use drfsearch_worker::policy::eval::evaluate_policy_with;
use drfsearch_worker::policy::table::{Table2, evaluate_windows_with};

pub use drfsearch_worker::policy::options::EvalArgs as Args;

pub fn run(args: Args) -> anyhow::Result<()> {
    let path = drfsearch_sim::dataset::dataset_or_default(args.data.as_deref())?;
    match &args.critical {
        Some(picks) => run_table2(&args, &path, picks),
        None => run_table1(&args, &path),
    }
}

fn run_table1(args: &Args, path: &Path) -> anyhow::Result<()> {
    let scenarios = args.table1_scenarios(path)?;
    let mut columns = Vec::new();
    for p in args.policies()? {
        let pb = Progress::bar(scenarios.len() as u64, &format!("{} log replay", p.name()));
        let s = evaluate_policy_with(
            &p,
            &scenarios,
            &args.metrics_config(),
            args.batch,
            &mut |n| pb.inc(n as u64),
        )?;
        pb.finish_and_clear();
        columns.push((p.name(), s));
    }
    if args.json {
        let out: Vec<_> = columns
            .iter()
            .map(|(n, s)| serde_json::json!({ "policy": n, "summary": s }))
            .collect();
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "{} log-replay scenarios of {} steps from {}",
        scenarios.len(),
        args.steps.count(),
        path.display()
    );
    let mut text = String::new();
    report::table1(&mut text, &columns)?;
    print!("{text}");
    Ok(())
}

fn run_table2(args: &Args, data: &Path, picks: &Path) -> anyhow::Result<()> {
    let windows = args.table2_windows(data, picks)?;
    let cfg = args.table_config();
    let mut outcomes = Vec::new();
    for p in args.policies()? {
        let pb = Progress::bar(
            2 * windows.len() as u64,
            &format!("{} log replay and critical", p.name()),
        );
        let o = evaluate_windows_with(&p, &windows, &cfg, &mut |n| pb.inc(n as u64))?;
        pb.finish_and_clear();
        outcomes.push(o);
    }
    let t = Table2::new(&windows, &outcomes);
    if args.json {
        let out = serde_json::json!({
            "picks": picks.display().to_string(),
            "dataset": data.display().to_string(),
            "table": t,
            "policies": outcomes,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "{} critical scenarios from {} on {}",
        windows.len(),
        picks.display(),
        data.display()
    );
    let mut text = String::new();
    report::table2(&mut text, &t)?;
    if let Some(c) = &t.comparison {
        report::comparison(&mut text, c, args.show_ids)?;
    }
    print!("{text}");
    Ok(())
}
