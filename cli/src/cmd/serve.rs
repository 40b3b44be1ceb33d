//! Opening the coordinator for `drfsearch coordinator`, `up` and `bench-up`: its flags mapped onto
//! `drfsearch_coordinator::Config`, the SQLite file created and migrated (by this process
//! only, before anything connects), and the built-in scripted policy versions (`replay`,
//! `stop`, `constant-speed`) plus an optional trained checkpoint registered when missing, so a
//! fresh database can be searched at once (verified and named by
//! `drfsearch_worker::policy::publish`, as `drfsearch publish` does).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use drfsearch_coordinator::{Config, Coordinator, PolicyVersion};
use drfsearch_harness::Embedded;
use drfsearch_harness::embedded::Setup;
use drfsearch_worker::policy::publish::read_checkpoint;
use drfsearch_worker::service::{PolicyPackage, WorkerConfig, builtin_policies};

use crate::cmd::worker::WorkerOptions;

/// Coordinator settings (mapped onto `drfsearch_coordinator::Config`), shared by
/// `drfsearch coordinator`, `up` and `bench-up` so the same flag means the same thing in each.
#[derive(Debug, Clone, clap::Args)]
pub struct CoordinatorConfigArgs {
    /// SQLite database file (created and migrated when missing).
    #[arg(long, default_value = "drfsearch.db", env = "DRFSEARCH_DB")]
    pub db: PathBuf,
    /// Most combinations per shard (the unit of a lease). Unset: a scene is one lease unless
    /// its combinations x steps exceed --lease-steps (combinations share worlds only within a
    /// lease, so every split steps shared worlds again).
    #[arg(long, env = "DRFSEARCH_SHARD_SIZE")]
    pub shard_size: Option<u64>,
    /// Most combination steps (combinations x window steps, the work a lease is expected to
    /// take) per lease: a scene with more is cut into equal power-of-two shards within it.
    #[arg(long, default_value_t = Config::default().lease_combination_steps, env = "DRFSEARCH_LEASE_STEPS")]
    pub lease_steps: u64,
    /// Seconds a leased shard's unroll may report no progress before its lease is no longer
    /// extended, heartbeats or not (a hung unroll); at least --lease-s.
    #[arg(long, default_value_t = Config::default().stall_timeout.as_secs_f64(), env = "DRFSEARCH_STALL_TIMEOUT_S")]
    pub stall_timeout_s: f64,
    /// Largest M (agents per scene) a batch may ask for.
    #[arg(long, default_value_t = Config::default().max_agents, env = "DRFSEARCH_MAX_AGENTS")]
    pub max_agents: u32,
    /// M when a request leaves it unset.
    #[arg(long, default_value_t = Config::default().default_agents, env = "DRFSEARCH_DEFAULT_AGENTS")]
    pub default_agents: u32,
    /// Largest number of simulated steps per scenario window.
    #[arg(long, default_value_t = Config::default().max_steps, env = "DRFSEARCH_MAX_STEPS")]
    pub max_steps: u32,
    /// Largest number of scenes per batch.
    #[arg(long, default_value_t = Config::default().max_scenes_per_batch, env = "DRFSEARCH_MAX_SCENES")]
    pub max_scenes: usize,
    /// Most logged frames in one scene's window (history and future included).
    #[arg(long = "max-frames", default_value_t = Config::default().max_frames_per_scene, env = "DRFSEARCH_MAX_FRAMES")]
    pub max_frames_per_scene: usize,
    /// Most agents in one logged frame (counted on the wire before an inline scene is decoded).
    #[arg(long, default_value_t = Config::default().max_agents_per_frame, env = "DRFSEARCH_MAX_AGENTS_PER_FRAME")]
    pub max_agents_per_frame: usize,
    /// Most agent observations in one batch, over every frame of every scene.
    #[arg(long, default_value_t = Config::default().max_agents_per_batch, env = "DRFSEARCH_MAX_AGENTS_PER_BATCH")]
    pub max_agents_per_batch: usize,
    /// Most bytes of one scene's window as stored and leased (at most a quarter of
    /// --max-message-bytes, so a lease response always has room for it).
    #[arg(long, default_value_t = Config::default().max_scene_bytes, env = "DRFSEARCH_MAX_SCENE_BYTES")]
    pub max_scene_bytes: usize,
    /// Most combinations one batch may ask for, over all its scenes.
    #[arg(long = "max-combinations", default_value_t = Config::default().max_combinations_per_batch, env = "DRFSEARCH_MAX_COMBINATIONS")]
    pub max_combinations_per_batch: u64,
    /// Most leases one poll hands out, whatever the worker's free slots.
    #[arg(long, default_value_t = Config::default().max_leases_per_poll, env = "DRFSEARCH_MAX_LEASES_PER_POLL")]
    pub max_leases_per_poll: u32,
    /// Largest gRPC message accepted or sent (bytes).
    #[arg(long, default_value_t = Config::default().max_message_bytes, env = "DRFSEARCH_MAX_MESSAGE_BYTES")]
    pub max_message_bytes: usize,
    /// Most combinations of one client's unfinished (pending or running) batches together; a
    /// submission over it is refused until some finish or are cancelled. A client is its
    /// token; clients without one share a quota.
    #[arg(long, default_value_t = Config::default().max_client_pending_combinations, env = "DRFSEARCH_MAX_CLIENT_PENDING_COMBINATIONS")]
    pub max_client_pending_combinations: u64,
    /// Lease duration without a heartbeat (seconds).
    #[arg(long, default_value_t = Config::default().lease_duration.as_secs_f64(), env = "DRFSEARCH_LEASE_S")]
    pub lease_s: f64,
    /// Leases a shard may get before it fails.
    #[arg(long, default_value_t = Config::default().max_attempts, env = "DRFSEARCH_MAX_ATTEMPTS")]
    pub max_attempts: u32,
    /// Interval of the reaper that requeues expired leases (milliseconds; at most the lease).
    #[arg(long, default_value_t = Config::default().reaper_interval.as_millis() as u64, env = "DRFSEARCH_REAPER_MS")]
    pub reaper_ms: u64,
    /// Wait suggested to a worker whose poll found no work (milliseconds). Default: 50 for
    /// `up` and `bench-up`, whose workers are on loopback (a worker that polled just before a
    /// submit would otherwise sit idle that long before its first lease); 500 for
    /// `coordinator`, where many remote workers may be idle at once.
    #[arg(long, env = "DRFSEARCH_IDLE_POLL_MS")]
    pub idle_poll_ms: Option<u64>,
    /// After SIGTERM, seconds in-flight requests and open connections get before they are
    /// closed (a hung client never acknowledges HTTP/2's graceful close).
    #[arg(long, default_value_t = Config::default().shutdown_grace.as_secs_f64(), env = "DRFSEARCH_SHUTDOWN_GRACE_S")]
    pub shutdown_grace_s: f64,
    /// Do not register the built-in scripted policy versions (`replay`, `stop`,
    /// `constant-speed`).
    #[arg(long, env = "DRFSEARCH_NO_BUILTIN_POLICIES")]
    pub no_builtin_policies: bool,
    /// Also register this trained checkpoint folder as policy version `il-<manifest version>`
    /// when missing (it is loaded first, as a worker would).
    #[arg(long, env = "DRFSEARCH_REGISTER_CHECKPOINT")]
    pub register_checkpoint: Option<PathBuf>,
    /// When pending augmentation jobs become a training round: `batch-complete` (when the
    /// batch that produced them finished), `pending:N` (N jobs of one version pending) or
    /// `on-demand` (only `drfsearch retrain --policy V`).
    #[arg(
        long,
        default_value = "batch-complete",
        env = "DRFSEARCH_ROUND_TRIGGER"
    )]
    pub round_trigger: drfsearch_coordinator::config::RoundTrigger,
    /// Lease of a training round without a trainer's poll (seconds).
    #[arg(long, default_value_t = Config::default().round_lease_duration.as_secs_f64(), env = "DRFSEARCH_ROUND_LEASE_S")]
    pub round_lease_s: f64,
    /// Rounds of retraining a cycle runs: a child's fresh search queues the next round's jobs
    /// only while its generation is below this.
    #[arg(long, default_value_t = Config::default().max_generations, env = "DRFSEARCH_MAX_GENERATIONS")]
    pub max_generations: u32,
    /// A directory whose datasets SubmitBatch dataset references may name (repeatable; the
    /// variable takes a comma-separated list). References resolve only under these, symlinks
    /// and `..` included; anything else is refused with PermissionDenied. None: `coordinator`
    /// reads no dataset (clients send scenes inline); `up`, `bench-up` and `cycle` default to
    /// the datasets they submit themselves.
    #[arg(
        long = "dataset-root",
        env = "DRFSEARCH_DATASET_ROOTS",
        value_delimiter = ','
    )]
    pub dataset_roots: Vec<PathBuf>,
}

