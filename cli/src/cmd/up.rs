//! `drfsearch up`: the whole service in one process on loopback: a coordinator on a local
//! SQLite file (created and migrated before anything connects) and N search workers, and
//! optionally a batch submitted from a dataset, followed to the end and printed. Ctrl-C stops
//! the workers (drain) and then the coordinator.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};

use anyhow::Context;
use tokio::task::JoinSet;
use tokio_util::sync::CancellationToken;

use crate::cmd::client::{connect, runtime, shutdown_on_signal};
use crate::cmd::serve::{CoordinatorConfigArgs, LOOPBACK_IDLE_POLL, open};
use crate::cmd::submit::{BatchArgs, submit, watch};
use crate::cmd::worker::WorkerOptions;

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

pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(a.workers <= 256, "--workers {} is above 256", a.workers);
    runtime()?.block_on(async move {
        let signal = shutdown_on_signal();
        // The only process that touches the file: it creates and migrates it first.
        let c = open(&a.config, LOOPBACK_IDLE_POLL).await?;
        let addr = SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), a.port);
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .with_context(|| format!("binding {addr}"))?;
        let addr = listener.local_addr()?;
        let url = format!("http://{addr}");
        let coordinator_stop = CancellationToken::new();
        let server = tokio::spawn(drfsearch_coordinator::serve(
            listener,
            c.clone(),
            coordinator_stop.clone(),
        ));
        let workers_stop = CancellationToken::new();
        let mut workers = JoinSet::new();
        for i in 0..a.workers {
            let cfg = a.worker.config(&url, Some(format!("up-worker-{i}")))?;
            workers.spawn(drfsearch_worker::service::run(cfg, workers_stop.clone()));
        }
        eprintln!(
            "coordinator on {url} (database {}), {} workers; Ctrl-C to stop",
            a.config.db.display(),
            a.workers
        );
        let mut outcome = Ok(());
        if a.submit {
            let mut client = connect(&url).await?;
            let followed = async {
                let r = submit(&mut client, a.batch.request()).await?;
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
        workers_stop.cancel();
        while let Some(w) = workers.join_next().await {
            match w {
                Ok(Err(e)) => tracing::warn!(cause = %e, "worker stopped with an error"),
                Err(e) => tracing::warn!(cause = %e, "worker task failed"),
                Ok(Ok(())) => {}
            }
        }
        coordinator_stop.cancel();
        server.await.context("coordinator task")??;
        c.store.close().await;
        outcome
    })
}
