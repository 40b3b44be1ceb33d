//! The worker's errors: [`WorkerError`] ends the process (bad config, the coordinator refusing
//! registration); [`ShardError`] ends one shard and becomes a `ShardFailure` through the one
//! conversion below, which decides whether another attempt may succeed, unless it is no
//! failure of the shard at all ([`ShardError::hands_back`]: the worker stopping, a coordinator
//! it could not reach) and the lease is handed back instead.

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
    #[error(transparent)]
    Lifecycle(#[from] crate::lifecycle::LifecycleError),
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
    /// The coordinator answered the policy's download with an error (NOT_FOUND, say) or a
    /// malformed stream.
    #[error("fetching policy `{version}`: {reason}")]
    PolicyFetch {
        version: PolicyVersion,
        reason: String,
    },
    /// The policy could not be downloaded because the coordinator could not be reached or went
    /// away mid-stream (a transport error, UNAVAILABLE, a deadline): nothing is known against
    /// the shard or the policy, so the lease is handed back, not failed.
    #[error("fetching policy `{version}`: the coordinator is unreachable ({reason})")]
    PolicyUnreachable {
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
            | ShardError::PolicyUnreachable { .. }
            | ShardError::PolicyHash { .. }
            | ShardError::CacheIo { .. }
            | ShardError::ScenarioNotHeld { .. }
            | ShardError::Crashed(_)
            | ShardError::Shutdown => true,
            ShardError::Search(e) => matches!(e, SearchError::ThreadPool(_)),
        }
    }

    /// True when the shard did not fail at all: the worker is stopping, or the coordinator
    /// could not be reached to fetch the policy (an outage, a restart). Such a lease is handed
    /// back (a `HandBack`, which costs the shard no attempt), never reported as a failure: a
    /// coordinator restart must not spend an attempt of every shard whose policy a worker was
    /// fetching.
    pub fn hands_back(&self) -> bool {
        matches!(
            self,
            ShardError::PolicyUnreachable { .. } | ShardError::Shutdown
        )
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
        assert!(!hash.hands_back(), "wrong weights are the policy's fault");
        assert!(pb::ShardFailure::from(&ShardError::Shutdown).retryable);
        assert!(ShardError::Shutdown.hands_back());
        let unreachable = ShardError::PolicyUnreachable {
            version: "il-v1".into(),
            reason: "connection refused".into(),
        };
        assert!(unreachable.hands_back());
        let refused = ShardError::PolicyFetch {
            version: "il-v1".into(),
            reason: "not found".into(),
        };
        assert!(!refused.hands_back());
    }
}
