//! The policy's error type: every failure names the file, field or value involved.

use std::path::PathBuf;

/// Anything that can go wrong building, training, saving or loading a policy.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("tensor operation failed: {0}")]
    Candle(candle_core::Error),
    #[error("invalid configuration `{field}`: {reason}")]
    InvalidConfig { field: &'static str, reason: String },
    #[error("{path}: {cause}")]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("{path}: malformed manifest: {cause}")]
    Manifest {
        path: PathBuf,
        cause: serde_json::Error,
    },
    #[error("{path}: manifest format version {found}, this build reads version {expected}")]
    ManifestVersion {
        path: PathBuf,
        found: u32,
        expected: u32,
    },
    #[error(
        "{path}: SHA-256 {actual} does not match the manifest's {expected} (corrupted or replaced file)"
    )]
    HashMismatch {
        path: PathBuf,
        expected: String,
        actual: String,
    },
    #[error("{path}: checkpoint does not match: {reason}")]
    Mismatch { path: PathBuf, reason: String },
    #[error("{path}: weights do not fit the manifest's architecture: {reason}")]
    Weights { path: PathBuf, reason: String },
    #[error("no training windows: {reason}")]
    NoData { reason: String },
    #[error(transparent)]
    Rollout(#[from] drfsearch_sim::rollout::RolloutError),
    #[error(transparent)]
    Dagger(#[from] drfsearch_sim::augment::DaggerError),
}

// By hand rather than `#[from]`, which would also make the error its `source()`: the
// message already states it.
impl From<candle_core::Error> for Error {
    fn from(e: candle_core::Error) -> Self {
        Self::Candle(e)
    }
}

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            cause: source,
        }
    }
}
