//! One training round's CPU work, off the async runtime: the round's critical data and the
//! parent fine-tuned on its training data plus them. The critical data takes one of two forms
//! (the round's `cycle.fine_tuning.mode`, else the trainer's own setting):
//! - DAgger ([`critical_windows`]): each job's window, its DRF agents under the pick's
//!   combination, is driven by the policy during fine-tuning with the DRF-controlled ego queried
//!   from every state it reaches ([`crate::policy::dagger`]);
//! - replayed demonstrations ([`build_demonstrations`]): each critical scenario replayed with
//!   the DRF-controlled ego, checked, written as Lyft-format scenes with provenance.
//!
//! Both use the window the lease carries (exactly what the search unrolled). Writing a
//! demonstration also needs the source dataset, for the logged history frames before the
//! window, so a demonstration of a scene that came inline is rejected with that reason rather
//! than failing the round; a DAgger window needs the look-ahead frames after it instead.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use drfsearch_proto::convert::params::binary_palette;
use drfsearch_proto::v1 as pb;
use drfsearch_sim::TrackId;
use drfsearch_sim::augment::{
    AugmentConfig, CriticalPick, CriticalWindow, Demonstration, DrfEgo, NamedBehaviour,
    ResolvedPick, demonstrate, write_demonstrations,
};
use drfsearch_sim::drf::BinaryPalette;
use drfsearch_sim::metrics::MetricsConfig;
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::scene::Scene;
use drfsearch_sim::zarr::ZarrDataset;
use prost::Message;
use tokio_util::sync::CancellationToken;

use super::{TrainerError, TrainerSettings};
use crate::policy::checkpoint::{self, DatasetFingerprint};
use crate::policy::dagger::{CriticalData, LOOKAHEAD};
use crate::policy::publish::{CheckpointPolicy, read_checkpoint};
use crate::policy::run::{self, final_dir};
use crate::policy::train::{AugmentationMode, TrainingData};
use crate::policy::{Device, Trainer};

/// One job's outcome, as CompleteTrainingRound reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Outcome {
    pub job_id: String,
    /// The demonstration was accepted and trained on.
    pub accepted: bool,
    pub rejection: Option<String>,
}

/// Where a round's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RoundTimings {
    pub demonstrations: Duration,
    /// The child's fine-tuning.
    pub fine_tuning: Duration,
    /// The control's fine-tuning (zero without a control arm).
    pub control_fine_tuning: Duration,
    pub publishing: Duration,
}

/// A round's demonstrations, written.
#[derive(Debug)]
pub struct Demonstrations {
    pub outcomes: Vec<Outcome>,
    /// One augmented dataset per source dataset with an accepted demonstration.
    pub datasets: Vec<PathBuf>,
    pub elapsed: Duration,
}

fn bad_job(job: &pb::TrainingJob, field: &str, reason: impl std::fmt::Display) -> TrainerError {
    TrainerError::BadRound(format!("job {} field `{field}`: {reason}", job.job_id))
}

/// The pick, its exact window and the search's palette and thresholds of one job.
fn job_parts(
    job: &pb::TrainingJob,
) -> Result<(CriticalPick, ResolvedPick, BinaryPalette, MetricsConfig), TrainerError> {
    let sc = job
        .scenario
        .as_ref()
        .ok_or_else(|| bad_job(job, "scenario", "required"))?;
    let sc = pb::Scenario::decode(sc.as_ref())
        .map_err(|e| bad_job(job, "scenario", format!("not an encoded Scenario: {e}")))?;
    let scenario = Scenario::try_from(&sc).map_err(|e| bad_job(job, "scenario", e))?;
    let palette = binary_palette(job.cautious.as_ref(), job.aggressive.as_ref()).map_err(|e| {
        let field = e.0.first().map(|f| f.field.clone()).unwrap_or_default();
        bad_job(job, &field, e)
    })?;
    let metrics = match &job.metrics {
        Some(m) => MetricsConfig::try_from(m).map_err(|e| bad_job(job, "metrics", e))?,
        None => MetricsConfig::default(),
    };
    let agents: Vec<TrackId> = job.agent_track_ids.iter().map(|t| TrackId(*t)).collect();
    if job.combination_index >> agents.len().min(63) != 0 {
        return Err(bad_job(
            job,
            "combination_index",
            format!(
                "{} needs more than {} agents",
                job.combination_index,
                agents.len()
            ),
        ));
    }
    let pick = CriticalPick {
        scene: scenario.scene_index,
        start_frame: scenario.start_frame,
        steps: scenario.steps,
        agents: agents.clone(),
        m: None,
        combination: job.combination_index,
    };
    Ok((pick, ResolvedPick { scenario, agents }, palette, metrics))
}

