//! Validation of SubmitBatch: from a request to a [`NewBatch`] ready to store, or every field
//! violation at once. Nothing here writes: a rejected batch leaves the database unchanged.
//!
//! Scenes come from dataset references (read with the zarr reader; this blocks, so it runs on
//! the blocking pool) or inline windows; the DRF agents of each scene are chosen here with
//! `drfsearch_sim::search::select_agents` and stored, so every shard uses the same agents.
//!
//! How a dataset reference becomes a window ([`window_config`], [`load_scene`], [`cut_window`])
//! is public so that a client without a shared filesystem can cut the same windows itself and
//! send them inline ([`inline_dataset_refs`], `drfsearch submit --inline`): both paths must give
//! the same scenario, bit for bit, or the two submissions would search different scenes.

use std::collections::HashMap;
use std::sync::Arc;

use drfsearch_proto::v1 as pb;
use drfsearch_sim::scenario::{Scenario, ScenarioConfig, ScenarioError};
use drfsearch_sim::scene::Scene;
use drfsearch_sim::search::select_agents;
use drfsearch_sim::zarr::{ZarrDataset, ZarrError};
use prost::Message;

use crate::config::Config;
use crate::convert::Violations;
use crate::convert::scenario::{scenario_from_pb, scenario_to_pb};
use crate::convert::settings::settings_from_pb;
use crate::error::{Error, Result};
use crate::ids::{BatchId, PolicyVersion};
use crate::settings::BatchSettings;
use crate::store::batches::{NewBatch, NewScene};
use crate::store::policies::sha256_hex;

/// The SHA-256 of a request body without its idempotency key: equal bodies hash equally
/// (prost encodes fields in tag order).
pub fn request_hash(req: &pb::SubmitBatchRequest) -> String {
    let mut body = req.clone();
    body.idempotency_key.clear();
    sha256_hex(&body.encode_to_vec())
}

/// Checks the idempotency key's shape (empty = none).
pub fn idempotency_key(req: &pb::SubmitBatchRequest) -> Result<Option<String>> {
    let k = &req.idempotency_key;
    if k.is_empty() {
        return Ok(None);
    }
    if k.len() > 128 || !k.bytes().all(|b| (0x21..0x7f).contains(&b)) {
        return Err(Error::invalid(
            "idempotency_key",
            "must be 1-128 printable ASCII characters without spaces",
        ));
    }
    Ok(Some(k.clone()))
}

/// Validates a request into a batch (blocking: dataset scenes are read from disk).
pub fn prepare(req: &pb::SubmitBatchRequest, cfg: &Config) -> Result<NewBatch> {
    let mut v = Violations::default();
    let key = match idempotency_key(req) {
        Ok(k) => k,
        Err(Error::InvalidArgument(mut e)) => {
            v.0.append(&mut e);
            None
        }
        Err(e) => return Err(e),
    };
    let policy = match PolicyVersion::parse(&req.policy_version) {
        Ok(p) => Some(p),
        Err(e) => {
            v.push("policy_version", e.to_string());
            None
        }
    };
    if req.label.chars().count() > 200 {
        v.push("label", "at most 200 characters");
    }
    let settings = settings_from_pb(req.settings.as_ref(), cfg, &mut v);
    if req.scenes.is_empty() {
        v.push("scenes", "at least one scene is required");
    }
    if req.scenes.len() > cfg.max_scenes_per_batch {
        v.push(
            "scenes",
            format!(
                "{} scenes is above the limit of {} per batch",
                req.scenes.len(),
                cfg.max_scenes_per_batch
            ),
        );
    }
    // Settings errors make every scene's agent selection meaningless: stop here.
    if !v.is_empty() {
        return Err(Error::InvalidArgument(v.0));
    }
    let window = window_config(&settings);
    let mut source = SceneSource::default();
    let mut scenes = Vec::with_capacity(req.scenes.len());
    for (i, s) in req.scenes.iter().enumerate() {
        let path = format!("scenes[{i}]");
        let (scenario, dataset_path) = match &s.source {
            None => {
                v.push(path.clone(), "set `dataset` or `inline`");
                continue;
            }
            Some(pb::scene_input::Source::Inline(sc)) => {
                let mut sc = sc.clone();
                if sc.steps == 0 {
                    sc.steps = settings.steps as u32;
                } else if sc.steps as usize != settings.steps {
                    v.push(
                        format!("{path}.inline.steps"),
                        format!(
                            "{} differs from the batch's {} steps",
                            sc.steps, settings.steps
                        ),
                    );
                    continue;
                }
                match scenario_from_pb(&sc, &format!("{path}.inline"), &mut v) {
                    Some(x) => (x, None),
                    None => continue,
                }
            }
            Some(pb::scene_input::Source::Dataset(d)) => {
                match dataset_scene(d, &window, &path, &mut source, &mut v) {
                    Some(x) => (x, Some(d.dataset_path.clone())),
                    None => continue,
                }
            }
        };
        let agents = match select_agents(&scenario, &settings.selection) {
            Ok(a) => a,
            Err(e) => {
                v.push(path.clone(), e.to_string());
                continue;
            }
        };
        let scenario_json = match serde_json::to_string(&scenario) {
            Ok(j) => j,
            Err(e) => return Err(Error::Internal(e.to_string())),
        };
        scenes.push(NewScene {
            dataset_path,
            scene_index: scenario.scene_index as u64,
            start_frame: scenario.start_frame as u64,
            scenario_json,
            agents,
        });
    }
    if !v.is_empty() {
        return Err(Error::InvalidArgument(v.0));
    }
    let Some(policy_version) = policy else {
        return Err(Error::Internal("policy version unchecked".into()));
    };
    Ok(NewBatch {
        id: BatchId::random(),
        label: req.label.clone(),
        policy_version,
        idempotency_key: key,
        request_sha256: request_hash(req),
        settings,
        scenes,
        shard_size: cfg.shard_size,
    })
}

