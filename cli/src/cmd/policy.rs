//! `drfsearch train`: closed-loop training of the imitation-learning policy with offline expert
//! queries (`drfsearch eval` is in [`super::eval`]). Flags become a `TrainConfig`; loading the
//! datasets, the loop and its checkpoint cadence are `drfsearch_worker::policy::run`, which a
//! trainer process calls too; this module prints the progress.

use std::io::Write;

use anyhow::Context;
use drfsearch_worker::policy::Device;
use drfsearch_worker::policy::run::{self, RunEvent};

use crate::progress::Progress;

pub use drfsearch_worker::policy::options::TrainArgs;

pub fn run_train(args: TrainArgs) -> anyhow::Result<()> {
    let cfg = args.config()?;
    let mut trainer = args.trainer(&cfg, &candle_device())?;
    let mcfg = trainer.model().config();
    // A resumed or fine-tuned run has its checkpoint's architecture, whatever --preset says.
    let arch = if args.resume.is_some() || args.fine_tune.is_some() {
        format!("d_model {}", mcfg.d_model)
    } else {
        args.preset.clone()
    };
    eprintln!(
        "training {arch} ({} parameters, head {}) on {} windows: K {}, T {}, batch {}",
        mcfg.num_parameters(),
        mcfg.head.as_str(),
        trainer.windows().len(),
        cfg.unroll_steps,
        cfg.horizon,
        cfg.batch_size
    );
    let ramp = match cfg.augmented_ramp {
        0 => String::new(),
        n => format!(", ramped up over the first {n} iterations"),
    };
    if let Some(a) = trainer.augmented() {
        eprintln!(
            "mixing in {} augmented windows (behaviour {}): {} of every {} per batch{ramp}",
            a.windows.len(),
            a.behaviour.as_deref().unwrap_or("unknown"),
            cfg.augmented_per_batch(),
            cfg.batch_size
        );
    }
    if let Some(c) = trainer.critical() {
        eprintln!(
            "DAgger in {} critical windows (expert: the DRF ego, {}; queried every {} steps): \
             {} of every {} per batch{ramp}",
            c.windows.len(),
            c.expert.name,
            cfg.dagger.query_every,
            cfg.augmented_per_batch(),
            cfg.batch_size
        );
    }
    let mut curve = match &args.curve {
        Some(p) => {
            let mut w = std::io::BufWriter::new(
                std::fs::File::create(p).with_context(|| format!("--curve {}", p.display()))?,
            );
            writeln!(w, "iteration,loss,states,critical_states,critical_loss")?;
            Some(w)
        }
        None => None,
    };
    let mut curve_error = None;
    let pb = Progress::bar(
        cfg.iterations.saturating_sub(trainer.iteration()),
        "training",
    );
    let summary = run::run_to_end(&mut trainer, &args.out, |e| match e {
        RunEvent::Step {
            smoothed_loss,
            stats,
        } => {
            if let Some(w) = curve.as_mut() {
                let line = writeln!(
                    w,
                    "{},{},{},{},{}",
                    stats.iteration,
                    stats.loss,
                    stats.states,
                    stats.critical_states,
                    stats.critical_loss
                );
                if let Err(e) = line {
                    curve_error.get_or_insert(e);
                }
            }
            if stats.critical_states > 0 {
                pb.set_message(format!(
                    "loss {smoothed_loss:.4}, critical {:.4}",
                    stats.critical_loss
                ));
            } else {
                pb.set_message(format!("loss {smoothed_loss:.4}"));
            }
            pb.inc(1);
        }
        RunEvent::Checkpoint { dir, manifest } => pb.println(format!(
            "checkpoint {} (version {})",
            dir.display(),
            manifest.version
        )),
    })?;
    pb.finish_and_clear();
    if let Some(e) = curve_error {
        return Err(e).context("writing --curve");
    }
    if let Some(mut w) = curve {
        w.flush().context("writing --curve")?;
    }
    println!(
        "saved {} after {} iterations: version {}, smoothed loss {:.4}",
        summary.dir.display(),
        summary.manifest.iteration,
        summary.manifest.version,
        summary.smoothed_loss
    );
    Ok(())
}

fn candle_device() -> Device {
    Device::Cpu
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        args: TrainArgs,
    }

    /// `drfsearch train` with `flags` writing to `out`.
    fn train(out: &std::path::Path, flags: &[&str]) -> Result<TrainArgs, clap::Error> {
        let mut argv = vec!["train", "--out", out.to_str().expect("utf-8 path")];
        argv.extend_from_slice(flags);
        Cli::try_parse_from(argv).map(|c| c.args)
    }

    /// Bad augmentation flags fail naming the flag, before anything is read or written.
    #[test]
    fn bad_augmentation_flags_are_named_and_nothing_is_written() {
        let tmp = tempfile::tempdir().expect("tmp");
        let out = tmp.path().join("run");
        // No dataset is read before the flags are checked: these need none.
        let missing = tmp.path().join("no-such.zarr");
        let missing = missing.to_str().expect("utf-8");
        let cases: [(&[&str], &str); 5] = [
            (
                &["--dagger", "p.json", "--augmented-fraction", "1.5"],
                "--augmented-fraction 1.5 is outside [0, 1]",
            ),
            (
                &["--augmented", "a.zarr", "--augmented-fraction=-0.1"],
                "--augmented-fraction -0.1 is outside [0, 1]",
            ),
            (
                &[
                    "--dagger",
                    "p.json",
                    "--iterations",
                    "100",
                    "--augmented-ramp",
                    "101",
                ],
                "--augmented-ramp 101 is longer than the run (--iterations 100)",
            ),
            (
                &["--dagger", "p.json", "--dagger-query-every", "0"],
                "--dagger-query-every must be at least 1",
            ),
            (
                &["--dagger", "p.json", "--expert", "no-such-behaviour"],
                "no-such-behaviour",
            ),
        ];
        for (flags, want) in cases {
            let mut all = vec!["--data", missing];
            all.extend_from_slice(flags);
            let args = train(&out, &all).expect("parses");
            let err = format!("{:#}", run_train(args).expect_err("rejected"));
            assert!(err.contains(want), "{flags:?}: {err}");
            assert!(!out.exists(), "{flags:?} wrote {}", out.display());
        }
        // A ramp or a fraction needs data to mix in; DAgger and demonstrations exclude each
        // other.
        for flags in [
            &["--augmented-ramp", "10"][..],
            &["--augmented-fraction", "0.4"],
            &["--dagger", "p.json", "--augmented", "a.zarr"],
            &["--dagger-data", "d.zarr"],
        ] {
            let err = train(&out, flags).expect_err("refused by the parser");
            assert!(
                matches!(
                    err.kind(),
                    clap::error::ErrorKind::MissingRequiredArgument
                        | clap::error::ErrorKind::ArgumentConflict
                ),
                "{flags:?}: {err}"
            );
        }
    }
}
