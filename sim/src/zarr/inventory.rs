//! What is in a Lyft-format dataset (`drfsearch inspect`): its record counts, a summary of
//! its first scenes (frames, agents, tracks, duration, ego speed), the agent classes seen in
//! them and, for an augmented dataset, where its demonstrations come from.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::augment::{AugmentError, Provenance};
use crate::zarr::{ZarrDataset, ZarrError};

/// A scene that could not be read, or the augmentation record.
#[derive(Debug, thiserror::Error)]
pub enum InventoryError {
    #[error("loading scene {scene}")]
    Scene { scene: usize, source: ZarrError },
    #[error(transparent)]
    Provenance(#[from] AugmentError),
}

/// One scanned scene.
#[derive(Debug, Serialize)]
pub struct SceneSummary {
    pub index: usize,
    pub host: String,
    pub frames: usize,
    pub agents: usize,
    pub tracks: usize,
    pub duration_s: f64,
    pub ego_speed_min: f64,
    pub ego_speed_max: f64,
}

/// The dataset.
#[derive(Debug, Serialize)]
pub struct Inventory {
    pub path: String,
    pub scenes: usize,
    pub frames: usize,
    pub agents: usize,
    pub traffic_light_faces: usize,
    pub scanned: Vec<SceneSummary>,
    /// Agent observations per class (argmax label) over the scanned scenes.
    pub classes: BTreeMap<String, usize>,
    /// Where an augmented dataset's demonstrations come from (`drfsearch augment`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub augmentation: Option<Provenance>,
}

impl Inventory {
    /// Scans the first `n` scenes of `ds` (named `path` in the report); `on_scene` after each.
    pub fn scan(
        ds: &ZarrDataset,
        path: String,
        n: usize,
        on_scene: &mut dyn FnMut(),
    ) -> Result<Inventory, InventoryError> {
        let mut scanned = Vec::with_capacity(n);
        let mut classes = BTreeMap::new();
        for i in 0..n {
            let scene = ds
                .load_scene(i)
                .map_err(|source| InventoryError::Scene { scene: i, source })?;
            let agents: usize = scene.frames.iter().map(|f| f.agents.len()).sum();
            for a in scene.frames.iter().flat_map(|f| &f.agents) {
                *classes.entry(a.class.as_str().to_string()).or_insert(0) += 1;
            }
            let speeds = scene.frames.iter().map(|f| f.ego_speed);
            let duration_s = match (scene.frames.first(), scene.frames.last()) {
                (Some(a), Some(b)) => (b.timestamp_ns - a.timestamp_ns) as f64 * 1e-9,
                _ => 0.0,
            };
            scanned.push(SceneSummary {
                index: i,
                host: scene.host.clone(),
                frames: scene.frames.len(),
                agents,
                tracks: scene.num_tracks(),
                duration_s,
                ego_speed_min: speeds.clone().fold(f64::INFINITY, f64::min),
                ego_speed_max: speeds.fold(0.0, f64::max),
            });
            on_scene();
        }
        Ok(Inventory {
            path,
            scenes: ds.num_scenes(),
            frames: ds.num_frames(),
            agents: ds.num_agents(),
            traffic_light_faces: ds.num_traffic_light_faces(),
            scanned,
            classes,
            augmentation: Provenance::read(ds)?,
        })
    }
}
