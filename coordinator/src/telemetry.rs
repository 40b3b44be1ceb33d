//! The Prometheus endpoint. Metric names (all prefixed `drfsearch_`): `queue_depth_shards`
//! (gauge), `batches{status}` (gauge: batches per status, every status present, 0 when none),
//! `workers_live` (gauge), `leases_granted_total`, `leases_expired_total`,
//! `results_persisted_total` (rate = results/s), `shards_failed_total`,
//! `scenes_completed_total`, `batches_submitted_total` (counters), `poll_seconds` (histogram).
//!
//! The recorder is process-global, so installing it is the binary's choice, not `serve`'s.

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
