//! Augmented demonstrations: a critical pick replayed with the DRF-controlled ego, checked, and
//! written as a Lyft-format scene.
//!
//! The critical traffic is rebuilt exactly as the search unrolled it (the pick's M DRF agents
//! with its combination under the binary palette, every other agent on its log) and the ego is
//! a [`DrfEgo`] showing the desired behaviour. A demonstration is accepted when the ego hits
//! nobody and passes the distance-to-reference ("off-road") validator; a rejected one keeps its
//! reason and is never written.
//!
//! Accepted demonstrations become scenes of a zarr with the source's record layout: the
//! logged history frames before the window and the start frame are copied record for record,
//! the simulated frames carry the unrolled ego and agents (log-replayed agents keep their
//! records). Positions are stored as the f64 they were simulated with and the DRF ego's yaw is
//! kept to values the rotation matrix gives back exactly, so the ego's and every agent's
//! position read back bit for bit; agent yaw is an f32 field of the format, so a DRF agent's
//! yaw reads back as its f32 rounding. Provenance (source dataset, scene, start frame,
//! agents, combination, behaviour and its parameters, palette, project version) goes into the
//! group attributes under [`PROVENANCE_KEY`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::drf::{BinaryPalette, DrfTraffic, DrfTrafficError};
use crate::geometry::CollisionKind;
use crate::ids::TrackId;
use crate::metrics::{Metrics, MetricsConfig, Validator, evaluate};
use crate::rollout::{Instance, Rollout, RolloutError, unroll};
use crate::scenario::ScenarioConfig;
use crate::scene::AgentState;
use crate::search::SelectionConfig;
use crate::zarr::{
    AgentRecord, DatasetContents, SceneRecord, WriteOptions, ZarrDataset, ZarrError,
    write_dataset_with_attrs,
};

use super::behaviour::NamedBehaviour;
use super::ego::{DrfEgo, is_followed};
use super::pick::{CriticalPick, PickError, ResolvedPick};

/// The `.zattrs` key holding an augmented dataset's [`Provenance`].
pub const PROVENANCE_KEY: &str = "drfsearch_augmentation";

/// Logged frames written before each demonstration by default (`augment --history`): a pick's
/// start frame needs this many, so `critical` starts its windows no earlier by default.
pub const DEMONSTRATION_HISTORY: usize = 10;

/// How demonstrations are built and checked.
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentConfig {
    /// Logged frames written before each window (the pick's start frame needs this many).
    pub history: usize,
    /// The combination bits' behaviours (the search's palette).
    pub palette: BinaryPalette,
    /// How agents are selected for picks that give only M.
    pub selection: SelectionConfig,
    /// Validator thresholds (the off-road check is `max_distance_to_reference`).
    pub metrics: MetricsConfig,
    /// Keep only demonstrations in which the behaviour's follower rule applied at least once
    /// (the others show the ego's plain DRF driving, not the desired behaviour).
    pub require_rule: bool,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            history: DEMONSTRATION_HISTORY,
            palette: BinaryPalette::default(),
            selection: SelectionConfig::default(),
            metrics: MetricsConfig::default(),
            require_rule: false,
        }
    }
}

/// Why a demonstration was not kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rejection {
    CollisionFront,
    CollisionRear,
    CollisionSide,
    /// The distance-to-reference validator failed.
    OffRoad,
    /// The behaviour's follower rule never applied ([`AugmentConfig::require_rule`]).
    RuleInactive,
}