/// Replays every job of `round` with `behaviour` and writes the accepted demonstrations under
/// `dir` (one `aug-<n>.zarr` per source dataset). Blocking.
pub fn build_demonstrations(
    round: &pb::TrainingRound,
    behaviour: &NamedBehaviour,
    require_rule: bool,
    dir: &Path,
) -> Result<Demonstrations, TrainerError> {
    let started = Instant::now();
    let ego = DrfEgo::new(behaviour.clone())
        .map_err(|e| TrainerError::Setup(format!("behaviour `{}`: {e}", behaviour.name)))?;
    let mut outcomes = Vec::with_capacity(round.jobs.len());
    // Accepted demonstrations by source dataset (with the config they were built with).
    let mut by_source: BTreeMap<String, (AugmentConfig, Vec<Demonstration>)> = BTreeMap::new();
    for job in &round.jobs {
        let (pick, resolved, palette, metrics) = job_parts(job)?;
        let Some(source) = job.dataset.as_ref().map(|d| d.dataset_path.clone()) else {
            outcomes.push(Outcome {
                job_id: job.job_id.clone(),
                accepted: false,
                rejection: Some(
                    "inline scene: no dataset to take the logged history frames from".into(),
                ),
            });
            continue;
        };
        let cfg = AugmentConfig {
            palette,
            metrics,
            require_rule,
            ..AugmentConfig::default()
        };
        if pick.start_frame < cfg.history {
            outcomes.push(Outcome {
                job_id: job.job_id.clone(),
                accepted: false,
                rejection: Some(format!(
                    "the window starts at frame {}: fewer than the {} logged history frames a \
                     demonstration keeps",
                    pick.start_frame, cfg.history
                )),
            });
            continue;
        }
        let demo = demonstrate(&pick, resolved, &ego, &cfg)
            .map_err(|e| TrainerError::Augment(format!("job {}: {e}", job.job_id)))?;
        outcomes.push(Outcome {
            job_id: job.job_id.clone(),
            accepted: demo.rejection.is_none(),
            rejection: demo.rejection.map(|r| r.as_str().to_string()),
        });
        if demo.rejection.is_none() {
            by_source
                .entry(source)
                .or_insert_with(|| (cfg, Vec::new()))
                .1
                .push(demo);
        }
    }
    let mut datasets = Vec::new();
    for (i, (source, (cfg, demos))) in by_source.iter().enumerate() {
        let ds = ZarrDataset::open(source)
            .map_err(|e| TrainerError::Augment(format!("source dataset {source}: {e}")))?;
        let out = dir.join(format!("aug-{i}.zarr"));
        write_demonstrations(&out, &ds, demos, behaviour, cfg, true)
            .map_err(|e| TrainerError::Augment(format!("writing {}: {e}", out.display())))?;
        datasets.push(out);
    }
    Ok(Demonstrations {
        outcomes,
        datasets,
        elapsed: started.elapsed(),
    })
}

/// A round's critical windows for DAgger, with `behaviour` as the expert.
#[derive(Debug)]
pub struct CriticalWindows {
    pub outcomes: Vec<Outcome>,
    /// The accepted windows, in the round's job order; `None` when no job was accepted.
    pub data: Option<CriticalData>,
    pub elapsed: Duration,
}

