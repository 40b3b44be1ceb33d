//! The one error type of the zarr reader and writer.
//!
//! Every variant carries the path of the file or folder at fault, so that a message read in a
//! worker's log says which file of which dataset is broken and how, without a backtrace.

use std::path::PathBuf;

use crate::scene::SceneError;

use super::blosc::BloscError;

/// Why a Lyft zarr dataset could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum ZarrError {
    /// An operating-system error while reading or writing `path`.
    #[error("{}: I/O error: {cause}", path.display())]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },

    /// A metadata file (`.zgroup`, `.zarray`) or a chunk file that must exist does not.
    #[error("{}: missing {what}", path.display())]
    Missing { path: PathBuf, what: &'static str },

    /// The path given as a dataset is not a Lyft zarr folder at all: it does not exist, or it
    /// is a file or a folder without a `.zgroup` (`reason` says which, and names the datasets
    /// a folder holds one or two levels down: the folder a dataset was unpacked in).
    #[error("{}: not a Lyft zarr dataset ({reason})", path.display())]
    NotADataset {
        path: PathBuf,
        reason: std::borrow::Cow<'static, str>,
    },

    /// A metadata file exists but is not valid JSON or lacks / mistypes a field.
    #[error("{}: invalid metadata: {problem}", path.display())]
    InvalidMetadata { path: PathBuf, problem: String },

    /// The array uses a compressor, filter or codec option this reader does not implement
    /// (only blosc with LZ4 and byte shuffle 0/1, or no compressor, are supported).
    #[error("{}: unsupported codec: {codec}", path.display())]
    UnsupportedCodec { path: PathBuf, codec: String },

    /// The array's dtype is not the exact packed record layout expected for that array.
    #[error("{}: unsupported dtype: {problem}", path.display())]
    UnsupportedDtype { path: PathBuf, problem: String },

    /// A chunk file could not be decoded (bad blosc header, sizes that do not add up, LZ4 error).
    #[error("{}: corrupt chunk: {cause}", path.display())]
    CorruptChunk { path: PathBuf, cause: BloscError },

    /// An uncompressed chunk file does not hold exactly one chunk of records.
    #[error("{}: raw chunk is {actual} bytes, expected {expected}", path.display())]
    ChunkSize {
        path: PathBuf,
        expected: usize,
        actual: usize,
    },

    /// A record field holds a value that cannot be represented (e.g. an invalid UTF-32 code
    /// point in a string).
    #[error("{}: record {index}, field {field}: {problem}", path.display())]
    CorruptRecord {
        path: PathBuf,
        index: usize,
        field: &'static str,
        problem: String,
    },

    /// An index interval stored in a record (`path` is the array holding the record) points
    /// outside the array it indexes, or does not follow on from the previous record's interval.
    #[error(
        "{}: record {index}'s {field} {}..{} {problem}",
        path.display(), interval[0], interval[1]
    )]
    BadInterval {
        path: PathBuf,
        index: usize,
        field: &'static str,
        interval: [i64; 2],
        problem: IntervalProblem,
    },

    /// A requested record range lies outside an array.
    #[error("{}: records {start}..{end} requested but the array holds {len}", path.display())]
    RangeOutOfBounds {
        path: PathBuf,
        start: usize,
        end: usize,
        len: usize,
    },

    /// `load_scene(index)` with an index past the scenes array.
    #[error("{}: scene {index} requested but the dataset holds {count} scenes", path.display())]
    SceneIndex {
        path: PathBuf,
        index: usize,
        count: usize,
    },

    /// The records of a scene were read but do not form a valid scene.
    #[error("{}: {cause}", path.display())]
    Scene { path: PathBuf, cause: SceneError },

    /// The contents given to the writer cannot be stored in the format (a string longer than
    /// 16 characters, a NUL character in a string).
    #[error("{}: cannot write {array} record {index}, field {field}: {problem}", path.display())]
    InvalidContents {
        path: PathBuf,
        array: &'static str,
        index: usize,
        field: &'static str,
        problem: String,
    },

    /// The writer's target folder exists and is not empty, and `overwrite` was not set.
    #[error("{}: directory exists and is not empty (set overwrite to replace it)", path.display())]
    NotEmpty { path: PathBuf },
}

/// What is wrong with an index interval.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum IntervalProblem {
    #[error("is reversed (end before start)")]
    Reversed,
    #[error("is outside the {len} records of {target}")]
    OutOfRange { target: &'static str, len: usize },
    #[error("does not start where the previous record's interval ends ({expected})")]
    NotContiguous { expected: i64 },
}

impl ZarrError {
    /// The file or folder the error is about.
    pub fn path(&self) -> &std::path::Path {
        match self {
            Self::Io { path, .. }
            | Self::Missing { path, .. }
            | Self::NotADataset { path, .. }
            | Self::InvalidMetadata { path, .. }
            | Self::UnsupportedCodec { path, .. }
            | Self::UnsupportedDtype { path, .. }
            | Self::CorruptChunk { path, .. }
            | Self::ChunkSize { path, .. }
            | Self::CorruptRecord { path, .. }
            | Self::BadInterval { path, .. }
            | Self::RangeOutOfBounds { path, .. }
            | Self::SceneIndex { path, .. }
            | Self::Scene { path, .. }
            | Self::InvalidContents { path, .. }
            | Self::NotEmpty { path } => path,
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            cause: source,
        }
    }
}
