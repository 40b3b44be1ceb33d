//! A seeded generator of synthetic urban driving scenes, written as Lyft dataset records.
//!
//! The search and the trainer need many scenes with dense, interacting traffic around the ego;
//! the real sample has one. [`generate`] produces any number of scenes as
//! [`DatasetContents`] in exactly the Lyft layout (see `docs/LYFT_FORMAT.md`), ready for
//! [`crate::zarr::write_dataset`] or for [`crate::scene::Scene::from_records`].
//!
//! # Determinism
//! Scene `i` is simulated with its own RNG, ChaCha8 seeded with [`SynthConfig::seed`] on stream
//! `i`, so it depends only on the config and `i`: the first 3 scenes of a 10-scene dataset are
//! bit-identical to a 3-scene dataset. Scenes are generated in parallel (rayon) and
//! concatenated in index order.
//!
//! # Coordinates
//! World frame in metres, yaw counter-clockwise from +x, right-hand traffic. Each scene is
//! built in its own local frame (below) and then rotated by a random angle and shifted by a
//! random offset of up to 3 km, so scenes do not share coordinates. The ego rotation is
//! `world_from_ego`, a yaw about z; the ego's z is 0. Velocities are world-frame m/s (speed
//! along the heading); timestamps step by exactly 100 ms.
//!
//! # Layouts
//! - **Straight road**: a two-way road along local x with 2-4 lanes per direction
//!   ([`SynthConfig::lanes_per_direction`]) of 3.3-3.7 m; the ego drives one of the eastbound
//!   lanes. The road reaches 200 m beyond the ego's whole drive at both ends.
//! - **Four-way intersection** of two such roads (lane counts drawn per road), with arms long
//!   enough for the ego's approach and exit. Every incoming lane carries one movement: the
//!   innermost lane may be a left-turn lane and the outermost a right-turn lane (each with odds
//!   1/2), the others go straight. Connectors are straight lines or tangent circular arcs
//!   (radius 7.5 m or more). The ego starts 10-100 m (at the first recorded frame) before its
//!   stop line on a random lane, so it goes straight or turns with that lane (a left-turn lane
//!   only in about 15 % of the scenes where another lane exists).
//!
//! # Traffic rules
//! - Vehicles (cars, some vans, trucks and buses; heavy vehicles only on through lanes) follow
//!   their lane centre line with the Intelligent Driver Model (standard parameters, desired
//!   speed drawn per vehicle around a per-scene flow speed close to the ego's), against the
//!   next vehicle ahead on the same path, the ego included. The ego is simulated the same way
//!   with its own desired speed ([`SynthConfig::ego_speed`]). Nobody changes lanes.
//! - Vehicles arrive at the road ends as a Poisson stream at the configured density and leave
//!   at the far ends; the map starts populated and is simulated for
//!   [`SynthConfig::warmup_s`] before the first recorded frame.
//! - Intersection: a fixed-cycle two-phase signal (east-west, then north-south; amber 3 s,
//!   all red 2 s). The ego's road is the main road (green 24-32 s, the other 8-12 s), and its
//!   green starts 4-10 s before the ego would reach its stop line in free flow. Arrivals on
//!   each approach are capped at 3/4 of what its green can discharge (a third of that for
//!   left-turn lanes), so queues stay bounded. On top of it, conflict-zone reservation: a vehicle enters the box only with a
//!   reservation, which it takes close to its stop line when its light is green (or amber and
//!   it cannot stop), no route whose swept area overlaps its own holds one, and the exit lane
//!   has room; left turns also wait for a [`GAP_TIME`] gap in conflicting traffic
//!   with a green. It releases the reservation once its rear has left the box. Without one,
//!   its stop line is a stationary IDM obstacle.
//! - Guarantee: the IDM minimum gap (2-3 m) keeps vehicles apart, and a hard clamp ensures
//!   that no move ever brings a vehicle within [`HARD_GAP`] of its leader or over a
//!   stop line without a reservation; routes are laid out so that waiting and released
//!   vehicles stay clear of other routes' reserved areas. In pure log replay the ego therefore
//!   touches nobody and vehicles never overlap (tested per frame over many scenes).
//! - Pedestrians walk along (or stand on) the sidewalks beside the road near the ego's route;
//!   they never step onto the carriageway (no crosswalk crossing is modelled).
//!
//! # Records
//! Only agents within [`SynthConfig::perception_radius`] of the ego are recorded in a frame,
//! in track-id order; track ids are unique per scene and numbered from 1 in order of first
//! appearance. Label probabilities put 0.62-0.97 on the true class and spread the rest over
//! classes it is confused with. There are no traffic-light faces (every interval is `[0, 0]`).

