//! Whole drfsearch deployments in one process, and what a distributed search is checked
//! against: the embedded service ([`Embedded`]: a coordinator and search workers on loopback,
//! what `drfsearch up` and `cycle` run), the chaos cluster of `drfsearch chaos` ([`chaos`]), the
//! `bench-up` timing ([`bench_up`]), a batch's results as the coordinator's database holds them
//! and the same scenes searched in process on one thread from the leases that coordinator would
//! send ([`mod@reference`]). It links both the coordinator (to serve and read its database) and the
//! worker (to run workers, decode and unroll leases exactly as a worker does), which neither of
//! them may do, so it is a crate of its own; the binary's commands map their flags onto its
//! configurations and print its reports.

pub mod bench_up;
pub mod chaos;
pub mod cycle;
#[cfg(feature = "clap")]
pub mod cycle_args;
pub mod embedded;
pub mod loopback;
pub mod reference;
pub mod report;
#[cfg(feature = "clap")]
pub mod serve;

pub use embedded::Embedded;

pub use reference::{
    Comparison, Error, InProcess, compare, in_process, lease_audit, stored_results,
};
