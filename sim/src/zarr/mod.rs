//! Reading and writing the Lyft Prediction Dataset's zarr v2 layout.

pub mod records;

pub use records::{AgentRecord, FrameRecord, SceneRecord, TrafficLightFaceRecord};

/// A whole dataset in memory: what the writer takes and what `read_all` returns.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DatasetContents {
    pub scenes: Vec<SceneRecord>,
    pub frames: Vec<FrameRecord>,
    pub agents: Vec<AgentRecord>,
    pub traffic_light_faces: Vec<TrafficLightFaceRecord>,
}