impl Rejection {
    pub fn as_str(&self) -> &'static str {
        match self {
            Rejection::CollisionFront => "collision_front",
            Rejection::CollisionRear => "collision_rear",
            Rejection::CollisionSide => "collision_side",
            Rejection::OffRoad => "off_road",
            Rejection::RuleInactive => "rule_inactive",
        }
    }

    /// The reason of the earliest failure of `m`, if any (a collision before off-road at the
    /// same step).
    pub fn of(m: &Metrics) -> Option<Rejection> {
        let collision = m.first_any_collision().map(|c| {
            let r = match c.kind {
                CollisionKind::Front => Rejection::CollisionFront,
                CollisionKind::Rear => Rejection::CollisionRear,
                CollisionKind::Side => Rejection::CollisionSide,
            };
            (c.frame, r)
        });
        let off_road = m
            .failures
            .iter()
            .find(|f| f.validator == Validator::DistanceToReference)
            .map(|f| (f.frame, Rejection::OffRoad));
        match (collision, off_road) {
            (Some(c), Some(o)) => Some(if o.0 < c.0 { o.1 } else { c.1 }),
            (c, o) => c.or(o).map(|x| x.1),
        }
    }
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One pick replayed with the DRF ego.
#[derive(Debug, Clone, PartialEq)]
pub struct Demonstration {
    pub pick: CriticalPick,
    pub resolved: ResolvedPick,
    pub rollout: Rollout,
    pub metrics: Metrics,
    /// `None`: accepted.
    pub rejection: Option<Rejection>,
    /// Steps at which the behaviour's follower rule applied.
    pub followed_steps: usize,
}

