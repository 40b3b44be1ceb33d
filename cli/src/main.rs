//! `drfsearch`: the one binary for everything a person types.
//!
//! Each subcommand lives in its own module under `cmd/` and only wires library calls together;
//! the work itself is in the `drfsearch-sim`, worker and coordinator libraries.

mod cmd;
mod common;
mod progress;

use clap::{Parser, Subcommand};
use tracing_subscriber::EnvFilter;

/// Finds the traffic that breaks a driving policy.
#[derive(Debug, Parser)]
#[command(name = "drfsearch", version, about, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The whole development cycle in one process on loopback: search critical scenarios of a
    /// base policy, fine-tune it there with the DRF-controlled ego as the expert (and a control
    /// without critical data), re-validate on held-out windows, print the seed paper's Table 2
    /// and render one scenario before and after side by side.
    Cycle(cmd::cycle::Args),
    /// Synthesise a dataset, search one scenario and render the critical unroll: a first look
    /// in a few seconds, with nothing to start or download.
    Demo(cmd::demo::Args),
    /// Counts, scenes, frames and agent classes of a Lyft-format dataset.
    Inspect(cmd::inspect::Args),
    /// Unroll one scenario in closed loop and print its metrics and validator verdicts.
    Simulate(cmd::simulate::Args),
    /// The exhaustive 2^M DRF search of one scenario, in process.
    Search(cmd::search::Args),
    /// Render an unroll as a PNG frame or an animated GIF.
    Render(cmd::render::Args),
    /// Train an imitation-learning ego policy in closed loop (offline expert queries).
    Train(cmd::policy::TrainArgs),
    /// Closed-loop evaluation of one or two policies: the seed paper's Table 1 on log-replay
    /// windows, or with `--critical PICKS.json` its Table 2 (critical and log-replay rows,
    /// windows where two policies disagree, exact McNemar p-values).
    Eval(cmd::eval::Args),
    /// Search many windows of a dataset against a policy in process and write their critical
    /// picks (for `eval --critical` and `augment`) and a per-window report.
    Critical(cmd::critical::Args),
    /// Write critical picks as OpenSCENARIO XML 1.2 or ScenarioNet scenarios (one file per
    /// pick and an index) for replay in other simulators.
    Export(cmd::export::Args),
    /// Replay critical picks with the DRF-controlled ego showing a desired behaviour and write
    /// the accepted unrolls as Lyft-format demonstrations (with provenance).
    Augment(cmd::augment::Args),
    /// List the desired behaviours the DRF-controlled ego can show (built-in and from TOML).
    Behaviours(cmd::augment::BehavioursArgs),
    /// Write a seeded synthetic dataset in the Lyft format.
    Synth(cmd::synth::Args),
    /// Run the coordinator: gRPC services on a port, SQLite database, reaper.
    Coordinator(cmd::coordinator::Args),
    /// Copy a coordinator's database consistently while it runs (SQLite `VACUUM INTO` a
    /// temporary file, checked, then renamed over `--out`).
    Backup(cmd::backup::Args),
    /// Run a search worker that pulls shards from a coordinator.
    Worker(cmd::worker::Args),
    /// Ask a server's gRPC health service whether it serves: prints SERVING and exits 0, or
    /// prints one line and exits 1 (for container health checks and scripts).
    Health(cmd::health::Args),
    /// Submit a batch of dataset scenes to a coordinator (`--wait` follows it to the end).
    Submit(cmd::submit::Args),
    /// Follow a batch's progress until it ends.
    Watch(cmd::submit::WatchArgs),
    /// Print a batch's scenes and critical picks, or one scene's combinations.
    Results(cmd::results::Args),
    /// List the coordinator's registered policy versions.
    Policies(cmd::policies::ListArgs),
    /// Verify a trained checkpoint folder and register it with the coordinator as a policy
    /// version (`il-<manifest version>`) that batches can be searched against.
    Publish(cmd::policies::PublishArgs),
    /// Run a trainer that leases training rounds from a coordinator: replays their critical
    /// scenarios with the DRF-controlled ego, fine-tunes the parent and publishes the child.
    Trainer(cmd::trainer::Args),
    /// The seed paper's Table 2 for a retrained version: log-replay and critical rows, parent
    /// and child.
    Table(cmd::rounds::TableArgs),
    /// List the coordinator's training rounds.
    Rounds(cmd::rounds::RoundsArgs),
    /// Make a version's pending augmentation jobs a training round now.
    Retrain(cmd::rounds::RetrainArgs),
    /// Coordinator and N workers in one process on loopback with a local SQLite file;
    /// `--submit` searches a batch and prints its results.
    Up(cmd::up::Args),
    /// Time the same batch with `up` and 1, 2, ... workers and in process (one thread), check
    /// the results are bit-identical, and print the speed-up and overhead ratios.
    BenchUp(cmd::bench_up::Args),
    /// Crash-safety check on loopback: a coordinator and N worker processes search a batch
    /// while workers are SIGKILLed every few seconds and the coordinator is killed and
    /// restarted; then every result is checked stored exactly once and bit-identical to the
    /// in-process search.
    Chaos(cmd::chaos::Args),
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_env("DRFSEARCH_LOG").unwrap_or_else(|_| EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Cycle(a) => cmd::cycle::run(a),
        Command::Demo(a) => cmd::demo::run(a),
        Command::Search(a) => cmd::search::run(a),
        Command::Inspect(a) => cmd::inspect::run(a),
        Command::Simulate(a) => cmd::simulate::run(a),
        Command::Render(a) => cmd::render::run(a),
        Command::Synth(a) => cmd::synth::run(a),
        Command::Augment(a) => cmd::augment::run(a),
        Command::Behaviours(a) => cmd::augment::run_behaviours(a),
        Command::Train(a) => cmd::policy::run_train(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Critical(a) => cmd::critical::run(a),
        Command::Export(a) => cmd::export::run(a),
        Command::Coordinator(a) => cmd::coordinator::run(a),
        Command::Backup(a) => cmd::backup::run(a),
        Command::Worker(a) => cmd::worker::run(a),
        Command::Health(a) => cmd::health::run(a),
        Command::Submit(a) => cmd::submit::run(a),
        Command::Watch(a) => cmd::submit::run_watch(a),
        Command::Results(a) => cmd::results::run(a),
        Command::Policies(a) => cmd::policies::run_list(a),
        Command::Publish(a) => cmd::policies::run_publish(a),
        Command::Up(a) => cmd::up::run(a),
        Command::Trainer(a) => cmd::trainer::run(a),
        Command::Table(a) => cmd::rounds::run_table(a),
        Command::Rounds(a) => cmd::rounds::run_rounds(a),
        Command::Retrain(a) => cmd::rounds::run_retrain(a),
        Command::BenchUp(a) => cmd::bench_up::run(a),
        Command::Chaos(a) => cmd::chaos::run(a),
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// clap checks flag names, short options and env vars of every subcommand for clashes.
    #[test]
    fn every_subcommand_is_well_formed() {
        super::Cli::command().debug_assert();
    }

    /// `--frames N` is l5kit's count (N frames in all) and means N - 1 steps; it excludes
    /// `--steps`, and the default stays 40 steps.
    #[test]
    fn frames_count_like_l5kit_and_exclude_steps() {
        use clap::Parser;
        let steps = |args: &[&str]| match super::Cli::try_parse_from(args).map(|c| c.command) {
            Ok(super::Command::Simulate(a)) => Ok(a.scenario.steps.get()),
            Ok(super::Command::Submit(a)) => Ok(a.batch.steps.get()),
            Ok(other) => panic!("{other:?}"),
            Err(e) => Err(e.kind()),
        };
        assert_eq!(steps(&["drfsearch", "simulate"]), Ok(40));
        assert_eq!(steps(&["drfsearch", "simulate", "--steps", "20"]), Ok(20));
        assert_eq!(steps(&["drfsearch", "simulate", "--frames", "21"]), Ok(20));
        assert_eq!(steps(&["drfsearch", "submit", "--frames", "41"]), Ok(40));
        assert_eq!(
            steps(&["drfsearch", "simulate", "--steps", "20", "--frames", "21"]),
            Err(clap::error::ErrorKind::ArgumentConflict)
        );
        assert_eq!(
            steps(&["drfsearch", "simulate", "--frames", "1"]),
            Err(clap::error::ErrorKind::ValueValidation)
        );
    }

    /// Every flag of every command can also be set from a `DRFSEARCH_*` environment variable
    /// (positional arguments and `--help`/`--version` aside).
    #[test]
    fn every_flag_reads_an_environment_variable() {
        fn walk(cmd: &clap::Command, path: &str, missing: &mut Vec<String>) {
            for arg in cmd.get_arguments() {
                let id = arg.get_id().as_str();
                if arg.is_positional() || matches!(id, "help" | "version") {
                    continue;
                }
                let ok = arg
                    .get_env()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| e.starts_with("DRFSEARCH_"));
                if !ok {
                    missing.push(format!("{path} --{}", arg.get_long().unwrap_or(id)));
                }
            }
            for sub in cmd.get_subcommands() {
                walk(sub, &format!("{path} {}", sub.get_name()), missing);
            }
        }
        let mut missing = Vec::new();
        walk(&super::Cli::command(), "drfsearch", &mut missing);
        assert!(
            missing.is_empty(),
            "flags without an environment variable: {missing:?}"
        );
    }
}

