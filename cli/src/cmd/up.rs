//! `drfsearch up`: the whole service in one process on loopback: a coordinator on a local
//! SQLite file (created and migrated before anything connects) and N search workers, and
//! optionally a batch submitted from a dataset, followed to the end and printed. Ctrl-C stops
//! the workers (drain) and then the coordinator. With no dataset named and no sample found,
//! `--submit` searches the embedded synthetic default, so it runs on any machine.

use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::cmd::client::{connect, runtime, shutdown_on_signal};
use crate::cmd::submit::{BatchArgs, submit, watch};
use crate::cmd::worker::WorkerOptions;
use drfsearch_coordinator::flags::CoordinatorConfigArgs;
use drfsearch_harness::serve::start_embedded;
use drfsearch_sim::dataset::Resolved;

/// `drfsearch up`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Search workers to start in this process.
    #[arg(long, default_value_t = 2, env = "DRFSEARCH_WORKERS")]
    pub workers: u32,
    /// Port of the coordinator on 127.0.0.1 (0: any free port).
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_PORT")]
    pub port: u16,
    #[command(flatten)]
    pub config: CoordinatorConfigArgs,
    #[command(flatten)]
    pub worker: WorkerOptions,
    /// Submit a batch (see the scene and search flags), wait for it and print its results.
    #[arg(long, env = "DRFSEARCH_SUBMIT")]
    pub submit: bool,
    #[command(flatten)]
    pub batch: BatchArgs,
    /// Keep serving after the submitted batch finished (until Ctrl-C).
    #[arg(long, env = "DRFSEARCH_SERVE")]
    pub serve: bool,
}

/// The dataset `up` serves and `--submit` searches: `--data`, the sample, or (to submit with
/// neither) the synthetic default written beside the database. Opened and checked here,
/// before anything starts.
fn dataset(a: &Args) -> anyhow::Result<Option<PathBuf>> {
    if !a.submit && drfsearch_sim::dataset::resolve(a.batch.data.as_deref()) == Resolved::NotFound {
        return Ok(None);
    }
    let beside_db = std::path::absolute(&a.config.db)?
        .parent()
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
    let synthetic_at = beside_db.join("drfsearch-synth.zarr");
    let chosen = crate::common::dataset(a.batch.data.as_deref(), Some(&synthetic_at))?;
    let path = chosen.path();
    if a.submit {
        a.batch.check_on(path)?;
    } else {
        drfsearch_sim::dataset::open("--data", path)?;
    }
    Ok(Some(std::path::absolute(path)?))
}

pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(a.workers <= 256, "--workers {} is above 256", a.workers);
    let data = dataset(&a)?;
    runtime()?.block_on(async move {
        let signal = shutdown_on_signal();
        // Its own data: the dataset `--submit` searches is the default dataset root.
        let roots: Vec<&Path> = data.iter().map(PathBuf::as_path).collect();
        let config = a.config.with_default_roots(&roots);
        let embedded = start_embedded(&config, a.port, &a.worker, a.workers, "up-worker").await?;
        let url = embedded.url.clone();
        eprintln!(
            "coordinator on {url} (database {}), {} workers; Ctrl-C to stop",
            a.config.db.display(),
            a.workers
        );
        let mut outcome = Ok(());
        if a.submit {
            let mut client = connect(&url).await?;
            let followed = async {
                let data = data.as_deref().context("a dataset to submit")?;
                let r = submit(&mut client, a.batch.request_on(data)).await?;
                watch(&mut client, &r.batch_id).await?;
                crate::cmd::results::print_batch(&mut client, &r.batch_id, false).await?;
                anyhow::Ok(())
            };
            outcome = tokio::select! {
                r = followed => r,
                _ = signal.cancelled() => Ok(()),
            };
            if a.serve && outcome.is_ok() {
                signal.cancelled().await;
            }
        } else {
            signal.cancelled().await;
        }
        embedded.stop().await?;
        outcome
    })
}
