//! The drfsearch coordinator: gRPC services, batch splitting, shard leases, aggregation of
//! critical picks and the SQLite store.
//!
//! Not built yet: see the distributed-search issue. It will never link candle (the `worker`
//! crate), so it stays quick to build.
