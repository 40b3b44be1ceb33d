//! Batches, their scenes and shards, split by what a caller does with them:
//! - `insert`: the atomic insert of a validated batch (with the idempotency check), scenes
//!   with their encoded scenario windows, shards as ranges of combination indices;
//! - `read`: the read models of GetBatch / ListBatches / WatchBatch (progress counts, scenes
//!   with their critical picks, the stored settings);
//! - `quota`: the per-client cap on unfinished combinations, checked in the insert's
//!   transaction;
//! - `lifecycle`: the transitions of a whole batch (cancellation, finishing once its last
//!   scene ended), shared with the lease and result writers.
//!
//! Shard transitions driven by workers live in [`super::leases`] and [`super::results`].

mod insert;
pub(crate) mod lifecycle;
mod quota;
mod read;

pub use super::status::{BatchStatus, SceneStatus, ShardStatus};
pub use insert::{
    BatchOrigin, BatchPurpose, InsertedBatch, NewBatch, NewScene, ShardSizing, StoredWindow,
};
pub use quota::ClientQuota;
pub use read::{BatchRow, CriticalRow, SceneRow};
