//! Validation of SubmitBatch: from a request to a [`NewBatch`] ready to store, or every field
//! violation at once. Nothing here writes: a rejected batch leaves the database unchanged.
//!
//! Scenes come from dataset references (read with the zarr reader; this blocks, so it runs on
//! the blocking pool), resolved only under the coordinator's dataset roots ([`crate::datasets`]:
//! a reference outside them rejects the batch with `PermissionDenied` naming the field), or
//! inline windows; the DRF agents of each scene are chosen here with
//! `drfsearch_sim::search::select_agents` and stored, so every shard uses the same agents.
//!
//! How a dataset reference becomes a window is the domain's (`drfsearch_sim::source`, with the
//! window resolved by `drfsearch_proto::convert::params::window_config`), so that a client
//! without a shared filesystem cuts the same windows itself and sends them inline
//! (`drfsearch_proto::convert::inline`, `drfsearch submit --inline`): both paths must give the
//! same scenario, bit for bit, or the two submissions would search different scenes.

use drfsearch_proto::convert::Violations;
use drfsearch_proto::convert::scenario::scenario_with_steps;
use drfsearch_proto::v1 as pb;
use drfsearch_sim::scenario::{Scenario, ScenarioConfig};
use drfsearch_sim::search::select_agents;
use drfsearch_sim::source::{SceneSource, SourceError, WindowError};
use drfsearch_sim::zarr::ZarrDataset;
use prost::Message;
use tokio_util::sync::CancellationToken;

use crate::config::Config;
use crate::datasets::{self, DatasetRoot, Refusal, Resolved};
use crate::error::{Error, Result};
use crate::ids::{BatchId, PolicyVersion};
use crate::settings::BatchSettings;
use crate::store::batches::{NewBatch, NewScene, StoredWindow};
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

/// Validates a request into a batch (blocking: dataset scenes are read from disk, only under
/// `roots`).
pub fn prepare(
    req: &pb::SubmitBatchRequest,
    cfg: &Config,
    roots: &[DatasetRoot],
) -> Result<NewBatch> {
    prepare_until(req, cfg, roots, &CancellationToken::new())
}

/// What a batch has used of its limits so far while its scenes are validated.
#[derive(Debug, Default)]
struct Budget {
    agents: usize,
    combinations: u64,
}

/// Checks a window's shape against the limits before anything is decoded or selected in it
/// (counts and the encoded size only: nothing is allocated), adding its agents to `budget`.
/// The first bad frame is reported, not every one.
fn check_shape(
    sc: &pb::Scenario,
    field: &str,
    cfg: &Config,
    budget: &mut Budget,
    v: &mut Violations,
) -> bool {
    let before = v.count();
    if sc.frames.len() > cfg.max_frames_per_scene {
        v.push(
            format!("{field}.frames"),
            format!(
                "{} frames is above the limit of {} per scene",
                sc.frames.len(),
                cfg.max_frames_per_scene
            ),
        );
    }
    if let Some((i, f)) = sc
        .frames
        .iter()
        .enumerate()
        .find(|(_, f)| f.agents.len() > cfg.max_agents_per_frame)
    {
        v.push(
            format!("{field}.frames[{i}].agents"),
            format!(
                "{} agents is above the limit of {} per frame",
                f.agents.len(),
                cfg.max_agents_per_frame
            ),
        );
    }
    let agents: usize = sc.frames.iter().map(|f| f.agents.len()).sum();
    budget.agents = budget.agents.saturating_add(agents);
    if budget.agents > cfg.max_agents_per_batch {
        v.push(
            format!("{field}.frames"),
            format!(
                "the batch's scenes up to this one hold {} agent observations, above the \
                 limit of {} per batch",
                budget.agents, cfg.max_agents_per_batch
            ),
        );
    }
    let bytes = sc.encoded_len();
    if bytes > cfg.max_scene_bytes {
        v.push(
            field.to_string(),
            format!(
                "the window is {bytes} bytes encoded, above the limit of {} per scene (a \
                 lease must carry it)",
                cfg.max_scene_bytes
            ),
        );
    }
    v.count() == before
}

