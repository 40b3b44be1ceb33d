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

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use drfsearch_harness::cycle::{CycleConfig, Event};
use drfsearch_proto::v1 as pb;
use drfsearch_sim::files::write_atomic;
use drfsearch_worker::service::WorkerConfig;

use crate::cmd::client::{runtime, shutdown_on_signal};
use crate::cmd::rounds::{render_table, table_json};
use crate::cmd::serve::{CoordinatorConfigArgs, LOOPBACK_IDLE_POLL};
use crate::cmd::submit::{BatchBar, IndexList, parse_list};
use crate::cmd::trainer::{TrainerOptions, print_event};
use crate::cmd::worker::WorkerOptions;

/// The base policy shipped with the repository (see `assets/policies/README.md`), embedded in
/// the binary so an installed `drfsearch` needs no source tree: written to `<out>/base`.
fn shipped_base(out: &Path) -> anyhow::Result<PathBuf> {
    const MANIFEST: &[u8] =
        include_bytes!("../../../assets/policies/il-small-synth101/manifest.json");
    const WEIGHTS: &[u8] =
        include_bytes!("../../../assets/policies/il-small-synth101/weights.safetensors");
    let dir = out.join("base");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    for (name, bytes) in [
        ("weights.safetensors", WEIGHTS),
        ("manifest.json", MANIFEST),
    ] {
        let path = dir.join(name);
        write_atomic(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(dir)
}

/// `drfsearch cycle`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output folder: database, datasets, the trainer's work, the GIF and `table2.json`.
    #[arg(long, default_value = "out/cycle", env = "DRFSEARCH_CYCLE_OUT")]
    pub out: PathBuf,
    /// The base policy checkpoint folder (default: the shipped `small` policy trained on the
    /// seeded synthetic dataset).
    #[arg(long, env = "DRFSEARCH_BASE")]
    pub base: Option<PathBuf>,
    /// Scenes of the synthetic training dataset (seeded; the shipped base was trained on 60
    /// scenes of seed 101).
    #[arg(long, default_value_t = 60, env = "DRFSEARCH_SYNTH_SCENES")]
    pub synth_scenes: usize,
    #[arg(long, default_value_t = 101, env = "DRFSEARCH_SYNTH_SEED")]
    pub synth_seed: u64,
    /// Synthetic scenes searched (indices or ranges).
    #[arg(long, default_value = "0-11", value_parser = parse_list, env = "DRFSEARCH_CYCLE_SCENES")]
    pub scenes: IndexList,
    /// Window starts searched in each scene (at least 10: demonstrations keep 10 logged
    /// frames before the window).
    #[arg(long, default_value = "10,50", value_parser = parse_list, env = "DRFSEARCH_CYCLE_STARTS")]
    pub starts: IndexList,
    /// The real Lyft sample (its scene 0) whose windows are searched beside the synthetic ones
    /// (default: `DRFSEARCH_LYFT_SAMPLE`, or the sample beside the checkout; with neither, the
    /// synthetic windows alone).
    #[arg(long, visible_alias = "data", env = "DRFSEARCH_DATA")]
    pub sample: Option<PathBuf>,
    /// Window starts searched in the real sample scene.
    #[arg(long, default_value = "10,60,110", value_parser = parse_list, env = "DRFSEARCH_SAMPLE_STARTS")]
    pub sample_starts: IndexList,
    /// M: agents given a DRF behaviour (2^M combinations per window).
    #[arg(long, default_value_t = 4, env = "DRFSEARCH_AGENTS")]
    pub agents: u32,
    /// Search workers in this process.
    #[arg(long, default_value_t = 2, env = "DRFSEARCH_WORKERS")]
    pub workers: u32,
    #[command(flatten)]
    pub trainer: TrainerOptions,
    #[command(flatten)]
    pub worker: WorkerOptions,
    /// Share of the searched scenes held out for validation, in [0, 1]: chosen by scene (every
    /// window of a scene goes the same way) from a SHA-256 of the seed and the scene, never
    /// trained on by any generation. 0: Table 2 on the in-sample windows only.
    #[arg(long, default_value_t = 0.25, value_parser = fraction, env = "DRFSEARCH_VALIDATION_FRACTION")]
    pub validation_fraction: f64,
    #[arg(long, default_value_t = 7, env = "DRFSEARCH_VALIDATION_SEED")]
    pub validation_seed: u64,
    /// How the child trains on the critical scenarios: `dagger` (the policy drives them in
    /// their critical traffic, the DRF-controlled ego queried from every state it reaches gives
    /// the targets) or `demonstrations` (the DRF ego's unrolls, replayed like the logs).
    #[arg(long, default_value = "dagger", value_parser = fine_tuning_mode, env = "DRFSEARCH_FINE_TUNING")]
    pub fine_tuning: pb::FineTuningMode,
    /// Train no control arm (by default each round also fine-tunes the parent with the same
    /// iterations and seed without the critical data, and Table 2 compares the child with it).
    #[arg(long, env = "DRFSEARCH_NO_CONTROL")]
    pub no_control: bool,
    /// Rounds in the lineage: each next generation retrains the previous child on its own
    /// critical picks of the training windows.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=10), env = "DRFSEARCH_GENERATIONS")]
    pub generations: u32,
    /// Print Table 2 as JSON on stdout instead of a table.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

/// A share in [0, 1].
fn fraction(s: &str) -> Result<f64, String> {
    let f: f64 = s.parse().map_err(|e| format!("{e}"))?;
    if (0.0..=1.0).contains(&f) {
        Ok(f)
    } else {
        Err(format!("{f} is not in [0, 1]"))
    }
}

/// Table 2 of every generation: the last one's rows at the top level (what `drfsearch table`
/// prints for its child), every generation's table under `generations`.
fn tables_json(tables: &[pb::GetCycleTableResponse]) -> serde_json::Value {
    let mut doc = tables.last().map(table_json).unwrap_or_default();
    doc["generations"] = tables.iter().map(table_json).collect();
    doc
}

pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.starts
            .0
            .iter()
            .chain(&a.sample_starts.0)
            .all(|s| *s >= 10),
        "window starts must be at least 10 (demonstrations keep 10 logged frames before them)"
    );
    // Every input is resolved and checked before any work starts.
    let sample = match crate::dataset::resolve(a.sample.as_deref()) {
        crate::dataset::Resolved::NotFound => {
            eprintln!(
                "{}",
                crate::dataset::SyntheticDefault {
                    scenes: a.synth_scenes,
                    seed: a.synth_seed
                }
                .notice()
            );
            None
        }
        r => {
            let path = r.path().context("a resolved dataset")?;
            crate::dataset::open("--data", path)?;
            Some(std::path::absolute(path)?)
        }
    };
    if let Some(b) = &a.base {
        drfsearch_worker::policy::publish::read_checkpoint(b)
            .with_context(|| format!("--base {}", b.display()))?;
    }
    // The split, checked before anything is written (the coordinator checks it again).
    let distinct = a.scenes.0.len() + usize::from(sample.is_some());
    let held = drfsearch_coordinator::cycle::held_out_count(distinct, a.validation_fraction);
    anyhow::ensure!(
        held < distinct,
        "--validation-fraction {} holds out all {distinct} distinct scenes searched: no scene is \
         left to train on (pass a smaller share, or more --scenes)",
        a.validation_fraction
    );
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
    crate::dataset::SyntheticDefault {
        scenes: a.synth_scenes,
        seed: a.synth_seed,
    }
    .write(&synth)?;
    let dataset_s = t.elapsed().as_secs_f64();
    let base = match &a.base {
        Some(b) => b.clone(),
        None => shipped_base(&out)?,
    };
    let db = out.join("cycle.db");
    for f in ["", "-wal", "-shm"] {
        let p = PathBuf::from(format!("{}{f}", db.display()));
        if p.exists() {
            std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    let mut trainer_opts = a.trainer.clone();
    let datasets: Vec<&Path> = std::iter::once(synth.as_path())
        .chain(sample.as_deref())
        .collect();
    if trainer_opts.train_data.is_empty() {
        trainer_opts.train_data = datasets.iter().map(|p| p.to_path_buf()).collect();
    }
    let config = CoordinatorConfigArgs {
        register_checkpoint: Some(base.clone()),
        max_generations: a.generations,
        ..CoordinatorConfigArgs::defaults(db.clone())
    }
    .with_default_roots(&datasets);
    let trainer_cfg =
        crate::cmd::trainer::config(&trainer_opts, "", "cycle-trainer", out.join("trainer"))?;
    let base_version = drfsearch_worker::policy::publish::read_checkpoint(&base)?.version;
    let cfg = CycleConfig {
        db: db.clone(),
        setup: config.setup(LOOPBACK_IDLE_POLL)?,
        workers: a.workers,
        worker: a
            .worker
            .config(&WorkerConfig::default().coordinator, None)?,
        trainer: trainer_cfg,
        base: base.clone(),
        request: search_request(&a, &synth, sample.as_deref(), &base_version),
        generations: a.generations,
        out: out.clone(),
    };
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
    crate::cmd::render::write_before_after(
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

/// The search batch: every (scene, start) of the synthetic dataset and the sample's starts.
fn search_request(
    a: &Args,
    synth: &Path,
    sample: Option<&Path>,
    policy: &str,
) -> pb::SubmitBatchRequest {
    let dataset = |path: &Path, scene: u32, start: u32| pb::SceneInput {
        source: Some(pb::scene_input::Source::Dataset(pb::DatasetSceneRef {
            dataset_path: path.to_string_lossy().into_owned(),
            scene_index: scene,
            start_frame: start,
        })),
        ..Default::default()
    };
    let mut scenes = Vec::new();
    for s in &a.scenes.0 {
        for st in &a.starts.0 {
            scenes.push(dataset(synth, *s, *st));
        }
    }
    if let Some(p) = sample {
        for st in &a.sample_starts.0 {
            scenes.push(dataset(p, 0, *st));
        }
    }
    pb::SubmitBatchRequest {
        scenes,
        settings: Some(pb::SearchSettings {
            agents: a.agents,
            radius_m: 60.0,
            allow_fewer: true,
            steps: 40,
            ..Default::default()
        }),
        policy_version: policy.to_string(),
        idempotency_key: String::new(),
        label: "cycle search".into(),
        cycle: Some(pb::CycleSettings {
            validation_fraction: a.validation_fraction,
            validation_seed: a.validation_seed,
            control: !a.no_control,
            generations: Some(a.generations),
            fine_tuning: Some(pb::FineTuning {
                mode: a.fine_tuning.into(),
                ..Default::default()
            }),
            ..Default::default()
        }),
    }
}

/// `--fine-tuning`: `dagger` or `demonstrations`.
fn fine_tuning_mode(s: &str) -> Result<pb::FineTuningMode, String> {
    match s {
        "dagger" => Ok(pb::FineTuningMode::Dagger),
        "demonstrations" => Ok(pb::FineTuningMode::Demonstrations),
        other => Err(format!(
            "unknown fine-tuning mode `{other}`: expected `dagger` or `demonstrations`"
        )),
    }
}
