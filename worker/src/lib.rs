//! The worker roles of drfsearch: the imitation-learning ego policy (candle), the search
//! executor that unrolls shards of DRF combinations, and what a trainer needs.
//!
//! - [`policy`]: features, the Urban Driver network with spline and waypoint heads, closed-loop
//!   training with offline expert queries and its checkpoint cadence, verified checkpoints and
//!   the publish client, batched frozen inference and closed-loop evaluation;
//! - [`lifecycle`]: what both worker roles share: registration, the poll as heartbeat,
//!   registering again, the drain and the delivery of reports that end a lease;
//! - [`service`]: the search worker process (registration, the poll/heartbeat loop, shard
//!   execution, the policy cache, the drain), a gRPC client of the coordinator;
//! - [`telemetry`]: the worker process's Prometheus endpoint.
//!
//! The in-process exhaustive search lives in `drfsearch-sim` so that this crate's executor and
//! the CLI share one implementation. This crate never links the coordinator: the wire
//! conversions it shares with it are in `drfsearch_proto::convert`.

#[cfg(any(test, feature = "fuzzing"))]
#[doc(hidden)]
pub mod fuzzing;
pub mod lifecycle;
pub mod policy;
pub mod service;
pub mod telemetry;
pub mod trainer;

#[cfg(test)]
mod fuzz_props;
