//! The worker roles of drfsearch: the imitation-learning ego policy (candle), the search
//! executor that unrolls shards of DRF combinations, and the trainer.
//!
//! Built so far: [`policy`] (features, the Urban Driver network with spline and waypoint heads,
//! closed-loop training with offline expert queries, checkpoints, batched frozen inference and
//! closed-loop evaluation). The search executor and the worker process follow in later issues;
//! the in-process exhaustive search lives in `drfsearch-sim` so that this crate's executor and
//! the CLI share one implementation.

pub mod policy;
/// The search worker process: registration, the poll/heartbeat loop, shard execution, the
/// policy cache and the drain.
pub mod service;