mod agents;
mod config;
mod generator;
mod idm;
mod layout;
mod path;
mod pedestrians;
mod traffic;

#[cfg(test)]
mod tests;

use rayon::prelude::*;

pub use config::{
    Bounds, ConfigError, LayoutMix, MAX_FRAMES_PER_SCENE, MIN_FRAMES_PER_SCENE, SynthConfig,
};
pub use layout::LayoutKind;
pub use traffic::{GAP_TIME, HARD_GAP};

use crate::zarr::DatasetContents;

/// Why a dataset could not be generated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SynthError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("synth: scene index {index} is outside the {num_scenes} scenes configured")]
    SceneIndex { index: usize, num_scenes: usize },
}

/// Generates `cfg.num_scenes` scenes as one dataset.
pub fn generate(cfg: &SynthConfig) -> Result<DatasetContents, SynthError> {
    cfg.validate()?;
    let parts: Vec<DatasetContents> = (0..cfg.num_scenes)
        .into_par_iter()
        .map(|i| generator::scene_records(cfg, i).0)
        .collect();
    let mut out = DatasetContents::default();
    for part in parts {
        append(&mut out, part);
    }
    tracing::debug!(
        scenes = out.scenes.len(),
        frames = out.frames.len(),
        agents = out.agents.len(),
        "generated synthetic dataset"
    );
    Ok(out)
}

/// Generates scene `index` of the dataset `cfg` describes, alone: a one-scene dataset whose
/// records equal that scene's records in [`generate`]'s output, with indices starting at 0.
pub fn generate_scene(cfg: &SynthConfig, index: usize) -> Result<DatasetContents, SynthError> {
    cfg.validate()?;
    if index >= cfg.num_scenes {
        return Err(SynthError::SceneIndex {
            index,
            num_scenes: cfg.num_scenes,
        });
    }
    Ok(generator::scene_records(cfg, index).0)
}

/// The layout scene `index` gets (cheap: only the scene's first random draw).
pub fn scene_layout(cfg: &SynthConfig, index: usize) -> Result<LayoutKind, SynthError> {
    cfg.validate()?;
    let mut rng = generator::scene_rng(cfg.seed, index);
    Ok(generator::draw_layout_kind(cfg, &mut rng))
}

/// Appends a dataset with local indices, shifting its intervals.
fn append(out: &mut DatasetContents, part: DatasetContents) {
    let frame_off = out.frames.len() as i64;
    let agent_off = out.agents.len() as i64;
    let face_off = out.traffic_light_faces.len() as i64;
    out.scenes.extend(part.scenes.into_iter().map(|mut s| {
        s.frame_index_interval = s.frame_index_interval.map(|x| x + frame_off);
        s
    }));
    out.frames.extend(part.frames.into_iter().map(|mut f| {
        f.agent_index_interval = f.agent_index_interval.map(|x| x + agent_off);
        f.traffic_light_faces_index_interval =
            f.traffic_light_faces_index_interval.map(|x| x + face_off);
        f
    }));
    out.agents.extend(part.agents);
    out.traffic_light_faces.extend(part.traffic_light_faces);
}
