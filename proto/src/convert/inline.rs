//! A SubmitBatch request's dataset references replaced by the scenario windows they name, for a
//! coordinator that cannot read the dataset (`drfsearch submit --inline`).
//!
//! The windows are cut by the same code the coordinator runs for a reference
//! ([`drfsearch_sim::source`]) with the window the request's settings resolve to
//! ([`super::params::window_config`], which the coordinator uses too), so both ways of
//! submitting search the same scenarios bit for bit. It lives beside the conversions because it
//! builds wire messages; a client needs neither the coordinator crate nor its database to call it.

use std::sync::Arc;

use drfsearch_sim::source::{SceneSource, SourceError, WindowError};
use drfsearch_sim::zarr::ZarrError;

use super::params::window_config;
use crate::v1 as pb;

/// Why a request's dataset references cannot be turned into inline windows.
#[derive(Debug, thiserror::Error)]
pub enum InlineError {
    #[error("cannot open the dataset {path}: {error}")]
    Open { path: String, error: Arc<ZarrError> },
    #[error("scene {scene}, start frame {start} of {path}: {error}")]
    Window {
        path: String,
        scene: u32,
        start: u32,
        error: WindowError,
    },
}

/// Replaces every dataset reference of `req` with the inline window SubmitBatch would cut for
/// it, so a coordinator that cannot read the dataset searches the same scenarios. Inline scenes
/// are left as they are. `on_window(done, total)` runs after each window. Blocking: reads the
/// zarr dataset.
///
/// Steps, history and future are resolved from `req.settings` as the coordinator resolves
/// them; the server's limits (`max_steps`, ...) are still checked by the server.
pub fn inline_dataset_refs(
    req: &mut pb::SubmitBatchRequest,
    mut on_window: impl FnMut(usize, usize),
) -> Result<(), InlineError> {
    let window = window_config(req.settings.as_ref());
    let total = req
        .scenes
        .iter()
        .filter(|s| matches!(s.source, Some(pb::scene_input::Source::Dataset(_))))
        .count();
    let mut source = SceneSource::default();
    let mut done = 0;
    for input in &mut req.scenes {
        let Some(pb::scene_input::Source::Dataset(d)) = &input.source else {
            continue;
        };
        let path = d.dataset_path.clone();
        let scenario = source
            .window(&path, d.scene_index, d.start_frame as usize, &window)
            .map_err(|e| match e {
                SourceError::Open(error) => InlineError::Open {
                    path: path.clone(),
                    error,
                },
                SourceError::Scene(error) => InlineError::Window {
                    path: path.clone(),
                    scene: d.scene_index,
                    start: d.start_frame,
                    error,
                },
            })?;
        input.source = Some(pb::scene_input::Source::Inline(pb::Scenario::from(
            &scenario,
        )));
        done += 1;
        on_window(done, total);
    }
    Ok(())
}
