//! The search worker process: a thin client of the coordinator's `WorkService`.
//!
//! [`run`] registers, polls for shard leases (the poll is the heartbeat), unrolls each shard
//! with `drfsearch_sim::search::run_shard` on the blocking pool against the lease's policy
//! version (fetched once, checked by SHA-256 and cached, see [`policy_cache`]), reports results
//! or failures, and drains on shutdown. The worker keeps no state but caches (policies, recent
//! scenario windows): killing it loses nothing but the work in flight, which the coordinator
//! re-leases.
//!
//! - [`config`]: [`WorkerConfig`] (`Default`, `validate`);
//! - `options` (the `clap` feature): the worker's flags, mapped onto [`WorkerConfig`];
//! - [`run`] (module `run`): the poll loop and the drain;
//! - [`shard`]: one lease from decode to report;
//! - [`scenarios`]: the scenario windows held between leases (left out of later leases);
//! - [`task`]: wire lease -> domain [`ShardTask`], results -> wire;
//! - [`policy_cache`]: versions -> loaded policies, and the packages `up` registers;
//! - [`ids`]: the coordinator's ids as newtypes, made from the wire strings once;
//! - `retry`: the one exponential retry policy (`backon`);
//! - [`error`]: [`WorkerError`], [`ShardError`] and its conversion to a `ShardFailure`.
//!
//! Metrics (the `metrics` facade; the binary installs an exporter): `drfsearch_worker_rollouts_total`
//! (rate = rollouts/s), `drfsearch_worker_shard_seconds` (histogram),
//! `drfsearch_worker_active_shards` (gauge), `drfsearch_worker_shards_reported_total`,
//! `drfsearch_worker_shards_failed_total`, `drfsearch_worker_shards_handed_back_total` (leases
//! given back unfinished: the coordinator was unreachable for their policy),
//! `drfsearch_worker_scenario_windows_decoded_total`
//! and `drfsearch_worker_scenario_cache_hits_total` (leases that came without their window).

pub mod config;
mod context;
pub mod error;
pub mod ids;
#[cfg(feature = "clap")]
pub mod options;
pub mod policy_cache;
pub(crate) mod retry;
mod run;
pub mod scenarios;
pub mod shard;
pub mod task;

pub use config::{WorkerConfig, WorkerConfigError};
pub use error::{ShardError, WorkerError};
pub use policy_cache::{PolicyPackage, builtin_policies};
pub use run::run;
pub use task::ShardTask;