/// `--idle-poll-ms` of `up` and `bench-up` when unset (see [`CoordinatorConfigArgs`]).
pub const LOOPBACK_IDLE_POLL: Duration = Duration::from_millis(50);

impl CoordinatorConfigArgs {
    /// The flags' defaults (and the DRFSEARCH_* variables that set them), as `up` would parse
    /// them, on database `db` (`bench-up`, `cycle`, `chaos`).
    pub fn defaults(db: PathBuf) -> CoordinatorConfigArgs {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Defaults {
            #[command(flatten)]
            c: CoordinatorConfigArgs,
        }
        CoordinatorConfigArgs {
            db,
            ..Defaults::parse_from(["drfsearch"]).c
        }
    }

    /// These settings with `roots` as the dataset roots unless some were given (`up`,
    /// `bench-up` and `cycle`: the datasets they submit).
    pub fn with_default_roots(&self, roots: &[&Path]) -> CoordinatorConfigArgs {
        let mut a = self.clone();
        if a.dataset_roots.is_empty() {
            a.dataset_roots = roots.iter().map(|p| p.to_path_buf()).collect();
        }
        a
    }

    /// The coordinator's configuration and the policies it registers.
    pub fn setup(&self, idle_poll: Duration) -> anyhow::Result<Setup> {
        Ok(Setup {
            config: self.config(idle_poll)?,
            policies: policy_packages(
                !self.no_builtin_policies,
                self.register_checkpoint.as_deref(),
            )?,
        })
    }