/// Every job of `round` as a DAgger critical window: the lease's window (what the search
/// unrolled), its DRF agents with the pick's combination under the search's palette. A window
/// that keeps fewer than [`LOOKAHEAD`] frames after its steps is rejected with that reason (the
/// expert is queried from its last state). The datasets the windows came from are fingerprinted
/// for the manifest. Blocking.
pub fn critical_windows(
    round: &pb::TrainingRound,
    behaviour: &NamedBehaviour,
) -> Result<CriticalWindows, TrainerError> {
    let started = Instant::now();
    DrfEgo::new(behaviour.clone())
        .map_err(|e| TrainerError::Setup(format!("behaviour `{}`: {e}", behaviour.name)))?;
    let mut outcomes = Vec::with_capacity(round.jobs.len());
    let mut windows = Vec::new();
    let mut sources = BTreeSet::new();
    for job in &round.jobs {
        let (pick, resolved, palette, _) = job_parts(job)?;
        let future = resolved.scenario.future_len();
        if future < LOOKAHEAD {
            outcomes.push(Outcome {
                job_id: job.job_id.clone(),
                accepted: false,
                rejection: Some(format!(
                    "the window keeps {future} frames after its steps: fewer than the \
                     {LOOKAHEAD} the DAgger expert looks ahead"
                )),
            });
            continue;
        }
        if let Some(d) = &job.dataset {
            sources.insert(d.dataset_path.clone());
        }
        windows.push(CriticalWindow::from_pick(&pick, resolved, &palette));
        outcomes.push(Outcome {
            job_id: job.job_id.clone(),
            accepted: true,
            rejection: None,
        });
    }
    let data = if windows.is_empty() {
        None
    } else {
        let mut datasets = Vec::with_capacity(sources.len());
        for source in &sources {
            let ds = ZarrDataset::open(source)
                .map_err(|e| TrainerError::Augment(format!("source dataset {source}: {e}")))?;
            let print = checkpoint::fingerprint_zarr(Path::new(source), ds.num_scenes())
                .map_err(|e| TrainerError::Augment(format!("source dataset {source}: {e}")))?;
            datasets.push(print);
        }
        Some(CriticalData {
            windows,
            expert: behaviour.clone(),
            datasets,
        })
    };
    Ok(CriticalWindows {
        outcomes,
        data,
        elapsed: started.elapsed(),
    })
}

/// One fine-tuning run of a round: the child (the trainer's data plus the demonstrations) or
/// the control (the trainer's data alone).
#[derive(Debug, Clone)]
pub struct FineTuneJob {
    pub settings: TrainerSettings,
    /// The parent checkpoint's folder.
    pub parent_dir: PathBuf,
    /// Augmented datasets (the accepted demonstrations); none for a control or in DAgger mode.
    pub augmented: Vec<PathBuf>,
    /// The critical windows (DAgger mode); none for a control.
    pub critical: Option<CriticalData>,
    /// Where the run saves (`out/final` at the end).
    pub out: PathBuf,
}

/// The trainer's settings for a round: its own, with the fine-tuning the round's cycle settings
/// ask for. The mode is the round's, never the trainer's: DAgger unless the round asks for
/// replayed demonstrations (so the same round trains the same weights on any trainer). A share
/// outside [0, 1], or a ramp or mode this trainer cannot honour, fails the round with the field
/// named before any work starts.
pub fn round_settings(
    base: &TrainerSettings,
    cycle: Option<&pb::CycleSettings>,
) -> Result<TrainerSettings, TrainerError> {
    let mut s = base.clone();
    let ft = cycle.and_then(|c| c.fine_tuning.as_ref());
    let mode = ft.map_or(pb::FineTuningMode::Unspecified as i32, |f| f.mode);
    s.train.augmentation_mode = match pb::FineTuningMode::try_from(mode) {
        Ok(pb::FineTuningMode::Unspecified | pb::FineTuningMode::Dagger) => {
            AugmentationMode::Dagger
        }
        Ok(pb::FineTuningMode::Demonstrations) => AugmentationMode::Demonstrations,
        Err(_) => {
            return Err(TrainerError::BadRound(format!(
                "cycle.fine_tuning.mode: unknown mode {mode}"
            )));
        }
    };
    let Some(ft) = ft else {
        return Ok(s);
    };
    if let Some(f) = ft.critical_fraction {
        if !(0.0..=1.0).contains(&f) {
            return Err(TrainerError::BadRound(format!(
                "cycle.fine_tuning.critical_fraction: must be in [0, 1], got {f}"
            )));
        }
        s.train.augmented_fraction = f;
    }
    if let Some(r) = ft.ramp_iterations {
        if r > s.train.iterations {
            return Err(TrainerError::BadRound(format!(
                "cycle.fine_tuning.ramp_iterations: {r} is longer than the run's {} iterations",
                s.train.iterations
            )));
        }
        s.train.augmented_ramp = r;
    }
    Ok(s)
}

