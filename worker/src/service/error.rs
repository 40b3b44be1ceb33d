//! The worker's errors: [`WorkerError`] ends the process (bad config, the coordinator refusing
//! registration); [`ShardError`] ends one shard and becomes a `ShardFailure` through the one
//! conversion below, which decides whether another attempt may succeed.

use drfsearch_proto::v1 as pb;
use drfsearch_sim::search::SearchError;

use super::config::WorkerConfigError;
use super::ids::{BatchId, PolicyVersion, SceneId};

/// Why the worker process stopped.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error(transparent)]
    Config(#[from] WorkerConfigError),
    /// The coordinator's address, token or TLS settings cannot be used.
    #[error(transparent)]
    Connect(#[from] drfsearch_proto::client::ClientError),
    /// Registration failed for good (wrong protocol version, invalid request).
    #[error("registering with the coordinator: {0}")]
    Register(tonic::Status),
    #[error("the coordinator speaks protocol {coordinator}, this worker {worker}")]
    Protocol { coordinator: u32, worker: u32 },
    #[error("creating the policy cache `{path}`: {cause}")]
    Cache {
        path: std::path::PathBuf,
        cause: std::io::Error,
    },
}

/// Why one shard could not be completed.
#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    /// The lease itself is malformed (a field of the wire message, with its path).
    #[error("lease field `{field}`: {reason}")]
    Lease { field: String, reason: String },
    /// The policy could not be downloaded (coordinator unreachable, stream cut).
    #[error("fetching policy `{version}`: {reason}")]
    PolicyFetch {
        version: PolicyVersion,
        reason: String,
    },
    /// The downloaded weights do not hash to what the lease names.
    #[error("policy `{version}`: weights hash to {actual}, the lease names {expected}")]
    PolicyHash {
        version: PolicyVersion,
        expected: String,
        actual: String,
    },
    /// The policy's manifest or weights cannot be turned into a policy.
    #[error("loading policy `{version}`: {reason}")]
    PolicyLoad {
        version: PolicyVersion,
        reason: String,
    },
    #[error("policy cache `{path}`: {cause}")]
    CacheIo {
        path: std::path::PathBuf,
        cause: std::io::Error,
    },
    #[error("search: {0}")]
    Search(SearchError),
    /// The lease left out the scenario window of a scene this worker does not hold (a
    /// coordinator that ignored the poll's `cached_scenes`); a new lease carries it.
    #[error("the lease has no scenario window and scene {scene} of batch {batch} is not cached")]
    ScenarioNotHeld { batch: BatchId, scene: SceneId },
    /// The unroll panicked or its thread was lost.
    #[error("the shard's thread failed: {0}")]
    Crashed(String),
    /// The worker is shutting down and the drain timeout passed.
    #[error("worker shutting down before the shard finished")]
    Shutdown,
}

// By hand rather than `#[from]`, which would also make the error its `source()`: the
// message already states it.
impl From<SearchError> for ShardError {
    fn from(e: SearchError) -> Self {
        Self::Search(e)
    }
}

impl ShardError {
    /// True when another attempt (here or on another worker) may succeed.
    pub fn retryable(&self) -> bool {
        match self {
            ShardError::Lease { .. } | ShardError::PolicyLoad { .. } => false,
            ShardError::PolicyFetch { .. }
            | ShardError::PolicyHash { .. }
            | ShardError::CacheIo { .. }
            | ShardError::ScenarioNotHeld { .. }
            | ShardError::Crashed(_)
            | ShardError::Shutdown => true,
            ShardError::Search(e) => matches!(e, SearchError::ThreadPool(_)),
        }
    }
}

impl From<&ShardError> for pb::ShardFailure {
    fn from(e: &ShardError) -> Self {
        pb::ShardFailure {
            retryable: e.retryable(),
            reason: e.to_string(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failures_keep_the_reason_and_say_whether_to_retry() {
        let lease = ShardError::Lease {
            field: "scenario.frames".into(),
            reason: "empty".into(),
        };
        let f = pb::ShardFailure::from(&lease);
        assert!(!f.retryable);
        assert_eq!(f.reason, "lease field `scenario.frames`: empty");

        let f = pb::ShardFailure::from(&ShardError::Crashed("panicked".into()));
        assert!(f.retryable);
        assert!(f.reason.contains("panicked"));

        let range = ShardError::Search(SearchError::Range {
            start: 4,
            end: 9,
            total: 8,
            agents: 3,
        });
        let f = pb::ShardFailure::from(&range);
        assert!(!f.retryable, "a bad range fails the same way everywhere");
        assert!(f.reason.contains("4..9"), "{}", f.reason);

        let hash = ShardError::PolicyHash {
            version: "il-v1".into(),
            expected: "aa".into(),
            actual: "bb".into(),
        };
        assert!(pb::ShardFailure::from(&hash).retryable);
        assert!(pb::ShardFailure::from(&ShardError::Shutdown).retryable);
    }
}
