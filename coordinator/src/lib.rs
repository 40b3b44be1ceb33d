//! The drfsearch coordinator: gRPC services, batch validation and splitting, shard leases and
//! the reaper, aggregation of critical picks, the augmentation-job queue, the policy registry
//! and the SQLite store (DESIGN.md).
//!
//! It never links candle (the `worker` crate), so it stays quick to build.

pub mod clock;
pub mod config;
pub mod convert;
pub mod error;
pub mod ids;
pub mod settings;

pub use config::{Config, ConfigError};
pub use error::{Error, FieldViolation, Result};
pub use ids::{BatchId, JobId, PolicyVersion, SceneId, ShardId, WorkerId};
