//! The four record types of a Lyft zarr dataset, as plain Rust values.
//!
//! Field names follow l5kit; byte layouts are in `LYFT_FORMAT.md` and in the
//! `decode`/`encode` functions of this module.

use serde::{Deserialize, Serialize};

/// Number of label classes in `label_probabilities` (see [`crate::scene::AgentClass`]).
pub const NUM_LABELS: usize = 17;

/// One logged scene: a contiguous run of frames from one vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneRecord {
    /// Half-open `[start, end)` range of global frame indices.
    pub frame_index_interval: [i64; 2],
    /// Vehicle name, at most 16 characters.
    pub host: String,
    /// Nanoseconds; does not necessarily match the frames' timestamps.
    pub start_time: i64,
    pub end_time: i64,
}

/// One 10 Hz frame: the ego pose and the agents seen at that instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// Nanoseconds.
    pub timestamp: i64,
    /// Half-open range of global agent indices.
    pub agent_index_interval: [i64; 2],
    /// Half-open range of global traffic-light-face indices.
    pub traffic_light_faces_index_interval: [i64; 2],
    /// Metres, world frame.
    pub ego_translation: [f64; 3],
    /// Row-major world_from_ego rotation.
    pub ego_rotation: [[f64; 3]; 3],
}

/// One agent observation in one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentRecord {
    /// Metres, world frame.
    pub centroid: [f64; 2],
    /// (length, width, height) in metres.
    pub extent: [f32; 3],
    /// Radians, counter-clockwise from +x.
    pub yaw: f32,
    /// m/s, world frame (often exactly zero in the real data: derive speeds from positions).
    pub velocity: [f32; 2],
    pub track_id: u64,
    /// Probabilities over the 17 Lyft labels; they sum to 1 and are not one-hot.
    pub label_probabilities: [f32; NUM_LABELS],
}

/// One traffic-light face observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrafficLightFaceRecord {
    pub face_id: String,
    pub traffic_light_id: String,
    /// [active, inactive, unknown] probabilities.
    pub traffic_light_face_status: [f32; 3],
}