/// As [`prepare`], stopping with [`Error::Cancelled`] between scenes once `cancel` is
/// cancelled (the client went away: its validation is not worth finishing).
pub fn prepare_until(
    req: &pb::SubmitBatchRequest,
    cfg: &Config,
    roots: &[DatasetRoot],
    cancel: &CancellationToken,
) -> Result<NewBatch> {
    let mut v = Violations::default();
    // Fields naming a dataset outside the roots: refused before anything else is reported.
    let mut denied: Vec<String> = Vec::new();
    let key = match idempotency_key(req) {
        Ok(k) => k,
        Err(Error::InvalidArgument(e)) => {
            v.append(e);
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
    let settings = match BatchSettings::resolve(req.settings.as_ref(), cfg) {
        Ok(s) => Some(s),
        Err(e) => {
            v.append(e);
            None
        }
    };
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
    let Some(settings) = settings.filter(|_| v.is_empty()) else {
        return Err(v.into());
    };
    let window = settings.window();
    let mut source = SceneSource::default();
    let mut scenes = Vec::with_capacity(req.scenes.len());
    let mut budget = Budget::default();
    for (i, s) in req.scenes.iter().enumerate() {
        if cancel.is_cancelled() {
            return Err(Error::Cancelled);
        }
        // Past the batch's agent budget every later scene would only repeat the violation.
        if budget.agents > cfg.max_agents_per_batch {
            break;
        }
        let path = format!("scenes[{i}]");
        let (scenario, dataset_path) = match &s.source {
            None => {
                v.push(path.clone(), "set `dataset` or `inline`");
                continue;
            }
            Some(pb::scene_input::Source::Inline(sc)) => {
                let field = format!("{path}.inline");
                if sc.steps != 0 && sc.steps as usize != settings.steps {
                    v.push(
                        format!("{field}.steps"),
                        format!(
                            "{} differs from the batch's {} steps",
                            sc.steps, settings.steps
                        ),
                    );
                    continue;
                }
                if !check_shape(sc, &field, cfg, &mut budget, &mut v) {
                    continue;
                }
                match scenario_with_steps(sc, settings.steps as u32) {
                    Ok(x) => (x, None),
                    Err(e) => {
                        v.extend_under(&field, e);
                        continue;
                    }
                }
            }
            Some(pb::scene_input::Source::Dataset(d)) => {
                let field = format!("{path}.dataset.dataset_path");
                if d.dataset_path.is_empty() {
                    v.push(field, "required");
                    continue;
                }
                let resolved = match datasets::resolve(roots, &d.dataset_path) {
                    Ok(p) => p,
                    Err(Refusal::Outside) => {
                        denied.push(field);
                        continue;
                    }
                    Err(Refusal::Missing) => {
                        v.push(field, "no dataset at this path under the dataset roots");
                        continue;
                    }
                };
                match dataset_scene(d, &resolved, &window, &path, &mut source, &mut v) {
                    // The path below its root is stored: the trainer reads the same dataset there.
                    Some(x) => (x, Some(resolved.path.to_string_lossy().into_owned())),
                    None => continue,
                }
            }
        };
        // Stored as the message leases carry, so a lease needs no conversion.
        let scenario_msg = pb::Scenario::from(&scenario);
        if dataset_path.is_some()
            && !check_shape(
                &scenario_msg,
                &format!("{path}.dataset"),
                cfg,
                &mut budget,
                &mut v,
            )
        {
            continue;
        }
        let agents = if s.log_replay {
            Vec::new()
        } else {
            match select_agents(&scenario, &settings.selection) {
                Ok(a) => a,
                Err(e) => {
                    v.push(path.clone(), e.to_string());
                    continue;
                }
            }
        };
        let Some(combinations) = combinations(s, agents.len(), &path, &mut v) else {
            continue;
        };
        let count = match &combinations {
            Some(list) => list.len() as u64,
            None => 1u64 << agents.len(),
        };
        budget.combinations = budget.combinations.saturating_add(count);
        if budget.combinations > cfg.max_combinations_per_batch {
            v.push(
                path.clone(),
                format!(
                    "the batch's scenes up to this one ask for {} combinations, above the \
                     limit of {} per batch",
                    budget.combinations, cfg.max_combinations_per_batch
                ),
            );
            break;
        }
        let bytes = scenario_msg.encode_to_vec();
        // A dataset window is cut again from its reference when leased: only its hash is kept.
        let window = if dataset_path.is_some() {
            StoredWindow::Dataset {
                sha256: sha256_hex(&bytes),
            }
        } else {
            StoredWindow::Bytes(bytes)
        };
        scenes.push(NewScene {
            dataset_path,
            scene_index: scenario.scene_index as u64,
            start_frame: scenario.start_frame as u64,
            window,
            agents,
            combinations,
            log_replay: s.log_replay,
            validates_job: None,
            holdout: false,
            validates_scene: None,
        });
    }
    // The held-out split, once every scene is known (a dataset named as validation data must
    // be one the scenes reference).
    let cycle = req.cycle.as_ref().map(|c| {
        let resolve = |p: &str| {
            datasets::resolve(roots, p)
                .ok()
                .map(|r| r.path.to_string_lossy().into_owned())
        };
        let (cycle, held) = crate::cycle::check_cycle(c, cfg, &scenes, resolve, &mut v);
        for (s, h) in scenes.iter_mut().zip(held) {
            s.holdout = h;
        }
        cycle
    });
    if !denied.is_empty() {
        // One message whatever the path: it never says whether the path exists.
        let why = if roots.is_empty() {
            "this coordinator reads no datasets (no dataset root configured): send the scenes \
             inline"
        } else {
            "not under any of the coordinator's dataset roots"
        };
        return Err(Error::PermissionDenied(
            denied
                .iter()
                .map(|f| format!("{f}: {why}"))
                .collect::<Vec<_>>()
                .join("; "),
        ));
    }
    if !v.is_empty() {
        return Err(v.into());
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
        shard_sizing: cfg.shard_sizing(),
        origin: None,
        augment: true,
        cycle,
    })
}

/// A scene's listed combinations, checked against its `m` agents and sorted (None inside:
/// all 2^m); the outer None when they are invalid (recorded in `v`).
fn combinations(
    s: &pb::SceneInput,
    m: usize,
    path: &str,
    v: &mut Violations,
) -> Option<Option<Vec<u64>>> {
    if s.combinations.is_empty() {
        return Some(None);
    }
    let field = format!("{path}.combinations");
    if s.log_replay {
        v.push(
            field,
            "must be empty for a log-replay scene (it has no DRF agents)",
        );
        return None;
    }
    let n = 1u64 << m;
    let mut list = s.combinations.clone();
    if let Some((i, c)) = list.iter().enumerate().find(|(_, c)| **c >= n) {
        v.push(
            format!("{field}[{i}]"),
            format!("{c} is not below 2^{m} = {n} (the scene has {m} DRF agents)"),
        );
        return None;
    }
    list.sort_unstable();
    if let Some(w) = list.windows(2).find(|w| w[0] == w[1]) {
        v.push(field, format!("combination {} is listed twice", w[0]));
        return None;
    }
    Some(Some(list))
}

/// The window a dataset reference names, read through `resolved` (below its root). Errors name
/// files by the client's reference, never by the server's paths.
fn dataset_scene(
    d: &pb::DatasetSceneRef,
    resolved: &Resolved,
    window: &ScenarioConfig,
    path: &str,
    source: &mut SceneSource,
    v: &mut Violations,
) -> Option<Scenario> {
    let key = resolved.path.to_string_lossy();
    let files = resolved.files.clone();
    let shown = std::path::PathBuf::from(&d.dataset_path);
    let open = move || ZarrDataset::open_in(files, shown);
    match source.window_in(&key, d.scene_index, d.start_frame as usize, window, open) {
        Ok(s) => Some(s),
        Err(SourceError::Open(e)) => {
            v.push(
                format!("{path}.dataset.dataset_path"),
                format!("cannot read the dataset: {e}"),
            );
            None
        }
        Err(SourceError::Scene(e @ WindowError::Cut(_))) => {
            v.push(format!("{path}.dataset.start_frame"), e.to_string());
            None
        }
        Err(SourceError::Scene(e)) => {
            v.push(format!("{path}.dataset.scene_index"), e.to_string());
            None
        }
    }
}
