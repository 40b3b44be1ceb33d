//! `drfsearch coordinator`: run the coordinator (gRPC SearchService + WorkService, health,
//! reflection, the reaper, optionally a Prometheus endpoint) until Ctrl-C or SIGTERM.
//!
//! Only wiring: flags -> `drfsearch_coordinator::Config`, bind the listener, `serve`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use drfsearch_coordinator::{Config, Coordinator, serve};

/// Runs the coordinator.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Address the gRPC server listens on.
    #[arg(long, env = "DRFSEARCH_LISTEN", default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// The results database (SQLite; created and migrated when missing).
    #[arg(long, env = "DRFSEARCH_DB", default_value = "drfsearch.db")]
    pub db: PathBuf,
    /// Do not register the built-in scripted policy versions (`replay`, `stop`, `constant-speed`).
    #[arg(long, env = "DRFSEARCH_NO_BUILTIN_POLICIES")]
    pub no_builtin_policies: bool,
    /// Register this trained checkpoint folder as policy version `il-<version>`.
    #[arg(long, env = "DRFSEARCH_REGISTER_CHECKPOINT")]
    pub register_checkpoint: Option<PathBuf>,
    /// Serve Prometheus metrics on this address (e.g. 0.0.0.0:9100); off when unset.
    #[arg(long, env = "DRFSEARCH_METRICS_LISTEN")]
    pub metrics_listen: Option<SocketAddr>,
    /// Largest M (agents per scene) a batch may ask for.
    #[arg(long, env = "DRFSEARCH_MAX_AGENTS", default_value_t = Config::default().max_agents)]
    pub max_agents: u32,
    /// M used when a request does not set it.
    #[arg(long, env = "DRFSEARCH_DEFAULT_AGENTS", default_value_t = Config::default().default_agents)]
    pub default_agents: u32,
    /// Largest number of simulated steps per scenario.
    #[arg(long, env = "DRFSEARCH_MAX_STEPS", default_value_t = Config::default().max_steps)]
    pub max_steps: u32,
    /// Largest number of scenes per batch.
    #[arg(long, env = "DRFSEARCH_MAX_SCENES", default_value_t = Config::default().max_scenes_per_batch)]
    pub max_scenes: usize,
    /// Combinations per shard (the unit of a lease).
    #[arg(long, env = "DRFSEARCH_SHARD_SIZE", default_value_t = Config::default().shard_size)]
    pub shard_size: u64,
    /// Lease duration without a heartbeat (milliseconds).
    #[arg(long, env = "DRFSEARCH_LEASE_MS", default_value_t = Config::default().lease_duration.as_millis() as u64)]
    pub lease_ms: u64,
    /// Leases a shard may get before it fails.
    #[arg(long, env = "DRFSEARCH_MAX_ATTEMPTS", default_value_t = Config::default().max_attempts)]
    pub max_attempts: u32,
    /// Interval of the reaper that requeues expired leases (milliseconds).
    #[arg(long, env = "DRFSEARCH_REAPER_MS", default_value_t = Config::default().reaper_interval.as_millis() as u64)]
    pub reaper_ms: u64,
}

impl TryFrom<&Args> for Config {
    type Error = anyhow::Error;

    fn try_from(a: &Args) -> anyhow::Result<Config> {
        let cfg = Config {
            max_agents: a.max_agents,
            default_agents: a.default_agents,
            max_steps: a.max_steps,
            max_scenes_per_batch: a.max_scenes,
            shard_size: a.shard_size,
            lease_duration: Duration::from_millis(a.lease_ms),
            max_attempts: a.max_attempts,
            reaper_interval: Duration::from_millis(a.reaper_ms),
            ..Config::default()
        };
        cfg.validate()?;
        Ok(cfg)
    }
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
    let cfg = Config::try_from(&args)?;
    if let Some(addr) = args.metrics_listen {
        drfsearch_coordinator::telemetry::install_prometheus(addr)?;
    }
    let coordinator = Coordinator::open(&args.db, cfg)
        .await
        .with_context(|| format!("opening {}", args.db.display()))?;
    crate::cmd::serve::register_policies(
        &coordinator,
        !args.no_builtin_policies,
        args.register_checkpoint.as_deref(),
    )
    .await?;
    let listener = tokio::net::TcpListener::bind(args.listen)
        .await
        .with_context(|| format!("binding {}", args.listen))?;
    eprintln!("coordinator listening on {}", listener.local_addr()?);
    let shutdown = crate::cmd::client::shutdown_on_signal();
    serve(listener, coordinator, shutdown).await?;
    Ok(())
}
