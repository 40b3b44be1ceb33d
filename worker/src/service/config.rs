//! The worker process's configuration (`drfsearch worker` flags map onto it): where the
//! coordinator is, how many shards run at once, how often to poll, where policies are cached and
//! how long a drain may take. `Default` is a working single-machine setup; [`WorkerConfig::validate`]
//! rejects values that cannot work, naming the field.

use std::path::PathBuf;
use std::time::Duration;

/// Why a worker configuration was rejected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("worker config `{field}`: {reason}")]
pub struct WorkerConfigError {
    pub field: &'static str,
    pub reason: String,
}

/// Settings of one search worker process.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkerConfig {
    /// The coordinator's gRPC endpoint (`http://host:port`).
    pub coordinator: String,
    /// Free-form name for the coordinator's logs and dashboards (host or pod name).
    pub name: String,
    /// Shards run at once (each on its own blocking thread).
    pub capacity: u32,
    /// Leases held ready beyond `capacity`: the next shard is leased while the current ones
    /// run, so a worker never idles through the report and poll round trips between shards.
    /// Their leases are heartbeated like running ones; a drain hands them back at once.
    pub prefetch: u32,
    /// Longest wait between polls while shards run: the poll is the heartbeat, so this is
    /// clamped below a third of the coordinator's lease duration.
    pub poll_interval: Duration,
    /// Longest wait between polls while idle, whatever the coordinator suggests.
    pub max_poll_wait: Duration,
    /// How long a poll with free slots and nothing queued may wait on the coordinator for
    /// work (a long poll, never longer than the heartbeat interval nor half `rpc_timeout`;
    /// the coordinator caps it at its idle poll interval): an idle worker hears of a batch as soon as it is submitted.
    /// Zero: polls are answered at once and an idle worker sleeps the coordinator's suggested
    /// wait between them.
    pub poll_wait: Duration,
    /// Where fetched policy weights are cached, one folder per version and hash.
    pub policy_cache_dir: PathBuf,
    /// CPU threads of a neural policy's forward pass (1 = single-threaded, 0 = all cores).
    pub threads: usize,
    /// Combinations unrolled together in one batched call of the policy.
    pub batch: usize,
    /// How long in-flight shards may run after shutdown is requested before they are handed
    /// back to the coordinator as retryable failures.
    pub drain_timeout: Duration,
    /// Timeout of one RPC (polls, completions, connection attempts).
    pub rpc_timeout: Duration,
    /// Scenes whose decoded scenario window is kept between leases (listed in every poll, so
    /// their later leases come without it); 0 keeps none. At most
    /// [`drfsearch_proto::MAX_CACHED_SCENES`].
    pub scenario_cache: usize,
    /// The worker token and TLS settings (`https://` URLs, a client certificate for mutual
    /// TLS) it connects with; none by default (`up` on loopback).
    pub security: drfsearch_proto::client::ClientSecurity,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        Self {
            coordinator: "http://127.0.0.1:50051".into(),
            name: default_name(),
            capacity: 1,
            prefetch: 1,
            poll_interval: Duration::from_secs(2),
            max_poll_wait: Duration::from_secs(2),
            poll_wait: Duration::from_secs(2),
            policy_cache_dir: std::env::temp_dir().join("drfsearch-policy-cache"),
            threads: 1,
            batch: 64,
            drain_timeout: Duration::from_secs(30),
            rpc_timeout: Duration::from_secs(30),
            scenario_cache: 16,
            security: Default::default(),
        }
    }
}

/// `$HOSTNAME` (pods set it) or `worker`, plus the process id.
fn default_name() -> String {
    let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "worker".into());
    format!("{host}-{}", std::process::id())
}

impl WorkerConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), WorkerConfigError> {
        let bad = |field, reason: String| Err(WorkerConfigError { field, reason });
        if !(self.coordinator.starts_with("http://") || self.coordinator.starts_with("https://")) {
            return bad(
                "coordinator",
                format!("`{}` must start with http:// or https://", self.coordinator),
            );
        }
        if tonic::transport::Endpoint::from_shared(self.coordinator.clone()).is_err() {
            return bad(
                "coordinator",
                format!("`{}` is not a valid URI", self.coordinator),
            );
        }
        if self.capacity == 0 || self.capacity > 1024 {
            return bad("capacity", format!("{} is not in 1..=1024", self.capacity));
        }
        if self.prefetch > 1024 {
            return bad("prefetch", format!("{} is above 1024", self.prefetch));
        }
        if self.poll_interval < Duration::from_millis(1) {
            return bad("poll_interval", "must be at least 1 ms".into());
        }
        if self.max_poll_wait < Duration::from_millis(1) {
            return bad("max_poll_wait", "must be at least 1 ms".into());
        }
        if self.batch == 0 {
            return bad("batch", "must be at least 1".into());
        }
        if self.rpc_timeout < Duration::from_millis(10) {
            return bad("rpc_timeout", "must be at least 10 ms".into());
        }
        if self.name.chars().count() > 200 {
            return bad("name", "at most 200 characters".into());
        }
        if self.scenario_cache > drfsearch_proto::MAX_CACHED_SCENES {
            return bad(
                "scenario_cache",
                format!(
                    "{} is above {}",
                    self.scenario_cache,
                    drfsearch_proto::MAX_CACHED_SCENES
                ),
            );
        }
        if self.policy_cache_dir.as_os_str().is_empty() {
            return bad("policy_cache_dir", "must not be empty".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_and_mistakes_name_the_field() {
        WorkerConfig::default().validate().expect("default");
        let field = |c: WorkerConfig| c.validate().map_err(|e| e.field);
        assert_eq!(
            field(WorkerConfig {
                coordinator: "127.0.0.1:5".into(),
                ..Default::default()
            }),
            Err("coordinator")
        );
        assert_eq!(
            field(WorkerConfig {
                capacity: 0,
                ..Default::default()
            }),
            Err("capacity")
        );
        assert_eq!(
            field(WorkerConfig {
                batch: 0,
                ..Default::default()
            }),
            Err("batch")
        );
        assert_eq!(
            field(WorkerConfig {
                poll_interval: Duration::ZERO,
                ..Default::default()
            }),
            Err("poll_interval")
        );
        assert_eq!(
            field(WorkerConfig {
                scenario_cache: drfsearch_proto::MAX_CACHED_SCENES + 1,
                ..Default::default()
            }),
            Err("scenario_cache")
        );
    }
}
