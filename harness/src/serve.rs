//! Opening a coordinator from its command-line options (the `clap` feature), for `drfsearch
//! coordinator`, `up`, `bench-up` and `cycle`: the settings mapped onto the coordinator's
//! `Config`, the SQLite file created and migrated (by this process only, before anything
//! connects), and the built-in scripted policy versions (`replay`, `stop`, `constant-speed`)
//! plus an optional trained checkpoint registered when missing, so a fresh database can be
//! searched at once (verified and named by `drfsearch_worker::policy::publish`, as `drfsearch
//! publish` does).

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use drfsearch_coordinator::flags::{CoordinatorConfigArgs, FlagError, LOOPBACK_IDLE_POLL};
use drfsearch_coordinator::ids::BadId;
use drfsearch_coordinator::{Coordinator, PolicyVersion};
use drfsearch_worker::policy::publish::{PublishError, read_checkpoint};
use drfsearch_worker::service::options::{OptionsError, WorkerOptions};
use drfsearch_worker::service::{PolicyPackage, WorkerConfig, builtin_policies};

use crate::Embedded;
use crate::embedded::{self, Setup};

/// Why a coordinator could not be set up from its options.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    #[error(transparent)]
    Flags(#[from] FlagError),
    #[error(transparent)]
    WorkerOptions(#[from] OptionsError),
    #[error(transparent)]
    Checkpoint(#[from] PublishError),
    #[error(transparent)]
    Version(#[from] BadId),
    #[error(transparent)]
    Embedded(#[from] embedded::Error),
}

/// The coordinator's configuration and the policies it registers; `idle_poll` is the
/// command's `--idle-poll-ms` default.
pub fn setup(a: &CoordinatorConfigArgs, idle_poll: Duration) -> Result<Setup, SetupError> {
    Ok(Setup {
        config: a.config(idle_poll)?,
        policies: policy_packages(!a.no_builtin_policies, a.register_checkpoint.as_deref())?,
    })
}

/// Opens the database (the only process that creates and migrates it) and registers the
/// policy versions asked for; `idle_poll` as in [`setup`].
pub async fn open(
    a: &CoordinatorConfigArgs,
    idle_poll: Duration,
) -> Result<Arc<Coordinator>, SetupError> {
    Ok(embedded::open(&a.db, &setup(a, idle_poll)?).await?)
}

/// `up`'s embedded service ([`Embedded`]): the database opened (and migrated) first, then the
/// server on 127.0.0.1:`port` (0: any free port), then `workers` search workers named
/// `<name>-<i>`.
pub async fn start_embedded(
    config: &CoordinatorConfigArgs,
    port: u16,
    worker: &WorkerOptions,
    workers: u32,
    name: &str,
) -> Result<Embedded, SetupError> {
    let coordinator = open(config, LOOPBACK_IDLE_POLL).await?;
    let worker = worker.config(&WorkerConfig::default().coordinator, None)?;
    Ok(Embedded::start(coordinator, port, &worker, workers, name).await?)
}

/// The built-in scripted versions (`replay`, `stop`, `constant-speed`) and a trained
/// checkpoint (as `il-<version>`, loaded first as a worker would), to register when missing.
pub fn policy_packages(
    builtin: bool,
    checkpoint: Option<&Path>,
) -> Result<Vec<(PolicyVersion, PolicyPackage)>, SetupError> {
    let mut packages: Vec<(String, PolicyPackage)> = Vec::new();
    if builtin {
        packages.extend(
            builtin_policies()
                .into_iter()
                .map(|(v, p)| (v.to_string(), p)),
        );
    }
    if let Some(dir) = checkpoint {
        let ck = read_checkpoint(dir)?;
        packages.push((ck.version, ck.package));
    }
    packages
        .into_iter()
        .map(|(v, p)| Ok((PolicyVersion::parse(&v)?, p)))
        .collect()
}
