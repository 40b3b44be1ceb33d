//! `drfsearch worker`: one search worker process (`drfsearch_worker::service::run`) pulling
//! shards from a coordinator until Ctrl-C / SIGTERM, then draining.

pub use drfsearch_worker::service::options::WorkerOptions;
use std::net::SocketAddr;

use crate::cmd::client::{CoordinatorAddr, runtime, shutdown_on_signal};

/// `drfsearch worker`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    /// Name shown in the coordinator's logs (default: host name and process id).
    #[arg(long, env = "DRFSEARCH_WORKER_NAME")]
    pub name: Option<String>,
    /// Serve Prometheus metrics on this address (e.g. 0.0.0.0:9101); off when unset.
    #[arg(long, alias = "metrics-addr", env = "DRFSEARCH_METRICS_LISTEN")]
    pub metrics_listen: Option<SocketAddr>,
    #[command(flatten)]
    pub options: WorkerOptions,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let mut cfg = a.options.config(&a.coordinator.url, a.name.clone())?;
    cfg.security = a.coordinator.security()?;
    runtime()?.block_on(async move {
        if let Some(addr) = a.metrics_listen {
            drfsearch_worker::telemetry::install_prometheus(addr)?;
        }
        let shutdown = shutdown_on_signal();
        drfsearch_worker::service::run(cfg, shutdown).await?;
        Ok(())
    })
}