/// The window a batch cuts from each dataset scene (`start_frame` 0: each reference sets its
/// own): the batch's steps, history and future.
pub fn window_config(settings: &BatchSettings) -> ScenarioConfig {
    ScenarioConfig {
        start_frame: 0,
        steps: settings.steps,
        history: settings.history,
        future: settings.future,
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
pub fn load_scene(ds: &ZarrDataset, index: usize) -> std::result::Result<Scene, WindowError> {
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
) -> std::result::Result<Scenario, WindowError> {
    let cfg = ScenarioConfig {
        start_frame,
        ..*window
    };
    Scenario::from_scene(scene, &cfg).map_err(WindowError::Cut)
}

/// Why [`SceneSource::scene`] has no scene.
#[derive(Debug)]
enum SourceError {
    /// The dataset cannot be opened (the error is shared by every reference to it).
    Open(Arc<ZarrError>),
    Scene(WindowError),
}

/// The datasets opened and the last scene loaded while a request's dataset references are
/// resolved. Batches list many windows of one scene in a row, and loading a scene (decoding
/// its frames and agents, ~8 ms for the sample) costs more than cutting a window from it.
#[derive(Default)]
struct SceneSource {
    datasets: HashMap<String, std::result::Result<ZarrDataset, Arc<ZarrError>>>,
    /// (dataset path, scene index, scene).
    last: Option<(String, u32, Scene)>,
}

impl SceneSource {
    fn scene(&mut self, path: &str, index: u32) -> std::result::Result<&Scene, SourceError> {
        let cached = match self.last.take() {
            Some(l) if l.0 == path && l.1 == index => l,
            _ => {
                let ds = self
                    .datasets
                    .entry(path.to_string())
                    .or_insert_with(|| ZarrDataset::open(path).map_err(Arc::new))
                    .as_ref()
                    .map_err(|e| SourceError::Open(e.clone()))?;
                let scene = load_scene(ds, index as usize).map_err(SourceError::Scene)?;
                (path.to_string(), index, scene)
            }
        };
        Ok(&self.last.insert(cached).2)
    }
}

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
/// it (the same settings resolution and [`cut_window`]), so a coordinator that cannot read the
/// dataset searches the same scenarios. Inline scenes are left as they are. `on_window(done,
/// total)` runs after each window. Blocking: reads the zarr dataset.
///
/// Steps, history and future are resolved from `req.settings` as the coordinator resolves
/// them; the server's limits (`max_steps`, ...) are still checked by the server.
pub fn inline_dataset_refs(
    req: &mut pb::SubmitBatchRequest,
    mut on_window: impl FnMut(usize, usize),
) -> std::result::Result<(), InlineError> {
    let mut ignored = Violations::default();
    let settings = settings_from_pb(req.settings.as_ref(), &Config::default(), &mut ignored);
    let window = window_config(&settings);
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
        let window_err = |error| InlineError::Window {
            path: path.clone(),
            scene: d.scene_index,
            start: d.start_frame,
            error,
        };
        let scene = match source.scene(&path, d.scene_index) {
            Ok(s) => s,
            Err(SourceError::Open(error)) => return Err(InlineError::Open { path, error }),
            Err(SourceError::Scene(e)) => return Err(window_err(e)),
        };
        let scenario = cut_window(scene, d.start_frame as usize, &window).map_err(window_err)?;
        input.source = Some(pb::scene_input::Source::Inline(scenario_to_pb(&scenario)));
        done += 1;
        on_window(done, total);
    }
    Ok(())
}

fn dataset_scene(
    d: &pb::DatasetSceneRef,
    window: &ScenarioConfig,
    path: &str,
    source: &mut SceneSource,
    v: &mut Violations,
) -> Option<Scenario> {
    if d.dataset_path.is_empty() {
        v.push(format!("{path}.dataset.dataset_path"), "required");
        return None;
    }
    let scene = match source.scene(&d.dataset_path, d.scene_index) {
        Ok(s) => s,
        Err(SourceError::Open(e)) => {
            v.push(
                format!("{path}.dataset.dataset_path"),
                format!("cannot read the dataset: {e}"),
            );
            return None;
        }
        Err(SourceError::Scene(e)) => {
            v.push(format!("{path}.dataset.scene_index"), e.to_string());
            return None;
        }
    };
    match cut_window(scene, d.start_frame as usize, window) {
        Ok(s) => Some(s),
        Err(e) => {
            v.push(format!("{path}.dataset.start_frame"), e.to_string());
            None
        }
    }
}