/// The control's settings: the child's without any share for critical data (it has none), so
/// its manifest says what it trained on.
pub fn control_settings(child: &TrainerSettings) -> TrainerSettings {
    let mut s = child.clone();
    s.train.augmented_fraction = 0.0;
    s
}

/// The trainer's own training data without the scenes `held_out` names (matched by dataset
/// path, canonicalised), plus `augmented`; the fingerprints of the trainer's datasets. With no
/// held-out scene this is exactly [`run::training_data`].
pub fn training_data(
    settings: &TrainerSettings,
    augmented: &[PathBuf],
    held_out: &[pb::HeldOutScene],
) -> Result<(TrainingData, Vec<DatasetFingerprint>), TrainerError> {
    let cfg = &settings.train;
    let load = |e: run::RunError| TrainerError::Training(format!("loading training data: {e}"));
    let (mut data, _) = run::training_data(&[], augmented, cfg, settings.stride).map_err(load)?;
    let canonical = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    let mut prints = Vec::with_capacity(settings.data.len());
    for path in &settings.data {
        let (scenes, mut print) = run::load_datasets(std::slice::from_ref(path)).map_err(load)?;
        let here = canonical(path);
        let held: BTreeSet<u64> = held_out
            .iter()
            .filter(|h| canonical(Path::new(&h.dataset_path)) == here)
            .map(|h| u64::from(h.scene_index))
            .collect();
        let kept: Vec<Scene> = scenes
            .into_iter()
            .filter(|s| !held.contains(&(s.index as u64)))
            .collect();
        data.windows
            .extend(run::windows(&kept, cfg, settings.stride));
        prints.append(&mut print);
    }
    Ok((data, prints))
}

/// Fine-tunes `job`'s parent on its data, leaving out the `held_out` scenes, saving into
/// `job.out` (`out/final` at the end). Checks `cancel` between iterations. Blocking.
pub fn fine_tune(
    job: &FineTuneJob,
    held_out: &[pb::HeldOutScene],
    round_id: &str,
    cancel: &CancellationToken,
    mut progress: impl FnMut(u64, u64, f64),
) -> Result<(CheckpointPolicy, Duration), TrainerError> {
    let started = Instant::now();
    let cfg = job.settings.train.clone();
    let (mut data, prints) = training_data(&job.settings, &job.augmented, held_out)?;
    data.critical = job.critical.clone();
    if data
        .augmented
        .as_ref()
        .is_some_and(|a| a.windows.is_empty())
    {
        return Err(TrainerError::TooShort(format!(
            "the demonstrations give no training window: a window needs {} steps after the \
             logged history (--unroll-steps + --horizon), longer than the searched windows",
            cfg.window_steps()
        )));
    }
    let parent_dir = &job.parent_dir;
    let mut trainer =
        Trainer::fine_tune(parent_dir, &cfg, data, prints, &Device::Cpu).map_err(|e| {
            TrainerError::Training(format!("fine-tuning {}: {e}", parent_dir.display()))
        })?;
    trainer.set_round(round_id);
    let mut smoothed = 0.0;
    while trainer.iteration() < cfg.iterations {
        if cancel.is_cancelled() {
            return Err(TrainerError::Cancelled);
        }
        let s = trainer.step().map_err(|e| {
            TrainerError::Training(format!("iteration {}: {e}", trainer.iteration()))
        })?;
        smoothed = if s.iteration == 1 {
            s.loss
        } else {
            0.95 * smoothed + 0.05 * s.loss
        };
        progress(s.iteration, cfg.iterations, smoothed);
    }
    let dir = final_dir(&job.out);
    trainer
        .save(&dir)
        .map_err(|e| TrainerError::Training(format!("saving {}: {e}", dir.display())))?;
    let ck = read_checkpoint(&dir)
        .map_err(|e| TrainerError::Training(format!("verifying {}: {e}", dir.display())))?;
    Ok((ck, started.elapsed()))
}

