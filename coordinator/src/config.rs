//! The coordinator's configuration: limits on what a batch may ask for, how work is cut into
//! shards, and the lease and reaper timings. `Default` gives a working single-machine setup;
//! [`Config::validate`] rejects values and cross-field combinations that cannot work.

use std::time::Duration;

pub use crate::store::batches::ShardSizing;
pub use crate::store::rounds::RoundTrigger;

/// Why a configuration was rejected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("config `{field}`: {reason}")]
pub struct ConfigError {
    pub field: &'static str,
    pub reason: String,
}

/// Coordinator settings (the CLI's `drfsearch coordinator` flags map onto these).
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Largest M a batch may ask for (2^M unrolls per scene). At most 20.
    pub max_agents: u32,
    /// M used when a request leaves `settings.agents` at 0.
    pub default_agents: u32,
    /// Largest number of simulated steps per scenario window.
    pub max_steps: u32,
    /// Largest number of scenes in one batch.
    pub max_scenes_per_batch: usize,
    /// Most logged frames in one scene's window (history and future included).
    pub max_frames_per_scene: usize,
    /// Most agents in one logged frame.
    pub max_agents_per_frame: usize,
    /// Most agent observations in one batch, over every frame of every scene: what
    /// validation, agent selection and storage cost grows with.
    pub max_agents_per_batch: usize,
    /// Most bytes of one scene's window as stored and leased (the encoded `Scenario`): at
    /// most a quarter of `max_message_bytes`, so a lease response always has room for it.
    pub max_scene_bytes: usize,
    /// Most combinations one batch may ask for, over all its scenes (each is one unroll and
    /// one result row).
    pub max_combinations_per_batch: u64,
    /// Most combinations of one client's unfinished (pending or running) batches together,
    /// the submitted one included: a SubmitBatch over it is refused with `ResourceExhausted`
    /// until some finish or are cancelled. A client is its token (clients without one share a
    /// key); the coordinator's own training batches count for no client.
    pub max_client_pending_combinations: u64,
    /// Most combinations per shard (the unit of a lease); `None`: as many as
    /// `lease_combination_steps` allows, a whole scene by default. Combinations share worlds
    /// only within one unroll, so every split of a scene steps worlds twice that one lease
    /// steps once.
    pub shard_size: Option<u64>,
    /// Most combination steps (combinations x the window's steps: the work a lease is
    /// expected to take) per shard. A scene with more is cut into equal power-of-two shards
    /// within it. The default, 2^12 x 40, leases any scene of 40-step windows whole.
    pub lease_combination_steps: u64,
    /// How long a lease lasts without a heartbeat.
    pub lease_duration: Duration,
    /// A lease whose unroll reports no progress for this long is not extended any more, even
    /// while heartbeats arrive (a hung unroll), and expires.
    pub stall_timeout: Duration,
    /// Leases a shard may get before it fails with its last error.
    pub max_attempts: u32,
    /// How often the reaper returns expired leases to the queue.
    pub reaper_interval: Duration,
    /// Most leases handed out by one poll, whatever the worker's free slots.
    pub max_leases_per_poll: u32,
    /// Wait suggested to a worker that got no work.
    pub idle_poll_interval: Duration,
    /// A worker not seen for this long no longer counts as live (the worker gauge).
    pub worker_timeout: Duration,
    /// How often a WatchBatch stream re-reads progress when nothing signals a change.
    pub watch_interval: Duration,
    /// After shutdown is requested, how long in-flight requests and open connections get to
    /// finish before the server closes them: HTTP/2's graceful close waits for every client
    /// to acknowledge, and a client that is hung (a paused VM, a stopped process) never does.
    pub shutdown_grace: Duration,
    /// Largest gRPC message accepted or sent (bytes): shard results and policies are big.
    pub max_message_bytes: usize,
    /// Size of one FetchPolicy chunk (bytes).
    pub policy_chunk_bytes: usize,
    /// When pending augmentation jobs become a training round.
    pub round_trigger: RoundTrigger,
    /// How long a training round's lease lasts without a poll naming it (a round trains for
    /// minutes, so it is longer than a shard's).
    pub round_lease_duration: Duration,
    /// Generations of retraining a cycle runs: the child's fresh search queues the next
    /// round's jobs only while its generation is below this.
    pub max_generations: u32,
    /// The directories whose datasets SubmitBatch dataset references may name
    /// ([`crate::datasets`]); each must exist when the coordinator opens. Empty: dataset
    /// references are refused and clients send their scenes inline.
    pub dataset_roots: Vec<std::path::PathBuf>,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            max_agents: 12,
            default_agents: 6,
            max_steps: 300,
            max_scenes_per_batch: 10_000,
            max_frames_per_scene: 1_000,
            max_agents_per_frame: 1_000,
            max_agents_per_batch: 2_000_000,
            max_scene_bytes: 8 << 20,
            max_combinations_per_batch: 1 << 22,
            max_client_pending_combinations: 1 << 24,
            shard_size: None,
            lease_combination_steps: (1 << 12) * 40,
            lease_duration: Duration::from_secs(60),
            stall_timeout: Duration::from_secs(300),
            max_attempts: 3,
            reaper_interval: Duration::from_secs(1),
            max_leases_per_poll: 16,
            idle_poll_interval: Duration::from_millis(500),
            worker_timeout: Duration::from_secs(30),
            watch_interval: Duration::from_millis(500),
            shutdown_grace: Duration::from_secs(10),
            max_message_bytes: drfsearch_proto::MAX_MESSAGE_BYTES,
            policy_chunk_bytes: 1 << 20,
            round_trigger: RoundTrigger::default(),
            round_lease_duration: Duration::from_secs(120),
            max_generations: 1,
            dataset_roots: Vec::new(),
        }
    }
}

