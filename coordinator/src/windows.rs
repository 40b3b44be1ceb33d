//! Scenario windows stored as their dataset reference ([`StoredWindow::Dataset`]), cut again
//! from the dataset when a lease needs them.
//!
//! A window of the sample is about 250 kB and every scene of a batch submitted by reference
//! names one, so storing the reference instead of a copy keeps a database of many windows a
//! fraction of the size. The window is cut by the code SubmitBatch ran ([`crate::submit`]:
//! the reference resolved under the dataset roots, `drfsearch_sim::source`, the batch's window
//! settings), and its prost encoding must hash to what submit stored: a dataset changed or
//! replaced since then fails the scene with a message that says so, instead of searching
//! another window than the one submitted. A lease template is built once per scene and cached
//! ([`crate::service::lease`]), so a scene's window is cut about once per coordinator run; the
//! datasets opened and the last scene loaded are kept between windows ([`SceneSource`]).

use std::sync::{Arc, Mutex};

use drfsearch_proto::convert::params::window_config;
use drfsearch_proto::v1 as pb;
use drfsearch_sim::source::{SceneSource, SourceError, WindowError};
use drfsearch_sim::zarr::ZarrDataset;
use prost::Message;
use prost::bytes::Bytes;

use crate::datasets::{self, DatasetRoot, Refusal};
use crate::error::{Error, Result};
use crate::ids::SceneId;
use crate::store::batches::StoredWindow;
use crate::store::leases::ScenePayload;
use crate::store::policies::sha256_hex;

/// Cuts the windows stored as references; one per coordinator.
#[derive(Debug, Default)]
pub struct WindowSource {
    roots: Arc<Vec<DatasetRoot>>,
    scenes: Mutex<SceneSource>,
}

impl WindowSource {
    /// Windows resolved under `roots` (the coordinator's dataset roots).
    pub fn new(roots: Arc<Vec<DatasetRoot>>) -> Self {
        Self {
            roots,
            scenes: Mutex::default(),
        }
    }

    /// The window of `p` (the payload of `scene`, whose batch settings are `settings`) as a
    /// lease carries it, an encoded `pb::Scenario`: its stored bytes as they are (stored by
    /// submit from a checked window; the worker decodes and checks them again), or the window
    /// its reference names, cut again and checked against the stored hash. Blocking: reads the
    /// dataset.
    pub fn scenario(
        &self,
        p: ScenePayload,
        settings: &pb::SearchSettings,
        scene: SceneId,
    ) -> Result<Bytes> {
        let sha256 = match p.window {
            StoredWindow::Bytes(bytes) => return Ok(Bytes::from(bytes)),
            StoredWindow::Dataset { sha256 } => sha256,
        };
        let path = p.dataset_path.as_deref().ok_or_else(|| {
            crate::store::corrupt(
                "scenes",
                "dataset_path",
                scene,
                "NULL for a window stored as a dataset reference",
            )
        })?;
        let unavailable = |why: String| {
            Error::FailedPrecondition(format!(
                "scene {scene}: its window is stored as a reference to scene {} frame {} of \
                 {path}, {why}",
                p.scene_index, p.start_frame
            ))
        };
        let resolved = datasets::resolve(&self.roots, path).map_err(|r| {
            unavailable(match r {
                Refusal::Outside => "which is not under this coordinator's dataset roots".into(),
                Refusal::Missing => "which no longer exists".into(),
            })
        })?;
        let index = u32::try_from(p.scene_index)
            .map_err(|_| crate::store::corrupt("scenes", "scene_index", scene, "too large"))?;
        let (files, shown) = (resolved.files.clone(), resolved.path.clone());
        let cut = {
            let mut scenes = self.scenes.lock().unwrap_or_else(|e| e.into_inner());
            let cut = scenes.window_in(
                &resolved.path.to_string_lossy(),
                index,
                p.start_frame as usize,
                &window_config(Some(settings)),
                move || ZarrDataset::open_in(files, shown),
            );
            if cut.is_err() {
                // A source remembers a dataset that failed to open for good: a dataset back
                // in place must be read again by the next scene that names it.
                *scenes = SceneSource::default();
            }
            cut.map_err(|e| match e {
                SourceError::Open(e) => unavailable(format!("which cannot be read: {e}")),
                SourceError::Scene(e @ WindowError::Cut(_)) => {
                    unavailable(format!("which no longer gives that window: {e}"))
                }
                SourceError::Scene(e) => unavailable(format!("whose scene is gone: {e}")),
            })?
        };
        let bytes = pb::Scenario::from(&cut).encode_to_vec();
        if sha256_hex(&bytes) != sha256 {
            return Err(unavailable(
                "which gives another window than the one submitted (its SHA-256 differs): the \
                 dataset changed since"
                    .into(),
            ));
        }
        Ok(Bytes::from(bytes))
    }
}
