//! The drfsearch coordinator: gRPC services, batch validation and splitting, shard leases and
//! the reaper, aggregation of critical picks, training rounds of augmentation jobs and their
//! re-validation ([`cycle`]), the policy registry and the SQLite store (DESIGN.md).
//!
//! Use: `Coordinator::open(db, Config)` then `serve(listener, coordinator, shutdown)`. The
//! database is the only state: reopening the same file after a restart resumes every batch.
//! It never links candle (the `worker` crate), so it stays quick to build, and the worker never
//! links it: the wire <-> domain conversions both use are in `drfsearch_proto::convert`; only
//! what needs this server's limits (resolving a request's settings, [`settings`]) is here.

pub mod auth;
pub mod checkpointer;
pub mod clock;
pub mod config;
pub mod connections;
pub mod cycle;
pub mod datasets;
pub mod error;
#[cfg(any(test, feature = "fuzzing"))]
#[doc(hidden)]
pub mod fuzzing;
pub mod identity;
pub mod ids;
pub mod limits;
pub mod reaper;
pub mod server;
pub mod service;
pub mod settings;
pub mod state;
pub mod store;
pub mod submit;
pub mod telemetry;
pub mod windows;

#[cfg(test)]
mod fuzz_props;

pub use config::{Config, ConfigError};
pub use error::{Error, FieldViolation, Result};
pub use ids::{BatchId, ClientKey, JobId, PolicyVersion, RoundId, SceneId, ShardId, WorkerId};
pub use server::{ServeError, ServeOptions, serve, serve_with};
pub use settings::BatchSettings;
pub use state::Coordinator;
