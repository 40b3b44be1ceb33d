//! A training run from datasets on disk to its final checkpoint: loading the Lyft-format
//! datasets (original and augmented) into training windows, and the loop that steps a
//! [`Trainer`] to its last iteration, saving a checkpoint every `checkpoint_every` iterations
//! and at the end.
//!
//! It is a library, not part of `drfsearch train`, because a trainer process leasing
//! augmentation rounds from the coordinator runs the same loop with the same checkpoint layout
//! (`<out>/iter-<n>`, `<out>/final`); the CLI only parses flags, builds the trainer and prints
//! the [`RunEvent`]s.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use drfsearch_sim::augment::{CriticalPick, CriticalWindow, NamedBehaviour, PickError};
use drfsearch_sim::drf::BinaryPalette;
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::scene::Scene;
use drfsearch_sim::search::SelectionConfig;
use drfsearch_sim::zarr::{ZarrDataset, ZarrError};

use super::checkpoint::{self, DatasetFingerprint, Manifest};
use super::dagger::CriticalData;
use super::table::FUTURE;
use super::train::{
    AugmentedData, StepStats, TrainConfig, Trainer, TrainingData, windows_from_scene,
};

/// Why a run's data could not be loaded or the run could not go on.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("opening dataset {path}")]
    Open {
        path: PathBuf,
        #[source]
        source: Box<ZarrError>,
    },
    #[error("{path}: loading scene {scene}")]
    Scene {
        path: PathBuf,
        scene: usize,
        #[source]
        source: Box<ZarrError>,
    },
    #[error("{path}: {source}")]
    Pick {
        path: PathBuf,
        #[source]
        source: Box<PickError>,
    },
    #[error(transparent)]
    Policy(#[from] super::Error),
}

/// Every scene of every dataset in `paths`, and each dataset's fingerprint (recorded in the
/// manifest). Blocking: reads and hashes the datasets.
pub fn load_datasets(paths: &[PathBuf]) -> Result<(Vec<Scene>, Vec<DatasetFingerprint>), RunError> {
    let mut scenes = Vec::new();
    let mut prints = Vec::new();
    for p in paths {
        let ds = ZarrDataset::open(p).map_err(|source| RunError::Open {
            path: p.clone(),
            source: Box::new(source),
        })?;
        let n = ds.num_scenes();
        for i in 0..n {
            scenes.push(ds.load_scene(i).map_err(|source| RunError::Scene {
                path: p.clone(),
                scene: i,
                source: Box::new(source),
            })?);
        }
        prints.push(checkpoint::fingerprint_zarr(p, n)?);
    }
    Ok((scenes, prints))
}

/// The training windows of `scenes`: every `stride` frames, as long as `cfg` trains on.
pub fn windows(scenes: &[Scene], cfg: &TrainConfig, stride: usize) -> Vec<Scenario> {
    scenes
        .iter()
        .flat_map(|s| windows_from_scene(s, cfg, stride))
        .collect()
}

/// What a run trains on: the windows of the datasets `data` and, when `augmented` is not
/// empty, of the augmented demonstrations (with their fingerprints and DRF behaviour), plus the
/// fingerprints of `data` for the manifest.
pub fn training_data(
    data: &[PathBuf],
    augmented: &[PathBuf],
    cfg: &TrainConfig,
    stride: usize,
) -> Result<(TrainingData, Vec<DatasetFingerprint>), RunError> {
    let (scenes, prints) = load_datasets(data)?;
    let augmented = if augmented.is_empty() {
        None
    } else {
        let behaviour = checkpoint::augmentation_behaviours(augmented)?;
        let (scenes, datasets) = load_datasets(augmented)?;
        Some(AugmentedData {
            windows: windows(&scenes, cfg, stride),
            datasets,
            behaviour,
        })
    };
    let data = TrainingData {
        windows: windows(&scenes, cfg, stride),
        augmented,
        critical: None,
    };
    Ok((data, prints))
}

/// The critical windows of `picks` (a `drfsearch critical` output, or any list it reads) cut
/// from `dataset` the way the search cut them (`history` logged frames before, fewer near the
/// scene start, and [`FUTURE`] after: give the search's `--history`, as a DRF agent's speed
/// limit reads every kept frame), their DRF agents under `palette`, with `expert` as the DAgger
/// expert. Blocking: reads the picks' scenes and fingerprints the dataset.
pub fn critical_data(
    dataset: &Path,
    picks: &Path,
    expert: NamedBehaviour,
    palette: &BinaryPalette,
    selection: &SelectionConfig,
    history: usize,
) -> Result<CriticalData, RunError> {
    let pick_err = |source: PickError| RunError::Pick {
        path: picks.to_path_buf(),
        source: Box::new(source),
    };
    let list = CriticalPick::load(picks).map_err(pick_err)?;
    let ds = ZarrDataset::open(dataset).map_err(|source| RunError::Open {
        path: dataset.to_path_buf(),
        source: Box::new(source),
    })?;
    let n = ds.num_scenes();
    let mut scenes: BTreeMap<usize, Scene> = BTreeMap::new();
    let mut windows = Vec::with_capacity(list.len());
    for (i, pick) in list.iter().enumerate() {
        if pick.scene >= n {
            return Err(pick_err(PickError::Parse {
                origin: picks.display().to_string(),
                message: format!(
                    "pick {i}: scene {} is not in {} ({n} scenes)",
                    pick.scene,
                    dataset.display()
                ),
            }));
        }
        if let std::collections::btree_map::Entry::Vacant(e) = scenes.entry(pick.scene) {
            let scene = ds
                .load_scene(pick.scene)
                .map_err(|source| RunError::Scene {
                    path: dataset.to_path_buf(),
                    scene: pick.scene,
                    source: Box::new(source),
                })?;
            e.insert(scene);
        }
        let resolved = pick
            .resolve(
                &scenes[&pick.scene],
                history.min(pick.start_frame),
                FUTURE,
                selection,
            )
            .map_err(pick_err)?;
        windows.push(CriticalWindow::from_pick(pick, resolved, palette));
    }
    Ok(CriticalData {
        windows,
        expert,
        datasets: vec![checkpoint::fingerprint_zarr(dataset, n)?],
    })
}