    /// The coordinator configuration; `idle_poll` is the command's `--idle-poll-ms` default.
    pub fn config(&self, idle_poll: Duration) -> anyhow::Result<Config> {
        anyhow::ensure!(
            self.lease_s.is_finite() && self.lease_s > 0.0,
            "--lease-s must be positive"
        );
        let lease = Duration::from_secs_f64(self.lease_s);
        anyhow::ensure!(
            self.round_lease_s.is_finite() && self.round_lease_s > 0.0,
            "--round-lease-s must be positive"
        );
        anyhow::ensure!(
            self.shutdown_grace_s.is_finite() && self.shutdown_grace_s >= 0.0,
            "--shutdown-grace-s must be non-negative"
        );
        anyhow::ensure!(
            self.stall_timeout_s.is_finite() && self.stall_timeout_s > 0.0,
            "--stall-timeout-s must be positive"
        );
        let idle = self.idle_poll_ms.map_or(idle_poll, Duration::from_millis);
        let cfg = Config {
            shard_size: self.shard_size,
            lease_combination_steps: self.lease_steps,
            stall_timeout: Duration::from_secs_f64(self.stall_timeout_s),
            max_agents: self.max_agents,
            default_agents: self.default_agents,
            max_steps: self.max_steps,
            max_scenes_per_batch: self.max_scenes,
            max_client_pending_combinations: self.max_client_pending_combinations,
            max_frames_per_scene: self.max_frames_per_scene,
            max_agents_per_frame: self.max_agents_per_frame,
            max_agents_per_batch: self.max_agents_per_batch,
            max_scene_bytes: self.max_scene_bytes,
            max_combinations_per_batch: self.max_combinations_per_batch,
            max_leases_per_poll: self.max_leases_per_poll,
            max_message_bytes: self.max_message_bytes,
            lease_duration: lease,
            max_attempts: self.max_attempts,
            reaper_interval: Duration::from_millis(self.reaper_ms).min(lease),
            idle_poll_interval: idle.max(Duration::from_millis(1)).min(lease / 2),
            round_trigger: self.round_trigger,
            round_lease_duration: Duration::from_secs_f64(self.round_lease_s),
            max_generations: self.max_generations,
            dataset_roots: self.dataset_roots.clone(),
            shutdown_grace: Duration::from_secs_f64(self.shutdown_grace_s),
            ..Config::default()
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

/// Opens the database (the only process that creates and migrates it) and registers the
/// policy versions asked for; `idle_poll` as in [`CoordinatorConfigArgs::config`].
pub async fn open(
    a: &CoordinatorConfigArgs,
    idle_poll: Duration,
) -> anyhow::Result<Arc<Coordinator>> {
    Ok(drfsearch_harness::embedded::open(&a.db, &a.setup(idle_poll)?).await?)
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
) -> anyhow::Result<Embedded> {
    let coordinator = open(config, LOOPBACK_IDLE_POLL).await?;
    let worker = worker.config(&WorkerConfig::default().coordinator, None)?;
    Ok(Embedded::start(coordinator, port, &worker, workers, name).await?)
}

/// The built-in scripted versions (`replay`, `stop`, `constant-speed`) and a trained
/// checkpoint (as `il-<version>`, loaded first as a worker would), to register when missing.
pub fn policy_packages(
    builtin: bool,
    checkpoint: Option<&Path>,
) -> anyhow::Result<Vec<(PolicyVersion, PolicyPackage)>> {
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
