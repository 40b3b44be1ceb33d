//! `drfsearch trainer`: a trainer process (`drfsearch_worker::trainer::run`) that leases
//! training rounds from a coordinator, retrains and publishes, until Ctrl-C / SIGTERM (which
//! hands the round in progress back).

use std::path::PathBuf;

use drfsearch_worker::trainer::TrainerEvent;

use crate::cmd::client::{CoordinatorAddr, runtime, shutdown_on_signal};
pub use drfsearch_worker::trainer::options::{TrainerOptions, config};

/// `drfsearch trainer`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    /// Name shown in the coordinator's logs.
    #[arg(long, default_value = "trainer", env = "DRFSEARCH_TRAINER_NAME")]
    pub name: String,
    /// Rounds' critical data and checkpoints, and the policy cache.
    #[arg(long, default_value = "trainer-work", env = "DRFSEARCH_TRAINER_DIR")]
    pub work_dir: PathBuf,
    /// Serve Prometheus metrics on this address (e.g. 0.0.0.0:9101), so a scraper sees the
    /// process; off when unset. The rounds themselves are counted by the coordinator
    /// (`drfsearch_rounds_*`).
    #[arg(long, env = "DRFSEARCH_METRICS_LISTEN")]
    pub metrics_listen: Option<std::net::SocketAddr>,
    #[command(flatten)]
    pub options: TrainerOptions,
}

/// One line per notable event on stderr.
pub fn print_event(e: TrainerEvent) {
    if e.is_notable() {
        eprintln!("{e}");
    }
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let mut cfg = config(&a.options, &a.coordinator.url, &a.name, a.work_dir.clone())?;
    cfg.security = a.coordinator.security()?;
    runtime()?.block_on(async move {
        if let Some(addr) = a.metrics_listen {
            drfsearch_worker::telemetry::install_prometheus(addr)?;
        }
        let shutdown = shutdown_on_signal();
        drfsearch_worker::trainer::run(cfg, shutdown, print_event).await?;
        Ok(())
    })
}
