//! `drfsearch coordinator`: run the coordinator (gRPC SearchService + WorkService, health,
//! reflection, the reaper, optionally a Prometheus endpoint) until Ctrl-C or SIGTERM.
//!
//! Only wiring: flags -> `drfsearch_coordinator::Config` (the flags `up` shares, in
//! `cmd/serve.rs`), bind the listener, `serve`.

use std::net::SocketAddr;

use anyhow::Context;
use drfsearch_coordinator::{Config, serve};

use crate::cmd::serve::{CoordinatorConfigArgs, open};

/// Runs the coordinator.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Address the gRPC server listens on.
    #[arg(long, env = "DRFSEARCH_LISTEN", default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// Serve Prometheus metrics on this address (e.g. 0.0.0.0:9100); off when unset.
    #[arg(long, env = "DRFSEARCH_METRICS_LISTEN")]
    pub metrics_listen: Option<SocketAddr>,
    #[command(flatten)]
    pub config: CoordinatorConfigArgs,
}

/// Builds a runtime and serves until Ctrl-C / SIGTERM.
pub fn run(args: Args) -> anyhow::Result<()> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")?
        .block_on(run_async(args))
}

/// The async body of [`run`], for callers that already have a runtime (`up`, `demo`).
pub async fn run_async(args: Args) -> anyhow::Result<()> {
    if let Some(addr) = args.metrics_listen {
        drfsearch_coordinator::telemetry::install_prometheus(addr)?;
    }
    let coordinator = open(&args.config, Config::default().idle_poll_interval).await?;
    let listener = tokio::net::TcpListener::bind(args.listen)
        .await
        .with_context(|| format!("binding {}", args.listen))?;
    eprintln!("coordinator listening on {}", listener.local_addr()?);
    let shutdown = crate::cmd::client::shutdown_on_signal();
    serve(listener, coordinator, shutdown).await?;
    Ok(())
}
