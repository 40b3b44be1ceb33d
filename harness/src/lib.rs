//! What a distributed search is checked against, as a library for `drfsearch bench-up`,
//! `drfsearch chaos` and the tests: a batch's results as the coordinator's database holds them,
//! and the same scenes searched in process on one thread from the leases that coordinator would
//! send ([`mod@reference`]). It links both the coordinator (to read its database) and the worker (to
//! decode and unroll leases exactly as a worker does), which neither of them may do, so it is a
//! crate of its own rather than a part of the binary.

pub mod reference;

pub use reference::{
    Comparison, Error, InProcess, compare, in_process, lease_audit, stored_results,
};
