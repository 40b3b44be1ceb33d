//! `drfsearch cycle`: the whole development cycle in one process on loopback, the product's
//! main job. A coordinator on a fresh SQLite file, search workers and a trainer (like `up`),
//! on a seeded synthetic dataset plus the real sample when there is one:
//! 1. the base policy (a `small` checkpoint shipped in `assets/policies/`, trained on the same
//!    seeded dataset; `--base` takes another) is registered;
//! 2. a batch searches windows of both datasets against it; every critical pick becomes an
//!    augmentation job;
//!    a seeded share of the scenes (`--validation-fraction`, by scene) is held out: searched,
//!    never trained on;
//! 3. when the batch completes the jobs form a training round: the trainer fine-tunes the base
//!    on the data plus the critical scenarios and publishes the child, and beside it a control
//!    (the same parent, iterations and seed without the critical data). By default
//!    (`--fine-tuning dagger`) the policy drives each critical scenario in its critical traffic
//!    with the DRF-controlled ego, queried from every state it reaches, as the expert; with
//!    `--fine-tuning demonstrations` it trains on the DRF ego's replayed unrolls instead;
//! 4. the coordinator re-validates child, control and parent on the held-out windows (the
//!    parent's critical combinations re-unrolled, log replays, each policy's own search) and on
//!    the round's in-sample windows, and searches the child's training windows, whose critical
//!    picks train the next generation (`--generations`);
//! 5. Table 2 of every generation is printed, with the child against the control window by
//!    window (McNemar), rates with 95 % intervals and the power line, and one critical scenario
//!    of the first generation is rendered before (parent) and after (child), as one GIF.
//!
//! Every step is seeded, so the printed table is the same on every run on the same machine.

use std::time::Instant;

use anyhow::Context;
use drfsearch_harness::cycle::Event;
use drfsearch_harness::report::{render_table, tables_json};
use drfsearch_sim::files::write_atomic;

use crate::cmd::client::{runtime, shutdown_on_signal};
use crate::cmd::trainer::print_event;
use crate::progress::BatchBar;

pub use drfsearch_harness::cycle_args::CycleArgs as Args;

pub fn run(a: Args) -> anyhow::Result<()> {
    // Every input is resolved and checked before any work starts.
    let sample = a.check()?;
    if sample.is_none() {
        eprintln!("{}", a.synthetic().notice());
    }
    let started = Instant::now();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let out = std::path::absolute(&a.out)?;
    let t = Instant::now();
    let synth = out.join("synth.zarr");
    eprintln!(
        "== synthetic dataset: {} scenes, seed {} -> {}",
        a.synth_scenes,
        a.synth_seed,
        synth.display()
    );
    a.synthetic().write(&synth)?;
    let dataset_s = t.elapsed().as_secs_f64();
    let (cfg, base_version) = a.config(&out, &synth, sample.as_deref())?;
    let db = &cfg.db;
    let outcome = runtime()?.block_on(async {
        let signal = shutdown_on_signal();
        let mut bar: Option<BatchBar> = None;
        let on_event = |e: Event<'_>| match e {
            Event::Started { url } => eprintln!(
                "coordinator on {url} (database {}), {} search workers, 1 trainer; base policy \
                 {base_version}",
                db.display(),
                a.workers
            ),
            Event::Phase {
                generation: 0,
                what,
            } => eprintln!("== {what}"),
            Event::Phase { generation, what } => eprintln!("== generation {generation}: {what}"),
            Event::PhaseDone { what, seconds, .. } => eprintln!("== {what}: {seconds:.1} s"),
            Event::Batch(ev) => {
                bar.get_or_insert_with(BatchBar::new).update(ev);
                if ev.finished
                    && let Some(b) = bar.take()
                {
                    b.finish();
                }
            }
        };
        drfsearch_harness::cycle::run(&cfg, &signal, on_event, print_event).await
    })?;
    let t = Instant::now();
    let gif = out.join("before-after.gif");
    let case = &outcome.before_after;
    drfsearch_sim::render::compare::write_before_after(
        &case.task.scenario,
        &case.task.agents,
        case.unrolls.combination,
        (&format!("before: {}", case.parent), &case.unrolls.before),
        (&format!("after: {}", case.child), &case.unrolls.after),
        &gif,
    )?;
    let render_s = t.elapsed().as_secs_f64();
    let json = out.join("table2.json");
    let document = tables_json(&outcome.tables);
    write_atomic(&json, &serde_json::to_vec_pretty(&document)?)
        .with_context(|| format!("writing {}", json.display()))?;
    {
        use std::io::Write;
        let mut stdout = std::io::stdout().lock();
        if a.json {
            writeln!(stdout, "{}", serde_json::to_string_pretty(&document)?)?;
        } else {
            for (g, table) in outcome.tables.iter().enumerate() {
                writeln!(stdout, "== generation {}", g + 1)?;
                write!(stdout, "{}", render_table(table))?;
            }
        }
        // Everything on stdout is out before the timing line on stderr.
        stdout.flush()?;
    }
    for (g, split) in outcome.generations.iter().enumerate() {
        eprintln!("generation {}: {}", g + 1, split.line());
    }
    eprintln!(
        "before/after GIF: {}\ncycle done in {:.1} s (dataset {dataset_s:.1} s, render \
         {render_s:.1} s)",
        gif.display(),
        started.elapsed().as_secs_f64(),
    );
    Ok(())
}
