//! The worker process's Prometheus endpoint (metric names: [`crate::service`]).
//!
//! Each role's library serves its own `/metrics`, so a worker binary needs nothing from the
//! coordinator crate (which has the same few lines for its own metrics). The recorder is
//! process-global, so installing it is the binary's choice, not [`crate::service::run`]'s.

use std::net::SocketAddr;

use metrics_exporter_prometheus::PrometheusBuilder;

/// Why the exporter could not start.
#[derive(Debug, thiserror::Error)]
#[error("starting the Prometheus endpoint on {addr}")]
pub struct TelemetryError {
    pub addr: SocketAddr,
    #[source]
    pub source: metrics_exporter_prometheus::BuildError,
}

/// Serves `/metrics` on `addr` (must be called inside a tokio runtime).
pub fn install_prometheus(addr: SocketAddr) -> Result<(), TelemetryError> {
    PrometheusBuilder::new()
        .with_http_listener(addr)
        .install()
        .map_err(|source| TelemetryError { addr, source })
}
