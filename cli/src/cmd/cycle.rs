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
use std::time::{Duration, Instant};

use anyhow::Context;
use drfsearch_coordinator::cycle::round_case_leases;
use drfsearch_coordinator::ids::RoundId;
use drfsearch_coordinator::{Coordinator, PolicyVersion};
use drfsearch_proto::v1 as pb;
use drfsearch_sim::files::write_atomic;
use drfsearch_sim::search::compare::BeforeAfter;
use drfsearch_worker::policy::{IlPolicy, InferenceOptions};
use drfsearch_worker::service::ShardTask;

use crate::cmd::client::{connect, runtime, shutdown_on_signal, status};
use crate::cmd::rounds::{cycle_table, render_table, table_json};
use crate::cmd::serve::{CoordinatorConfigArgs, start_embedded};
use crate::cmd::submit::{IndexList, parse_list, watch};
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

/// Where the phases' time went.
#[derive(Debug, Default)]
struct Phases(Vec<(&'static str, Duration)>);

impl Phases {
    fn done(&mut self, what: &'static str, since: Instant) {
        let d = since.elapsed();
        eprintln!("== {what}: {:.1} s", d.as_secs_f64());
        self.0.push((what, d));
    }

    /// `what 1.2 s, ...`.
    fn line(&self) -> String {
        self.0
            .iter()
            .map(|(w, d)| format!("{w} {:.1} s", d.as_secs_f64()))
            .collect::<Vec<_>>()
            .join(", ")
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
    let mut phases = Phases::default();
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
    phases.done("dataset", t);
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
    runtime()?.block_on(async move {
        let signal = shutdown_on_signal();
        let embedded = start_embedded(&config, 0, &a.worker, a.workers, "cycle-worker").await?;
        let url = embedded.url.clone();
        let coordinator = embedded.coordinator.clone();
        let trainer_stop = signal.child_token();
        let trainer = tokio::spawn(drfsearch_worker::trainer::run(
            drfsearch_worker::trainer::TrainerConfig {
                coordinator: url.clone(),
                ..trainer_cfg
            },
            trainer_stop.clone(),
            print_event,
        ));
        let work = async {
            let mut client = connect(&url).await?;
            let base_version = drfsearch_worker::policy::publish::read_checkpoint(&base)?.version;
            eprintln!(
                "coordinator on {url} (database {}), {} search workers, 1 trainer; base policy \
                 {base_version}",
                db.display(),
                a.workers
            );
            let t = Instant::now();
            let req = search_request(&a, &synth, sample.as_deref(), &base_version);
            let n = req.scenes.len();
            let r = client
                .submit_batch(req)
                .await
                .map_err(|s| status("submitting the search batch", s))?
                .into_inner();
            eprintln!(
                "== search: {n} windows x 2^{} combinations against {base_version}",
                a.agents
            );
            watch(&mut client, &r.batch_id).await?;
            phases.done("search", t);
            // Per generation: the search whose critical picks train it, its round (the
            // trainer's demonstrations and fine-tuning of child and control), its re-validation.
            let mut parent = base_version.clone();
            let mut rounds: Vec<pb::TrainingRoundInfo> = Vec::new();
            let mut generations: Vec<Phases> = Vec::new();
            for g in 1..=a.generations {
                let mut split = Phases::default();
                match rounds.last() {
                    None => split
                        .0
                        .push(("search", phases.0.last().map_or(Duration::ZERO, |p| p.1))),
                    Some(previous) => {
                        let t = Instant::now();
                        eprintln!("== generation {g}: the search of {parent}'s training windows");
                        watch(&mut client, &previous.search_batch_id).await?;
                        split.done("search", t);
                    }
                }
                let t = Instant::now();
                eprintln!(
                    "== generation {g}: waiting for the training round retraining {parent} \
                     ({})",
                    fine_tuning_label(a.fine_tuning)
                );
                let round = wait_round(&mut client, &parent, &signal).await?;
                split.done("fine-tuning", t);
                let t = Instant::now();
                let child = round.child_version.clone();
                let mut batches: Vec<&String> = round.validation_batch_ids.iter().collect();
                if !round.control_search_batch_id.is_empty() {
                    batches.push(&round.control_search_batch_id);
                }
                if g == a.generations {
                    // The child's search holds its own-critical rows of the held-out windows.
                    batches.push(&round.search_batch_id);
                }
                eprintln!(
                    "== generation {g}: re-validation of {child}{}: {} batches",
                    if round.control_version.is_empty() {
                        String::new()
                    } else {
                        format!(" and its control {}", round.control_version)
                    },
                    batches.len()
                );
                for b in batches {
                    watch(&mut client, b).await?;
                }
                split.done("re-validation", t);
                rounds.push(round);
                generations.push(split);
                parent = child;
            }
            let mut tables = Vec::with_capacity(rounds.len());
            for r in &rounds {
                tables.push(cycle_table(&mut client, &r.child_version).await?);
            }
            let first_round = rounds.into_iter().next();
            let round = first_round.context("at least one generation")?;
            let t = Instant::now();
            let gif = out.join("before-after.gif");
            render_before_after(&coordinator, &round, &base, &out, &gif).await?;
            phases.done("render", t);
            let json = out.join("table2.json");
            let document = tables_json(&tables);
            write_atomic(&json, &serde_json::to_vec_pretty(&document)?)
                .with_context(|| format!("writing {}", json.display()))?;
            {
                use std::io::Write;
                let mut stdout = std::io::stdout().lock();
                if a.json {
                    writeln!(stdout, "{}", serde_json::to_string_pretty(&document)?)?;
                } else {
                    for (g, table) in tables.iter().enumerate() {
                        writeln!(stdout, "== generation {}", g + 1)?;
                        write!(stdout, "{}", render_table(table))?;
                    }
                }
                // Everything on stdout is out before the timing line on stderr.
                stdout.flush()?;
            }
            for (g, split) in generations.iter().enumerate() {
                eprintln!("generation {}: {}", g + 1, split.line());
            }
            eprintln!(
                "before/after GIF: {}\ncycle done in {:.1} s ({})",
                gif.display(),
                started.elapsed().as_secs_f64(),
                phases.line()
            );
            anyhow::Ok(())
        };
        let outcome = tokio::select! {
            r = work => r,
            _ = signal.cancelled() => Err(anyhow::anyhow!("interrupted")),
        };
        trainer_stop.cancel();
        match trainer.await {
            Ok(Err(e)) => tracing::warn!(cause = %e, "trainer stopped with an error"),
            Err(e) => tracing::warn!(cause = %e, "trainer task failed"),
            Ok(Ok(())) => {}
        }
        embedded.stop().await?;
        outcome
    })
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

/// How the progress lines name a fine-tuning mode.
fn fine_tuning_label(mode: pb::FineTuningMode) -> &'static str {
    match mode {
        pb::FineTuningMode::Demonstrations => "fine-tuning on replayed DRF demonstrations",
        _ => "DAgger fine-tuning in the critical traffic, the DRF ego as the expert",
    }
}

/// Waits until the round retraining `parent` is done (or failed: an error).
async fn wait_round(
    client: &mut drfsearch_proto::v1::search_service_client::SearchServiceClient<
        drfsearch_proto::client::Channel,
    >,
    parent: &str,
    signal: &tokio_util::sync::CancellationToken,
) -> anyhow::Result<pb::TrainingRoundInfo> {
    loop {
        let rounds = client
            .list_training_rounds(pb::ListTrainingRoundsRequest {
                parent_version: parent.to_string(),
            })
            .await
            .map_err(|s| status("listing training rounds", s))?
            .into_inner()
            .rounds;
        if let Some(r) = rounds.first() {
            match pb::RoundStatus::try_from(r.status) {
                Ok(pb::RoundStatus::Done) => return Ok(r.clone()),
                Ok(pb::RoundStatus::Failed) => {
                    anyhow::bail!("training round {} failed: {}", r.round_id, r.last_error)
                }
                _ => {}
            }
        }
        tokio::select! {
            _ = signal.cancelled() => anyhow::bail!("interrupted"),
            _ = tokio::time::sleep(Duration::from_millis(250)) => {}
        }
    }
}

/// Writes the child's weights from the registry into a checkpoint folder under `out`.
async fn child_checkpoint(c: &Coordinator, version: &str, out: &Path) -> anyhow::Result<PathBuf> {
    let (row, weights) = c.policy_weights(&PolicyVersion::parse(version)?).await?;
    let dir = out.join("policies").join(version);
    std::fs::create_dir_all(&dir)?;
    write_atomic(&dir.join("weights.safetensors"), &weights)?;
    write_atomic(&dir.join("manifest.json"), row.manifest_json.as_bytes())?;
    Ok(dir)
}

/// Unrolls each of the round's critical scenarios with the parent and with the child, keeps the
/// most telling pair ([`BeforeAfter::telling`]; ties keep the first job) and renders it side by
/// side.
async fn render_before_after(
    c: &Coordinator,
    round: &pb::TrainingRoundInfo,
    base: &Path,
    out: &Path,
    gif: &Path,
) -> anyhow::Result<()> {
    let leases = round_case_leases(c, &RoundId::parse(&round.round_id)?).await?;
    let cases = leases
        .iter()
        .map(|l| ShardTask::from_lease(l, 1))
        .collect::<Result<Vec<_>, _>>()?;
    let child_dir = child_checkpoint(c, &round.child_version, out).await?;
    let base = base.to_path_buf();
    let before = format!("before: {}", round.parent_version);
    let after = format!("after: {}", round.child_version);
    let gif = gif.to_path_buf();
    tokio::task::spawn_blocking(move || -> anyhow::Result<()> {
        let opts = InferenceOptions::default();
        let parent = IlPolicy::load(&base, &opts)?;
        let child = IlPolicy::load(&child_dir, &opts)?;
        let mut best: Option<(&ShardTask, BeforeAfter)> = None;
        for t in &cases {
            let b = BeforeAfter::unroll(
                &t.scenario,
                &t.agents,
                &t.config,
                t.range.start,
                &parent,
                &child,
            )?;
            if best.as_ref().is_none_or(|(_, x)| b.telling() > x.telling()) {
                best = Some((t, b));
            }
        }
        let (t, b) = best.context("the round has no critical scenario to render")?;
        crate::cmd::render::write_before_after(
            &t.scenario,
            &t.agents,
            b.combination,
            (&before, &b.before),
            (&after, &b.after),
            &gif,
        )
    })
    .await
    .context("render task")?
}
