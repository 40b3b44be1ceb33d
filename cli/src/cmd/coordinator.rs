//! `drfsearch coordinator`: run the coordinator (gRPC SearchService + WorkService, health,
//! reflection, the reaper, optionally a Prometheus endpoint) until Ctrl-C or SIGTERM.
//!
//! Only wiring: flags -> `drfsearch_coordinator::Config` (the flags `up` shares,
//! `drfsearch_coordinator::flags`) and `ServeOptions` (tokens, TLS, reflection:
//! [`SecurityArgs`]), bind the listener, `serve_with`.

use std::net::SocketAddr;

use anyhow::Context;
use drfsearch_coordinator::flags::{CoordinatorConfigArgs, SecurityArgs};
use drfsearch_coordinator::{Config, serve_with};
use drfsearch_harness::serve::open;

/// Raises the soft limit on open files to the hard one: every connection is a descriptor, and
/// the usual soft limit of 1024 would cap connections far below the server's own limit.
fn raise_descriptor_limit() {
    use nix::sys::resource::{Resource, getrlimit, setrlimit};
    match getrlimit(Resource::RLIMIT_NOFILE) {
        Ok((soft, hard)) if soft < hard => match setrlimit(Resource::RLIMIT_NOFILE, hard, hard) {
            Ok(()) => tracing::info!(from = soft, to = hard, "raised the open-file limit"),
            Err(e) => tracing::warn!(cause = %e, soft, "could not raise the open-file limit"),
        },
        Ok(_) => {}
        Err(e) => tracing::warn!(cause = %e, "could not read the open-file limit"),
    }
}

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
    #[command(flatten)]
    pub security: SecurityArgs,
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
    let options = args.security.options()?;
    raise_descriptor_limit();
    let coordinator = open(&args.config, Config::default().idle_poll_interval).await?;
    let listener = tokio::net::TcpListener::bind(args.listen)
        .await
        .with_context(|| format!("binding {}", args.listen))?;
    eprintln!("coordinator listening on {}", listener.local_addr()?);
    let shutdown = crate::cmd::client::shutdown_on_signal();
    serve_with(listener, coordinator, options, shutdown).await?;
    Ok(())
}
