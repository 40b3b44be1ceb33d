//! The worker's command-line options (the `clap` feature): one struct that `drfsearch worker`,
//! `up`, `bench-up`, `cycle` and `chaos` flatten, mapped onto [`WorkerConfig`] here so that
//! the same flag means the same setting everywhere.

use std::path::PathBuf;
use std::time::Duration;

use crate::service::{WorkerConfig, WorkerConfigError};

/// An option that is out of range before the configuration is even built, or the
/// configuration's own check.
#[derive(Debug, thiserror::Error)]
pub enum OptionsError {
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Config(#[from] WorkerConfigError),
}

/// Worker settings (mapped onto `WorkerConfig`).
#[derive(Debug, Clone, clap::Args)]
pub struct WorkerOptions {
    /// Shards run at once.
    #[arg(long, default_value_t = 1, env = "DRFSEARCH_WORKER_CAPACITY")]
    pub capacity: u32,
    /// Leases held ready beyond --capacity (the next shard is leased while one runs).
    #[arg(long, default_value_t = 1, env = "DRFSEARCH_WORKER_PREFETCH")]
    pub prefetch: u32,
    /// Longest gap between polls (heartbeats) while busy (milliseconds).
    #[arg(long, default_value_t = 2000, env = "DRFSEARCH_POLL_INTERVAL_MS")]
    pub poll_interval_ms: u64,
    /// Longest wait between polls while idle (milliseconds).
    #[arg(long, default_value_t = 2000, env = "DRFSEARCH_MAX_POLL_WAIT_MS")]
    pub max_poll_wait_ms: u64,
    /// How long an idle worker's poll may wait on the coordinator for work (milliseconds;
    /// the coordinator caps it at its idle poll interval). 0: no waiting polls.
    #[arg(long, default_value_t = 2000, env = "DRFSEARCH_POLL_WAIT_MS")]
    pub poll_wait_ms: u64,
    /// Policy cache folder (default: a folder in the system temp dir).
    #[arg(long, env = "DRFSEARCH_POLICY_CACHE")]
    pub policy_cache: Option<PathBuf>,
    /// CPU threads of a neural policy's forward pass (0 = all cores).
    #[arg(long, default_value_t = 1, env = "DRFSEARCH_WORKER_THREADS")]
    pub threads: usize,
    /// Combinations unrolled together (one policy call per step for their distinct worlds):
    /// a shard up to this size is one batch, and worlds are shared within a batch.
    #[arg(long, default_value_t = 256, env = "DRFSEARCH_BATCH")]
    pub batch: usize,
    /// Scenes whose scenario window is kept between leases, so later leases of the scene come
    /// without it (0: every lease carries its window; at most 256).
    #[arg(long, default_value_t = 16, env = "DRFSEARCH_WORKER_SCENARIO_CACHE")]
    pub scenario_cache: usize,
    /// Seconds in-flight shards may take to finish after shutdown is requested.
    #[arg(long, default_value_t = 30.0, env = "DRFSEARCH_DRAIN_TIMEOUT_S")]
    pub drain_timeout_s: f64,
}

impl WorkerOptions {
    /// These settings as `drfsearch worker` flags (`chaos` starts worker processes with them;
    /// the policy cache is the caller's to choose).
    pub fn to_args(&self) -> Vec<String> {
        [
            ("--capacity", self.capacity.to_string()),
            ("--prefetch", self.prefetch.to_string()),
            ("--poll-interval-ms", self.poll_interval_ms.to_string()),
            ("--max-poll-wait-ms", self.max_poll_wait_ms.to_string()),
            ("--poll-wait-ms", self.poll_wait_ms.to_string()),
            ("--threads", self.threads.to_string()),
            ("--batch", self.batch.to_string()),
            ("--scenario-cache", self.scenario_cache.to_string()),
            ("--drain-timeout-s", self.drain_timeout_s.to_string()),
        ]
        .into_iter()
        .flat_map(|(flag, value)| [flag.to_string(), value])
        .collect()
    }

    pub fn config(
        &self,
        coordinator: &str,
        name: Option<String>,
    ) -> Result<WorkerConfig, OptionsError> {
        if !(self.drain_timeout_s.is_finite() && self.drain_timeout_s >= 0.0) {
            return Err(OptionsError::Invalid(
                "--drain-timeout-s must be non-negative".into(),
            ));
        }
        let d = WorkerConfig::default();
        let cfg = WorkerConfig {
            coordinator: coordinator.to_string(),
            name: name.unwrap_or(d.name),
            capacity: self.capacity,
            prefetch: self.prefetch,
            poll_interval: Duration::from_millis(self.poll_interval_ms),
            max_poll_wait: Duration::from_millis(self.max_poll_wait_ms),
            poll_wait: Duration::from_millis(self.poll_wait_ms),
            policy_cache_dir: self.policy_cache.clone().unwrap_or(d.policy_cache_dir),
            threads: self.threads,
            batch: self.batch,
            drain_timeout: Duration::from_secs_f64(self.drain_timeout_s),
            rpc_timeout: d.rpc_timeout,
            scenario_cache: self.scenario_cache,
            security: Default::default(),
        };
        cfg.validate()?;
        Ok(cfg)
    }
}
