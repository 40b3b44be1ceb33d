//! A coordinator and its search workers in one process on loopback: `drfsearch up`, `cycle`
//! and `bench-up` run the service this way, and [`crate::bench_up`] times it. The database is
//! opened (created and migrated) by the caller before the server starts, so nothing connects to
//! a file that is still being migrated; the server starts before the workers, which then find it
//! at their first registration.

use std::net::{Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use drfsearch_coordinator::{Config, Coordinator, PolicyVersion, ServeError};
use drfsearch_worker::service::{PolicyPackage, WorkerConfig, WorkerError};
use tokio::task::{JoinHandle, JoinSet};
use tokio_util::sync::CancellationToken;

/// Why the embedded service could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("binding {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("the coordinator's server: {0}")]
    Serve(#[from] ServeError),
    #[error("the coordinator's server task: {0}")]
    Task(#[from] tokio::task::JoinError),
    #[error("opening the database {}: {source}", path.display())]
    Open {
        path: PathBuf,
        source: drfsearch_coordinator::Error,
    },
    #[error("registering policy {version}: {source}")]
    Register {
        version: String,
        source: drfsearch_coordinator::Error,
    },
}

/// A coordinator's configuration and the policy versions it registers when missing.
#[derive(Debug, Clone)]
pub struct Setup {
    pub config: Config,
    pub policies: Vec<(PolicyVersion, PolicyPackage)>,
}

/// Opens (creates and migrates) the database at `db` with `setup`'s configuration and
/// registers its policies, skipping versions the database already has.
pub async fn open(db: &Path, setup: &Setup) -> Result<Arc<Coordinator>, Error> {
    let c = Coordinator::open(db, setup.config.clone())
        .await
        .map_err(|source| Error::Open {
            path: db.to_path_buf(),
            source,
        })?;
    for (version, pkg) in &setup.policies {
        let registered = c
            .register_if_absent(version, &pkg.manifest_json, &pkg.weights)
            .await
            .map_err(|source| Error::Register {
                version: version.to_string(),
                source,
            })?;
        if registered {
            tracing::info!(version = %version, "policy registered");
        }
    }
    Ok(c)
}

/// A coordinator serving on 127.0.0.1 and search workers pulling from it, all in this process.
pub struct Embedded {
    pub coordinator: Arc<Coordinator>,
    /// The coordinator's endpoint, `http://127.0.0.1:<port>`.
    pub url: String,
    server: JoinHandle<Result<(), ServeError>>,
    server_stop: CancellationToken,
    workers: JoinSet<Result<(), WorkerError>>,
    workers_stop: CancellationToken,
}

impl std::fmt::Debug for Embedded {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Embedded")
            .field("url", &self.url)
            .field("workers", &self.workers.len())
            .finish_non_exhaustive()
    }
}

impl Embedded {
    /// Serves `coordinator` on 127.0.0.1:`port` (0: any free port) and starts `workers`
    /// search workers with `worker`'s settings, named `<name>-<i>` (their coordinator is this
    /// server, whatever `worker.coordinator` says).
    pub async fn start(
        coordinator: Arc<Coordinator>,
        port: u16,
        worker: &WorkerConfig,
        workers: u32,
        name: &str,
    ) -> Result<Embedded, Error> {
        let addr = SocketAddr::from((Ipv4Addr::LOCALHOST, port));
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|source| Error::Bind { addr, source })?;
        let local = listener
            .local_addr()
            .map_err(|source| Error::Bind { addr, source })?;
        let url = format!("http://{local}");
        let server_stop = CancellationToken::new();
        let server = tokio::spawn(drfsearch_coordinator::serve(
            listener,
            coordinator.clone(),
            server_stop.clone(),
        ));
        let workers_stop = CancellationToken::new();
        let mut set = JoinSet::new();
        for i in 0..workers {
            let cfg = WorkerConfig {
                coordinator: url.clone(),
                name: format!("{name}-{i}"),
                ..worker.clone()
            };
            set.spawn(drfsearch_worker::service::run(cfg, workers_stop.clone()));
        }
        Ok(Embedded {
            coordinator,
            url,
            server,
            server_stop,
            workers: set,
            workers_stop,
        })
    }

    /// Drains the workers and waits for each (a failed one is logged).
    pub async fn stop_workers(&mut self) {
        self.workers_stop.cancel();
        while let Some(w) = self.workers.join_next().await {
            match w {
                Ok(Err(e)) => tracing::warn!(cause = %e, "worker stopped with an error"),
                Err(e) => tracing::warn!(cause = %e, "worker task failed"),
                Ok(Ok(())) => {}
            }
        }
    }

    /// Stops the workers, then the coordinator, and closes the database.
    pub async fn stop(mut self) -> Result<(), Error> {
        self.stop_workers().await;
        self.server_stop.cancel();
        self.server.await??;
        self.coordinator.close().await;
        Ok(())
    }
}