impl Config {
    /// Checks every field and the relations between them.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field, reason: String| Err(ConfigError { field, reason });
        if self.max_agents == 0 || self.max_agents > 20 {
            return bad(
                "max_agents",
                format!("{} is not in 1..=20", self.max_agents),
            );
        }
        if self.default_agents == 0 || self.default_agents > self.max_agents {
            return bad(
                "default_agents",
                format!(
                    "{} must be in 1..=max_agents ({})",
                    self.default_agents, self.max_agents
                ),
            );
        }
        if self.max_steps == 0 || self.max_steps > drfsearch_proto::MAX_STEPS {
            return bad(
                "max_steps",
                format!(
                    "must be in 1..={} (the wire's limit)",
                    drfsearch_proto::MAX_STEPS
                ),
            );
        }
        if self.max_scenes_per_batch == 0 {
            return bad("max_scenes_per_batch", "must be at least 1".into());
        }
        if self.max_frames_per_scene == 0
            || self.max_agents_per_frame == 0
            || self.max_agents_per_batch == 0
            || self.max_combinations_per_batch == 0
            || self.max_client_pending_combinations == 0
        {
            return bad(
                "max_frames_per_scene",
                "the frame, agent and combination limits must be at least 1".into(),
            );
        }
        if self.max_scene_bytes < (64 << 10) || self.max_scene_bytes > self.max_message_bytes / 4 {
            return bad(
                "max_scene_bytes",
                format!(
                    "{} must be in 64 KiB..=max_message_bytes / 4 ({}), so a lease response \
                     always has room for a window",
                    self.max_scene_bytes,
                    self.max_message_bytes / 4
                ),
            );
        }
        if self.shard_size == Some(0) {
            return bad("shard_size", "must be at least 1".into());
        }
        if self.lease_combination_steps == 0 {
            return bad("lease_combination_steps", "must be at least 1".into());
        }
        if self.stall_timeout < self.lease_duration {
            return bad(
                "stall_timeout",
                format!(
                    "{:?} must be at least lease_duration ({:?})",
                    self.stall_timeout, self.lease_duration
                ),
            );
        }
        if self.max_attempts == 0 {
            return bad("max_attempts", "must be at least 1".into());
        }
        if self.max_leases_per_poll == 0 {
            return bad("max_leases_per_poll", "must be at least 1".into());
        }
        if self.lease_duration < Duration::from_millis(10) {
            return bad("lease_duration", "must be at least 10 ms".into());
        }
        if self.reaper_interval.is_zero() || self.reaper_interval > self.lease_duration {
            return bad(
                "reaper_interval",
                format!(
                    "{:?} must be positive and at most lease_duration ({:?}), or leases outlive \
                     their deadline by more than a lease",
                    self.reaper_interval, self.lease_duration
                ),
            );
        }
        if self.idle_poll_interval >= self.lease_duration {
            return bad(
                "idle_poll_interval",
                format!(
                    "{:?} must be shorter than lease_duration ({:?}), or heartbeats arrive after \
                     leases expire",
                    self.idle_poll_interval, self.lease_duration
                ),
            );
        }
        if self.watch_interval.is_zero() {
            return bad("watch_interval", "must be positive".into());
        }
        if self.round_lease_duration < Duration::from_millis(10) {
            return bad("round_lease_duration", "must be at least 10 ms".into());
        }
        if self.max_message_bytes < (1 << 20) {
            return bad("max_message_bytes", "must be at least 1 MiB".into());
        }
        if self.policy_chunk_bytes == 0 || self.policy_chunk_bytes > self.max_message_bytes / 2 {
            return bad(
                "policy_chunk_bytes",
                "must be positive and at most half of max_message_bytes".into(),
            );
        }
        Ok(())
    }

    /// A training round's lease duration in milliseconds.
    pub fn round_lease_ms(&self) -> i64 {
        self.round_lease_duration.as_millis().min(i64::MAX as u128) as i64
    }

    /// The lease duration in milliseconds, as stored in the database.
    pub fn lease_ms(&self) -> i64 {
        self.lease_duration.as_millis().min(i64::MAX as u128) as i64
    }

    /// The stall timeout in milliseconds.
    pub fn stall_ms(&self) -> i64 {
        self.stall_timeout.as_millis().min(i64::MAX as u128) as i64
    }

    /// How batches are cut into shards.
    pub fn shard_sizing(&self) -> ShardSizing {
        ShardSizing {
            max_combinations: self.shard_size,
            max_combination_steps: self.lease_combination_steps,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_and_mistakes_name_the_field() {
        Config::default().validate().expect("default config");
        let c = Config {
            default_agents: 13,
            ..Config::default()
        };
        assert_eq!(c.validate().map_err(|e| e.field), Err("default_agents"));
        let c = Config {
            reaper_interval: Duration::from_secs(120),
            ..Config::default()
        };
        assert_eq!(c.validate().map_err(|e| e.field), Err("reaper_interval"));
        let c = Config {
            shard_size: Some(0),
            ..Config::default()
        };
        assert_eq!(c.validate().map_err(|e| e.field), Err("shard_size"));
        let c = Config {
            stall_timeout: Duration::from_secs(10),
            ..Config::default()
        };
        assert_eq!(c.validate().map_err(|e| e.field), Err("stall_timeout"));
        let c = Config {
            max_agents: 21,
            ..Config::default()
        };
        assert_eq!(c.validate().map_err(|e| e.field), Err("max_agents"));
    }
}