/// Why augmentation failed (bad input; a rejected demonstration is not an error).
#[derive(Debug, thiserror::Error)]
pub enum AugmentError {
    #[error(transparent)]
    Pick(#[from] PickError),
    #[error("dataset {}: {cause}", path.display())]
    Dataset { path: PathBuf, cause: ZarrError },
    #[error("pick scene {scene} frame {start}: {cause}")]
    Traffic {
        scene: usize,
        start: usize,
        cause: DrfTrafficError,
    },
    #[error("pick scene {scene} frame {start}: {cause}")]
    Rollout {
        scene: usize,
        start: usize,
        cause: RolloutError,
    },
    #[error("{}: {reason}", path.display())]
    Output { path: PathBuf, reason: String },
    #[error("{}: {cause}", path.display())]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
}

/// Replays one resolved pick with `ego` and checks it.
pub fn demonstrate(
    pick: &CriticalPick,
    resolved: ResolvedPick,
    ego: &DrfEgo,
    cfg: &AugmentConfig,
) -> Result<Demonstration, AugmentError> {
    let sc = &resolved.scenario;
    let (scene, start) = (pick.scene, pick.start_frame);
    let params = cfg.palette.assign(pick.combination, resolved.agents.len());
    let traffic =
        DrfTraffic::new(sc, &resolved.agents, &params).map_err(|source| AugmentError::Traffic {
            scene,
            start,
            cause: source,
        })?;
    let rollout = unroll(&mut [Instance::new(sc, traffic)], ego)
        .map_err(|source| AugmentError::Rollout {
            scene,
            start,
            cause: source,
        })?
        .remove(0);
    let metrics = evaluate(sc, &rollout, &cfg.metrics);
    let followed_steps = match &ego.behaviour().when_followed {
        None => 0,
        Some(rule) => {
            let mut agents = Vec::new();
            (0..rollout.steps)
                .filter(|&t| {
                    agents.clear();
                    rollout.for_each_agent(sc, t, |a, _| agents.push(*a));
                    is_followed(rule, &rollout.ego[t], &agents)
                })
                .count()
        }
    };
    Ok(Demonstration {
        pick: pick.clone(),
        followed_steps,
        rejection: Rejection::of(&metrics)
            .or((cfg.require_rule && followed_steps == 0).then_some(Rejection::RuleInactive)),
        resolved,
        rollout,
        metrics,
    })
}

/// Resolves and replays every pick against the scenes of `dataset` (each scene loaded once),
/// in parallel; results in pick order. Any bad pick fails the whole call before anything is
/// unrolled.
pub fn demonstrate_all(
    dataset: &ZarrDataset,
    picks: &[CriticalPick],
    ego: &DrfEgo,
    cfg: &AugmentConfig,
) -> Result<Vec<Demonstration>, AugmentError> {
    demonstrate_all_with(dataset, picks, ego, cfg, &|| {})
}

/// [`demonstrate_all`], calling `on_done` once per finished demonstration (from the worker
/// threads, in any order): for progress reports.
pub fn demonstrate_all_with(
    dataset: &ZarrDataset,
    picks: &[CriticalPick],
    ego: &DrfEgo,
    cfg: &AugmentConfig,
    on_done: &(dyn Fn() + Sync),
) -> Result<Vec<Demonstration>, AugmentError> {
    let path = dataset.path().to_path_buf();
    let mut scenes = BTreeMap::new();
    for p in picks {
        if let std::collections::btree_map::Entry::Vacant(e) = scenes.entry(p.scene) {
            e.insert(
                dataset
                    .load_scene(p.scene)
                    .map_err(|source| AugmentError::Dataset {
                        path: path.clone(),
                        cause: source,
                    })?,
            );
        }
    }
    // The unroll uses the window exactly as the search cut it (its history, which a DRF
    // agent's desired speed reads, and its future, which the paths run on); only the written
    // scene keeps `cfg.history` logged frames before it.
    let search = ScenarioConfig::default();
    let resolved = picks
        .iter()
        .map(|p| {
            if p.start_frame < cfg.history {
                return Err(PickError::History {
                    scene: p.scene,
                    start: p.start_frame,
                    needed: cfg.history,
                });
            }
            p.resolve(
                &scenes[&p.scene],
                search.history,
                search.future,
                &cfg.selection,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    picks
        .par_iter()
        .zip(resolved)
        .map(|(p, r)| {
            let d = demonstrate(p, r, ego, cfg);
            on_done();
            d
        })
        .collect()
}

/// One written scene's origin.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneProvenance {
    /// Scene index in the augmented dataset.
    pub scene: usize,
    pub source_scene: usize,
    pub start_frame: usize,
    pub steps: usize,
    /// Logged frames before the window (frame `history` of the scene is step 0).
    pub history: usize,
    pub agents: Vec<TrackId>,
    pub combination: u64,
}

/// What an augmented dataset's `.zattrs` records under [`PROVENANCE_KEY`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub project_version: String,
    pub source_dataset: String,
    pub behaviour: NamedBehaviour,
    pub palette: BinaryPalette,
    pub scenes: Vec<SceneProvenance>,
    /// Rejected demonstrations by reason (never written).
    pub rejected: BTreeMap<String, usize>,
}

impl Provenance {
    /// The provenance of an augmented dataset, `None` for any other dataset.
    pub fn read(dataset: &ZarrDataset) -> Result<Option<Provenance>, AugmentError> {
        let path = dataset.path().to_path_buf();
        let attrs = dataset
            .attributes()
            .map_err(|source| AugmentError::Dataset {
                path: path.clone(),
                cause: source,
            })?;
        attrs
            .get(PROVENANCE_KEY)
            .map(|v| {
                serde_json::from_value(v.clone()).map_err(|e| AugmentError::Output {
                    path: path.join(".zattrs"),
                    reason: format!("{PROVENANCE_KEY}: {e}"),
                })
            })
            .transpose()
    }
}

/// The counts of a set of demonstrations.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AugmentSummary {
    pub picks: usize,
    pub accepted: usize,
    pub rejected: BTreeMap<String, usize>,
    /// Simulated steps of all demonstrations, and those where the follower rule applied.
    pub steps: usize,
    pub followed_steps: usize,
    /// Demonstrations where the rule applied at least once.
    pub followed_demonstrations: usize,
    /// Demonstrations that count as aggressive driving (the ego's perceived risk, as in
    /// Table 2's column).
    pub aggressive_driving: usize,
}

impl AugmentSummary {
    pub fn of(demos: &[Demonstration]) -> Self {
        let mut s = AugmentSummary {
            picks: demos.len(),
            ..Default::default()
        };
        for d in demos {
            s.steps += d.rollout.steps;
            s.followed_steps += d.followed_steps;
            s.followed_demonstrations += usize::from(d.followed_steps > 0);
            s.aggressive_driving += usize::from(d.metrics.aggressive_driving);
            match d.rejection {
                None => s.accepted += 1,
                Some(r) => *s.rejected.entry(r.as_str().to_string()).or_default() += 1,
            }
        }
        s
    }
}

/// A world-from-ego rotation about z, as the dataset stores it.
pub fn yaw_rotation(yaw: f64) -> [[f64; 3]; 3] {
    let (s, c) = yaw.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

/// The yaw nearest `yaw` that [`yaw_rotation`] stores exactly: the reader's
/// `atan2(sin, cos)` gives it back bit for bit.
pub fn representable_yaw(yaw: f64) -> f64 {
    let mut y = yaw;
    for _ in 0..8 {
        let r = yaw_rotation(y);
        let back = r[1][0].atan2(r[0][0]);
        if back.to_bits() == y.to_bits() {
            return y;
        }
        y = back;
    }
    y
}

/// The records of the accepted demonstrations, one scene each, in order, built from the source
/// dataset's records with `history` logged frames before each window. Returns the contents and
/// each scene's provenance.
pub fn demonstration_contents(
    source: &ZarrDataset,
    demos: &[&Demonstration],
    history: usize,
) -> Result<(DatasetContents, Vec<SceneProvenance>), AugmentError> {
    let path = source.path().to_path_buf();
    let ds_err = |source| AugmentError::Dataset {
        path: path.clone(),
        cause: source,
    };
    let mut out = DatasetContents::default();
    let mut prov = Vec::with_capacity(demos.len());
    for (k, d) in demos.iter().enumerate() {
        if d.pick.start_frame < history {
            return Err(PickError::History {
                scene: d.pick.scene,
                start: d.pick.start_frame,
                needed: history,
            }
            .into());
        }
        let scene_rec = source.scene(d.pick.scene).map_err(ds_err)?;
        let f0 = scene_rec.frame_index_interval[0] as usize;
        let first = f0 + d.pick.start_frame - history;
        let last = f0 + d.pick.start_frame + d.rollout.steps;
        let frames = source.frames(first..last + 1).map_err(ds_err)?;
        let a0 = frames[0].agent_index_interval[0] as usize;
        let a1 = frames[frames.len() - 1].agent_index_interval[1] as usize;
        let agents = source.agents(a0..a1).map_err(ds_err)?;
        let frame_start = out.frames.len() as i64;
        // Records of the controlled tracks at step 0: extent and labels for any frame that
        // lacks them.
        let start_rec = &frames[history];
        let controlled = &d.rollout.controlled;
        let template: Vec<Option<AgentRecord>> = controlled
            .iter()
            .map(|id| {
                agents[start_rec.agent_index_interval[0] as usize - a0
                    ..start_rec.agent_index_interval[1] as usize - a0]
                    .iter()
                    .find(|a| a.track_id == id.0)
                    .cloned()
            })
            .collect();
        for (i, f) in frames.iter().enumerate() {
            let recs = &agents
                [f.agent_index_interval[0] as usize - a0..f.agent_index_interval[1] as usize - a0];
            let lo = out.agents.len() as i64;
            let mut frame = f.clone();
            if i <= history {
                out.agents.extend(recs.iter().cloned());
            } else {
                let t = i - history;
                let ego = d.rollout.ego[t];
                frame.ego_translation = [ego.x, ego.y, f.ego_translation[2]];
                frame.ego_rotation = yaw_rotation(ego.yaw);
                let sim = d.rollout.controlled_at(t);
                let mut seen = vec![false; controlled.len()];
                for r in recs {
                    match controlled.iter().position(|id| id.0 == r.track_id) {
                        Some(j) => {
                            seen[j] = true;
                            out.agents.push(simulated_record(r, &sim[j]));
                        }
                        None => out.agents.push(r.clone()),
                    }
                }
                for (j, s) in sim.iter().enumerate() {
                    if let (false, Some(r)) = (seen[j], &template[j]) {
                        out.agents.push(simulated_record(r, s));
                    }
                }
            }
            frame.agent_index_interval = [lo, out.agents.len() as i64];
            frame.traffic_light_faces_index_interval = [0, 0];
            out.frames.push(frame);
        }
        out.scenes.push(SceneRecord {
            frame_index_interval: [frame_start, out.frames.len() as i64],
            host: scene_rec.host.clone(),
            start_time: frames[0].timestamp,
            end_time: frames[frames.len() - 1].timestamp,
        });
        prov.push(SceneProvenance {
            scene: k,
            source_scene: d.pick.scene,
            start_frame: d.pick.start_frame,
            steps: d.rollout.steps,
            history,
            agents: controlled.clone(),
            combination: d.pick.combination,
        });
    }
    Ok((out, prov))
}

/// A DRF agent's record at its simulated state (extent, track and labels from `logged`).
fn simulated_record(logged: &AgentRecord, s: &AgentState) -> AgentRecord {
    let (sn, cs) = s.yaw.sin_cos();
    AgentRecord {
        centroid: [s.position.x, s.position.y],
        yaw: s.yaw as f32,
        velocity: [(s.speed * cs) as f32, (s.speed * sn) as f32],
        ..logged.clone()
    }
}

/// Writes the accepted demonstrations of `demos` as a zarr at `out` with their provenance
/// (the rejected ones are only counted). Nothing partial is left behind: the dataset is
/// written to a temporary folder beside `out` and renamed; an existing `out` is an error
/// unless `overwrite`.
pub fn write_demonstrations(
    out: &Path,
    source: &ZarrDataset,
    demos: &[Demonstration],
    behaviour: &NamedBehaviour,
    cfg: &AugmentConfig,
    overwrite: bool,
) -> Result<Provenance, AugmentError> {
    if out.exists() && !overwrite {
        return Err(AugmentError::Output {
            path: out.to_path_buf(),
            reason: "exists (pass overwrite to replace it)".into(),
        });
    }
    let accepted: Vec<&Demonstration> = demos.iter().filter(|d| d.rejection.is_none()).collect();
    if accepted.is_empty() {
        return Err(AugmentError::Output {
            path: out.to_path_buf(),
            reason: format!(
                "no demonstration was accepted ({} rejected), nothing to write",
                demos.len()
            ),
        });
    }
    let (contents, scenes) = demonstration_contents(source, &accepted, cfg.history)?;
    let provenance = Provenance {
        project_version: env!("CARGO_PKG_VERSION").to_string(),
        source_dataset: source.path().display().to_string(),
        behaviour: behaviour.clone(),
        palette: cfg.palette.clone(),
        scenes,
        rejected: AugmentSummary::of(demos).rejected,
    };
    let mut attrs = serde_json::Map::new();
    attrs.insert(
        PROVENANCE_KEY.to_string(),
        serde_json::to_value(&provenance).map_err(|e| AugmentError::Output {
            path: out.to_path_buf(),
            reason: e.to_string(),
        })?,
    );
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "augmented".into());
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|source| AugmentError::Io {
        path: parent.to_path_buf(),
        cause: source,
    })?;
    let tmp = parent.join(format!(".{name}.partial-{}", std::process::id()));
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| AugmentError::Io {
            path,
            cause: source,
        }
    };
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    let written = write_dataset_with_attrs(&tmp, &contents, &WriteOptions::default(), &attrs);
    if let Err(source) = written {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(AugmentError::Dataset {
            path: tmp,
            cause: source,
        });
    }
    if out.exists() {
        std::fs::remove_dir_all(out).map_err(io(out))?;
    }
    crate::files::persist(&tmp, out).map_err(io(out))?;
    tracing::info!(
        path = %out.display(),
        scenes = accepted.len(),
        rejected = demos.len() - accepted.len(),
        "wrote augmented demonstrations"
    );
    Ok(provenance)
}