#[cfg(test)]
mod tests {
    use drfsearch_sim::augment::BehaviourSet;
    use drfsearch_sim::synth::{SynthConfig, generate};
    use drfsearch_sim::zarr::{WriteOptions, write_dataset};

    use super::*;
    use crate::policy::TrainConfig;

    fn settings(data: Vec<PathBuf>, train: TrainConfig) -> TrainerSettings {
        TrainerSettings {
            data,
            behaviour: BehaviourSet::builtin()
                .get("assertive-when-followed")
                .expect("behaviour"),
            require_rule: false,
            train,
            stride: 20,
        }
    }

    /// A round that names no mode trains in DAgger mode, whatever the trainer's own settings
    /// say; replayed demonstrations only when the round asks for them.
    #[test]
    fn a_round_that_names_no_mode_fine_tunes_in_dagger_mode() {
        let base = settings(
            Vec::new(),
            TrainConfig {
                augmentation_mode: AugmentationMode::Demonstrations,
                ..TrainConfig::default()
            },
        );
        let mode = |cycle: Option<pb::CycleSettings>| {
            round_settings(&base, cycle.as_ref())
                .expect("settings")
                .train
                .augmentation_mode
        };
        let with_mode = |m: pb::FineTuningMode| pb::CycleSettings {
            fine_tuning: Some(pb::FineTuning {
                mode: m.into(),
                ..Default::default()
            }),
            ..Default::default()
        };
        assert_eq!(mode(None), AugmentationMode::Dagger, "no cycle settings");
        assert_eq!(
            mode(Some(pb::CycleSettings::default())),
            AugmentationMode::Dagger,
            "no fine-tuning settings"
        );
        assert_eq!(
            mode(Some(with_mode(pb::FineTuningMode::Unspecified))),
            AugmentationMode::Dagger
        );
        assert_eq!(
            mode(Some(with_mode(pb::FineTuningMode::Demonstrations))),
            AugmentationMode::Demonstrations
        );
        let unknown = pb::CycleSettings {
            fine_tuning: Some(pb::FineTuning {
                mode: 9,
                ..Default::default()
            }),
            ..Default::default()
        };
        let err = round_settings(&base, Some(&unknown)).expect_err("unknown mode");
        assert!(err.to_string().contains("cycle.fine_tuning.mode"), "{err}");
    }

    /// The trainer's own data never holds a window of a held-out scene: the round's held-out
    /// scenes of this dataset go, every other scene's windows stay, and a held-out scene of
    /// another dataset leaves this one alone.
    #[test]
    fn held_out_scenes_are_left_out_of_the_trainers_own_data() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("d.zarr");
        let contents = generate(&SynthConfig {
            num_scenes: 3,
            seed: 5,
            ..Default::default()
        })
        .expect("synthetic scenes");
        write_dataset(&path, &contents, &WriteOptions::default()).expect("write");
        let settings = settings(vec![path.clone()], TrainConfig::default());
        let scenes_of = |held: &[pb::HeldOutScene]| {
            let (data, prints) = training_data(&settings, &[], held).expect("training data");
            assert_eq!(prints.len(), 1);
            data.windows
                .iter()
                .map(|w| w.scene_index)
                .collect::<BTreeSet<_>>()
        };
        let all = scenes_of(&[]);
        assert_eq!(all.len(), 3, "{all:?}");
        let held = |dataset: &Path, scene: u32| pb::HeldOutScene {
            dataset_path: dataset.to_string_lossy().into_owned(),
            scene_index: scene,
        };
        // The coordinator names the dataset by its canonical path.
        let canonical = std::fs::canonicalize(&path).expect("canonical");
        let kept = scenes_of(&[held(canonical.as_path(), 1)]);
        assert_eq!(
            kept,
            all.iter()
                .copied()
                .filter(|s| *s != 1)
                .collect::<BTreeSet<_>>()
        );
        assert_eq!(scenes_of(&[held(Path::new("/elsewhere/d.zarr"), 1)]), all);
    }
}