/// The main job end to end on a tiny input: `drfsearch cycle` parses its flags, runs the
/// coordinator, two search workers and a trainer on loopback, and leaves Table 2 and the
/// before/after pictures behind.
#[cfg(test)]
mod cycle_tests {
    use clap::Parser;

    #[test]
    fn a_small_cycle_prints_table_2_and_writes_the_gif() {
        let dir = tempfile::tempdir().expect("tempdir");
        let out = dir.path().join("cycle");
        let args = [
            "drfsearch",
            "cycle",
            "--out",
            out.to_str().expect("utf-8 path"),
            "--synth-scenes",
            "4",
            "--scenes",
            "0-1",
            "--starts",
            "10",
            "--sample-starts",
            "10",
            "--agents",
            "3",
            "--train-iterations",
            "6",
            "--json",
        ];
        let super::Command::Cycle(a) = super::Cli::parse_from(args).command else {
            panic!("not the cycle command");
        };
        crate::cmd::cycle::run(a).expect("the cycle runs");
        let gif = std::fs::read(out.join("before-after.gif")).expect("the GIF");
        assert!(gif.starts_with(b"GIF89a"), "a GIF");
        // Two 640 px panels side by side.
        assert_eq!(u16::from_le_bytes([gif[6], gif[7]]), 1280);
        let png = std::fs::read(out.join("before-after.png")).expect("the still");
        assert!(png.starts_with(b"\x89PNG"));
        let table: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("table2.json")).expect("table"))
                .expect("JSON");
        let rows = table["rows"].as_array().expect("rows");
        let kinds: Vec<(&str, &str, &str, u64)> = rows
            .iter()
            .map(|r| {
                (
                    r["windows"].as_str().unwrap_or_default(),
                    r["scenario"].as_str().unwrap_or_default(),
                    r["policy"].as_str().unwrap_or_default(),
                    r["scenarios"].as_u64().unwrap_or_default(),
                )
            })
            .collect();
        // One of the three scenes is held out: parent, control and child on its window in
        // all three scenario kinds, then the in-sample rows on the two training windows.
        let mut want = Vec::new();
        for scenario in ["log-replay", "critical", "own-critical"] {
            for policy in ["parent", "control", "child"] {
                want.push(("held-out", scenario, policy, 1));
            }
        }
        for scenario in ["log-replay", "critical"] {
            for policy in ["parent", "control", "child"] {
                want.push(("in-sample", scenario, policy, 2));
            }
        }
        assert_eq!(kinds, want);
        assert_eq!(table["incomplete"], false);
        assert_eq!(table["round"]["parent_version"], "il-49ff2d24f5e740af");
    }
}
