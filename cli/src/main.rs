//! `drfsearch`: the one binary for everything a person types.
//!
//! Each subcommand lives in its own module under `cmd/` and only wires library calls together;
//! the work itself is in the `drfsearch-sim`, worker and coordinator libraries.

mod cmd;
mod common;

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
    /// base policy, retrain it on DRF-augmented demonstrations, re-validate, print the seed
    /// paper's Table 2 and render one scenario before and after side by side.
    Cycle(cmd::cycle::Args),
    /// Synthesise a dataset, search one scenario and render the critical unroll: the main job
    /// on a fresh machine, with nothing to start or download.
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
    /// Replay critical picks with the DRF-controlled ego showing a desired behaviour and write
    /// the accepted unrolls as Lyft-format demonstrations (with provenance).
    Augment(cmd::augment::Args),
    /// List the desired behaviours the DRF-controlled ego can show (built-in and from TOML).
    Behaviours(cmd::augment::BehavioursArgs),
    /// Write a seeded synthetic dataset in the Lyft format.
    Synth(cmd::synth::Args),
    /// Run the coordinator: gRPC services on a port, SQLite database, reaper.
    Coordinator(cmd::coordinator::Args),
    /// Run a search worker that pulls shards from a coordinator.
    Worker(cmd::worker::Args),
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
        Command::Coordinator(a) => cmd::coordinator::run(a),
        Command::Worker(a) => cmd::worker::run(a),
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
