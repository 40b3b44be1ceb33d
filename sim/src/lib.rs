//! The drfsearch domain, with no network, database or neural-network code.
//!
//! Everything that decides *what happens in a scenario* lives here so that the in-process
//! search, the distributed workers and the trainer all run exactly the same code:
//!
//! - [`zarr`]: the Lyft Prediction Dataset format (zarr v2, blosc-LZ4), read lazily and written;
//! - [`scene`] and [`scenario`]: logged scenes as frames of agent observations, and the
//!   fixed-length windows that a closed-loop unroll starts from;
//! - [`source`]: scenario windows cut from dataset references, with the scene cache both the
//!   coordinator and an inline-submitting client use;
//! - [`geometry`]: poses and oriented boxes, with exact intersection and side-overlap lengths;
//! - [`rollout`]: the batched closed-loop engine, the [`rollout::EgoPolicy`] and
//!   [`rollout::TrafficModel`] interfaces, scripted egos and log replay;
//! - [`metrics`]: the l5kit closed-loop metrics, validators and interventions;
//! - [`search`]: DRF agent selection, the cost J and the exhaustive 2^M search;
//! - [`synth`]: a seeded generator of synthetic urban scenes written in the Lyft format;
//! - [`drf`]: the Driver's Risk Field, perceived risk and DRF-controlled traffic agents;
//! - [`augment`]: the DRF-controlled ego with a desired behaviour, and augmented
//!   demonstrations written as Lyft-format scenes;
//! - [`render`]: top-down PNG frames and animated GIFs of an unroll;
//! - [`files`]: the atomic, durable file write every crate writes its files with.

pub mod augment;
pub mod dataset;
pub mod drf;
pub mod files;
#[cfg(feature = "clap")]
pub mod flags;
#[cfg(any(test, feature = "fuzzing"))]
#[doc(hidden)]
pub mod fuzzing;
pub mod geometry;
pub mod ids;
pub mod metrics;
#[cfg(feature = "render")]
pub mod render;
pub mod rollout;
pub mod scenario;
pub mod scene;
pub mod search;
pub mod source;
#[cfg(any(test, feature = "synth"))]
pub mod synth;
#[cfg(any(test, feature = "testdata"))]
pub mod testdata;
pub mod zarr;

pub use ids::TrackId;

/// Lyft logs are recorded at 10 Hz; every unroll steps by this much.
pub const DT: f64 = 0.1;

/// The ego's fixed box (length, width) in metres, as in l5kit.
pub const EGO_EXTENT: (f64, f64) = (4.87, 1.85);
