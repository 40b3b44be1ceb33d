//! Scenario windows cut from Lyft-format datasets: how a reference (dataset path, scene index,
//! start frame) becomes the [`Scenario`] a search unrolls.
//!
//! It lives in the domain crate, not in the coordinator, because two parties must cut the same
//! window bit for bit: the coordinator resolving a SubmitBatch dataset reference, and a client
//! without a shared filesystem that cuts the windows itself and sends them inline
//! (`drfsearch_proto::convert::inline`, `drfsearch submit --inline`). If either cut differently
//! the two submissions would search different scenes. Neither needs the other's crate to do it.
//!
//! [`SceneSource`] caches what a run of references reuses: the datasets opened and the last scene
//! loaded (batches list many windows of one scene in a row, and loading a scene, ~8 ms for the
//! sample, costs more than cutting a window from it).

use std::collections::HashMap;
use std::sync::Arc;

use crate::scenario::{Scenario, ScenarioConfig, ScenarioError};
use crate::scene::Scene;
use crate::zarr::{ZarrDataset, ZarrError};

/// The window cut from each dataset scene: `steps` simulated steps with up to `history` logged
/// frames before and `future` after (`start_frame` 0: each reference sets its own).
pub fn window_config(steps: usize, history: usize, future: usize) -> ScenarioConfig {
    ScenarioConfig {
        start_frame: 0,
        steps,
        history,
        future,
    }
}

/// Why a dataset reference does not give a window.
#[derive(Debug, thiserror::Error)]
pub enum WindowError {
    #[error("{scene} is past the dataset's {count} scenes")]
    NoSuchScene { scene: usize, count: usize },
    #[error("cannot load the scene: {0}")]
    Load(Box<ZarrError>),
    #[error("{0}")]
    Cut(ScenarioError),
}

/// Loads scene `index` of an opened dataset, checking it exists first.
pub fn load_scene(ds: &ZarrDataset, index: usize) -> Result<Scene, WindowError> {
    if index >= ds.num_scenes() {
        return Err(WindowError::NoSuchScene {
            scene: index,
            count: ds.num_scenes(),
        });
    }
    ds.load_scene(index)
        .map_err(|e| WindowError::Load(Box::new(e)))
}

/// Cuts the window starting at `start_frame` out of `scene` with `window`'s steps, history and
/// future: the scenario SubmitBatch stores for a dataset reference.
pub fn cut_window(
    scene: &Scene,
    start_frame: usize,
    window: &ScenarioConfig,
) -> Result<Scenario, WindowError> {
    let cfg = ScenarioConfig {
        start_frame,
        ..*window
    };
    Scenario::from_scene(scene, &cfg).map_err(WindowError::Cut)
}

/// Why [`SceneSource::scene`] has no scene.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// The dataset cannot be opened (the error is shared by every reference to it).
    #[error("cannot open the dataset: {0}")]
    Open(Arc<ZarrError>),
    #[error(transparent)]
    Scene(WindowError),
}

/// The datasets opened and the last scene loaded while a run of dataset references is
/// resolved (see the module docs). A dataset that fails to open is remembered as failed.
#[derive(Debug, Default)]
pub struct SceneSource {
    datasets: HashMap<String, Result<ZarrDataset, Arc<ZarrError>>>,
    /// (dataset path, scene index, scene).
    last: Option<(String, u32, Scene)>,
}

impl SceneSource {
    /// Scene `index` of the dataset at `path`, opening the dataset and loading the scene unless
    /// it is the one loaded last. Blocking: reads the zarr dataset.
    pub fn scene(&mut self, path: &str, index: u32) -> Result<&Scene, SourceError> {
        self.scene_in(path, index, || ZarrDataset::open(path))
    }

    /// As [`SceneSource::scene`] for the dataset known as `key`, opened with `open` the first
    /// time (a reader of its own, such as one confined below a directory handle).
    pub fn scene_in(
        &mut self,
        key: &str,
        index: u32,
        open: impl FnOnce() -> Result<ZarrDataset, ZarrError>,
    ) -> Result<&Scene, SourceError> {
        let path = key;
        let cached = match self.last.take() {
            Some(l) if l.0 == path && l.1 == index => l,
            _ => {
                let ds = self
                    .datasets
                    .entry(path.to_string())
                    .or_insert_with(|| open().map_err(Arc::new))
                    .as_ref()
                    .map_err(|e| SourceError::Open(e.clone()))?;
                let scene = load_scene(ds, index as usize).map_err(SourceError::Scene)?;
                (path.to_string(), index, scene)
            }
        };
        Ok(&self.last.insert(cached).2)
    }

    /// The window starting at `start_frame` of scene `index` of the dataset at `path`.
    pub fn window(
        &mut self,
        path: &str,
        index: u32,
        start_frame: usize,
        window: &ScenarioConfig,
    ) -> Result<Scenario, SourceError> {
        self.window_in(path, index, start_frame, window, || ZarrDataset::open(path))
    }

    /// As [`SceneSource::window`] for the dataset known as `key`, opened with `open` the first
    /// time (as [`SceneSource::scene_in`]). A window the scene does not have is
    /// `SourceError::Scene(WindowError::Cut(_))`.
    pub fn window_in(
        &mut self,
        key: &str,
        index: u32,
        start_frame: usize,
        window: &ScenarioConfig,
        open: impl FnOnce() -> Result<ZarrDataset, ZarrError>,
    ) -> Result<Scenario, SourceError> {
        let scene = self.scene_in(key, index, open)?;
        cut_window(scene, start_frame, window).map_err(SourceError::Scene)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_datasets_and_scenes_are_reported() {
        let mut s = SceneSource::default();
        let e = s.scene("/nowhere/at/all.zarr", 0).expect_err("no dataset");
        assert!(matches!(e, SourceError::Open(_)), "{e:?}");
        // Remembered: the second reference to it fails the same way without reopening.
        assert!(matches!(
            s.scene("/nowhere/at/all.zarr", 1),
            Err(SourceError::Open(_))
        ));
    }

    #[test]
    fn windows_of_the_sample_are_cut_as_scenario_from_scene() {
        let path = crate::testdata::require_lyft_sample();
        let path = path.to_str().expect("utf-8 path");
        let mut s = SceneSource::default();
        let w = window_config(20, 3, 10);
        let got = s.window(path, 0, 10, &w).expect("window");
        let scene = ZarrDataset::open(path)
            .and_then(|d| d.load_scene(0))
            .expect("sample");
        let cfg = ScenarioConfig {
            start_frame: 10,
            ..w
        };
        assert_eq!(got, Scenario::from_scene(&scene, &cfg).expect("cut"));
        let e = s.scene(path, 99).expect_err("past the end");
        assert!(
            matches!(
                e,
                SourceError::Scene(WindowError::NoSuchScene { scene: 99, .. })
            ),
            "{e:?}"
        );
    }
}