/// The folder of the checkpoint saved after `iteration` in a run writing to `out`.
pub fn checkpoint_dir(out: &Path, iteration: u64) -> PathBuf {
    out.join(format!("iter-{iteration:06}"))
}

/// The folder of a run's last checkpoint.
pub fn final_dir(out: &Path) -> PathBuf {
    out.join("final")
}

/// What [`run_to_end`] reports as it goes.
#[derive(Debug)]
pub enum RunEvent<'a> {
    /// One iteration done; `smoothed_loss` is an exponential moving average (0.05 per step,
    /// starting at the run's first loss).
    Step {
        stats: &'a StepStats,
        smoothed_loss: f64,
    },
    /// A periodic checkpoint was saved.
    Checkpoint {
        dir: &'a Path,
        manifest: &'a Manifest,
    },
}

/// How a run ended.
#[derive(Debug, Clone)]
pub struct RunSummary {
    /// Where the final checkpoint is ([`final_dir`]).
    pub dir: PathBuf,
    pub manifest: Manifest,
    /// The moving average of the loss at the last iteration (0 when no iteration ran).
    pub smoothed_loss: f64,
}

/// Steps `trainer` until its configured iteration count, saving a checkpoint in
/// [`checkpoint_dir`] every `checkpoint_every` iterations (0: none) and the last one in
/// [`final_dir`]. CPU-heavy and blocking: run it on a dedicated thread.
pub fn run_to_end(
    trainer: &mut Trainer,
    out: &Path,
    mut on_event: impl FnMut(RunEvent<'_>),
) -> Result<RunSummary, RunError> {
    let (iterations, every) = {
        let c = trainer.config();
        (c.iterations, c.checkpoint_every)
    };
    let start = trainer.iteration();
    let mut recent = 0.0;
    while trainer.iteration() < iterations {
        let s = trainer.step()?;
        recent = if s.iteration == start + 1 {
            s.loss
        } else {
            0.95 * recent + 0.05 * s.loss
        };
        on_event(RunEvent::Step {
            stats: &s,
            smoothed_loss: recent,
        });
        if every > 0 && s.iteration % every == 0 {
            let dir = checkpoint_dir(out, s.iteration);
            let manifest = trainer.save(&dir)?;
            tracing::info!(iteration = s.iteration, dir = %dir.display(), version = %manifest.version, "checkpoint saved");
            on_event(RunEvent::Checkpoint {
                dir: &dir,
                manifest: &manifest,
            });
        }
    }
    let dir = final_dir(out);
    let manifest = trainer.save(&dir)?;
    tracing::info!(iteration = manifest.iteration, dir = %dir.display(), version = %manifest.version, "final checkpoint saved");
    Ok(RunSummary {
        dir,
        manifest,
        smoothed_loss: recent,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::{Device, HeadKind, ModelConfig, Preset};

    #[test]
    fn checkpoints_follow_the_cadence() {
        let path = drfsearch_sim::testdata::require_lyft_sample();
        let cfg = TrainConfig {
            iterations: 4,
            checkpoint_every: 2,
            batch_size: 2,
            ..TrainConfig::default()
        };
        let (data, prints) = training_data(&[path], &[], &cfg, 40).expect("sample");
        assert_eq!(prints.len(), 1);
        let model = ModelConfig::preset(Preset::Small, HeadKind::Spline);
        let mut t = Trainer::new(&model, &cfg, data, prints, &Device::Cpu).expect("trainer");
        let out = tempfile::tempdir().expect("tempdir");
        let mut steps = Vec::new();
        let mut saved = Vec::new();
        let summary = run_to_end(&mut t, out.path(), |e| match e {
            RunEvent::Step { stats, .. } => steps.push(stats.iteration),
            RunEvent::Checkpoint { dir, manifest } => {
                saved.push((dir.to_path_buf(), manifest.iteration))
            }
        })
        .expect("run");
        assert_eq!(steps, [1, 2, 3, 4]);
        assert_eq!(
            saved,
            [
                (out.path().join("iter-000002"), 2),
                (out.path().join("iter-000004"), 4)
            ]
        );
        assert_eq!(summary.dir, out.path().join("final"));
        assert_eq!(summary.manifest.iteration, 4);
        assert!(summary.smoothed_loss.is_finite() && summary.smoothed_loss > 0.0);
        let err = load_datasets(&[out.path().join("nothing.zarr")]).expect_err("missing");
        assert!(matches!(err, RunError::Open { .. }), "{err:?}");
    }
}
