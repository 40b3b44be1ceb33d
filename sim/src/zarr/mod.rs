//! Reading and writing the Lyft Prediction Dataset's zarr v2 layout.
//!
//! A dataset is a zarr group of four one-dimensional arrays of packed records (scenes, frames,
//! agents, traffic light faces), chunked and compressed with blosc-1 LZ4 (see
//! `docs/LYFT_FORMAT.md`). The pieces:
//!
//! - [`records`] — the record types and their byte layouts;
//! - [`blosc`] — our own blosc-1 frame codec on top of `lz4_flex`;
//! - [`meta`] — `.zgroup` / `.zattrs` / `.zarray` parsing and writing;
//! - [`array`](mod@array) — one lazily read array with a small chunk cache;
//! - [`dataset`] — [`ZarrDataset`], scene loading and whole reads;
//! - [`writer`] — [`write_dataset`] and its options;
//! - [`error`] — [`ZarrError`], which always names the file at fault;
//! - [`fingerprint`](mod@fingerprint) — which dataset a pick, a checkpoint or an export came from.

pub mod array;
pub mod blosc;
pub mod dataset;
pub mod error;
pub mod files;
pub mod fingerprint;
pub mod inventory;
pub mod meta;
pub mod records;
pub(crate) mod validate;
pub mod writer;

#[cfg(test)]
mod tests;

pub use array::ZarrArray;
pub use dataset::{ZarrDataset, check_contents};
pub use error::{IntervalProblem, ZarrError};
pub use files::{Files, Folder};
pub use fingerprint::fingerprint;
pub use records::{AgentRecord, FrameRecord, Record, SceneRecord, TrafficLightFaceRecord};
pub use writer::{ChunkSizes, Compression, WriteOptions, write_dataset, write_dataset_with_attrs};

/// A whole dataset in memory: what the writer takes and what `read_all` returns.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DatasetContents {
    pub scenes: Vec<SceneRecord>,
    pub frames: Vec<FrameRecord>,
    pub agents: Vec<AgentRecord>,
    pub traffic_light_faces: Vec<TrafficLightFaceRecord>,
}
