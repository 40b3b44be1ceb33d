//! The coordinator's command-line options (the `clap` feature): [`CoordinatorConfigArgs`], the
//! settings `drfsearch coordinator`, `up`, `bench-up`, `cycle` and `chaos` share (so the same
//! flag means the same thing in each), mapped onto [`Config`], and [`SecurityArgs`], who may
//! call a served coordinator and over what, mapped onto [`ServeOptions`].

use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::auth::{AuthError, Role, ServerTls, Tokens};
use crate::connections::ConnectionLimits;
use crate::limits::ClientLimits;
use crate::{Config, ConfigError, ServeOptions};

/// A flag out of range (the message names it), or what the configuration's own checks say.
#[derive(Debug, thiserror::Error)]
pub enum FlagError {
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Auth(#[from] AuthError),
}

/// `Err(FlagError::Invalid(message))` unless `ok`.
fn ensure(ok: bool, message: impl Into<String>) -> Result<(), FlagError> {
    if ok {
        Ok(())
    } else {
        Err(FlagError::Invalid(message.into()))
    }
}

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
    pub round_trigger: crate::config::RoundTrigger,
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

    /// The coordinator configuration; `idle_poll` is the command's `--idle-poll-ms` default.
    pub fn config(&self, idle_poll: Duration) -> Result<Config, FlagError> {
        ensure(
            self.lease_s.is_finite() && self.lease_s > 0.0,
            "--lease-s must be positive",
        )?;
        let lease = Duration::from_secs_f64(self.lease_s);
        ensure(
            self.round_lease_s.is_finite() && self.round_lease_s > 0.0,
            "--round-lease-s must be positive",
        )?;
        ensure(
            self.shutdown_grace_s.is_finite() && self.shutdown_grace_s >= 0.0,
            "--shutdown-grace-s must be non-negative",
        )?;
        ensure(
            self.stall_timeout_s.is_finite() && self.stall_timeout_s > 0.0,
            "--stall-timeout-s must be positive",
        )?;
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

/// Who may call the coordinator and over what. Tokens come from files or environment
/// variables, never from arguments (every user of the machine can read those).
#[derive(Debug, Clone, clap::Args)]
pub struct SecurityArgs {
    /// File of client tokens (SearchService: submit, watch, results, policies, rounds), one
    /// per line, `#` comments; repeatable. The DRFSEARCH_CLIENT_TOKENS variable may hold more
    /// (comma-separated). No token of any role configured: authentication is off.
    #[arg(long, env = "DRFSEARCH_CLIENT_TOKEN_FILE")]
    pub client_token_file: Vec<PathBuf>,
    /// File of worker tokens (WorkService: search workers and trainers, PublishPolicy
    /// included); repeatable; also DRFSEARCH_WORKER_TOKENS.
    #[arg(long, env = "DRFSEARCH_WORKER_TOKEN_FILE")]
    pub worker_token_file: Vec<PathBuf>,
    /// File of admin tokens (both services: `drfsearch publish`, operators); repeatable; also
    /// DRFSEARCH_ADMIN_TOKENS.
    #[arg(long, env = "DRFSEARCH_ADMIN_TOKEN_FILE")]
    pub admin_token_file: Vec<PathBuf>,
    /// PEM certificate (chain) of this server: serve TLS (clients then use https:// URLs).
    #[arg(long, env = "DRFSEARCH_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, env = "DRFSEARCH_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA whose client certificates workers must present (mutual TLS on WorkService;
    /// SearchService clients may present one but need not).
    #[arg(long, env = "DRFSEARCH_TLS_CLIENT_CA", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// Do not serve gRPC reflection (it shows the schema, never data).
    #[arg(long, env = "DRFSEARCH_NO_REFLECTION")]
    pub no_reflection: bool,
    /// Serve beyond loopback with no token configured: anyone who reaches the port may submit,
    /// cancel, register as a worker and publish policies. Without it such a coordinator
    /// refuses to start.
    #[arg(long, env = "DRFSEARCH_INSECURE")]
    pub insecure: bool,
    /// Connections open at once; one more is closed as soon as it is accepted.
    #[arg(long, default_value_t = ConnectionLimits::default().max, env = "DRFSEARCH_MAX_CONNECTIONS")]
    pub max_connections: usize,
    /// Seconds a new connection has to send its first bytes.
    #[arg(long, default_value_t = ConnectionLimits::default().handshake.as_secs_f64(), env = "DRFSEARCH_HANDSHAKE_TIMEOUT_S")]
    pub handshake_timeout_s: f64,
    /// Longest silence of an established connection (seconds; above the clients' HTTP/2
    /// keep-alive interval plus its timeout).
    #[arg(long, default_value_t = ConnectionLimits::default().idle.as_secs_f64(), env = "DRFSEARCH_IDLE_TIMEOUT_S")]
    pub idle_timeout_s: f64,
    /// SearchService calls of one client in flight at once (a client is its token).
    #[arg(long, default_value_t = ClientLimits::default().concurrent, env = "DRFSEARCH_CLIENT_MAX_IN_FLIGHT")]
    pub client_max_in_flight: u32,
    /// SearchService calls one client may start per second, on average.
    #[arg(long, default_value_t = ClientLimits::default().per_second, env = "DRFSEARCH_CLIENT_CALLS_PER_S")]
    pub client_calls_per_s: f64,
    /// Calls one client may start at once after being idle.
    #[arg(long, default_value_t = ClientLimits::default().burst, env = "DRFSEARCH_CLIENT_BURST")]
    pub client_burst: f64,
    /// SubmitBatch calls of all clients decoded and validated at once (default: half the
    /// cores); later ones wait.
    #[arg(long, default_value_t = ClientLimits::default().submissions, env = "DRFSEARCH_MAX_CONCURRENT_SUBMISSIONS")]
    pub max_concurrent_submissions: u32,
    /// Also serve the gRPC health service alone, in plaintext, on this address: for probes
    /// that speak no TLS (Kubernetes' gRPC probes) in front of a TLS-only coordinator.
    #[arg(long, env = "DRFSEARCH_HEALTH_LISTEN")]
    pub health_listen: Option<std::net::SocketAddr>,
}

impl SecurityArgs {
    /// The server options these flags and the token variables name, read now.
    pub fn options(&self) -> Result<ServeOptions, FlagError> {
        let mut tokens = Tokens::default();
        for (role, files, var) in [
            (
                Role::Client,
                &self.client_token_file,
                "DRFSEARCH_CLIENT_TOKENS",
            ),
            (
                Role::Worker,
                &self.worker_token_file,
                "DRFSEARCH_WORKER_TOKENS",
            ),
            (
                Role::Admin,
                &self.admin_token_file,
                "DRFSEARCH_ADMIN_TOKENS",
            ),
        ] {
            for f in files {
                tokens.add_file(role, f)?;
            }
            if let Ok(list) = std::env::var(var) {
                // Set but empty (a template with an unfilled value): refused, not read as
                // "no tokens", which would turn authentication off.
                ensure(
                    tokens_in_list(&list) > 0,
                    format!("{var} is set but holds no token (unset it, or put the tokens in it)"),
                )?;
                tokens.add_list(role, &list, var)?;
            }
        }
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Some(ServerTls::from_files(
                cert,
                key,
                self.tls_client_ca.as_deref(),
            )?),
            _ => None,
        };
        ensure(
            self.max_connections >= 1,
            "--max-connections must be at least 1",
        )?;
        ensure(
            self.client_max_in_flight >= 1 && self.max_concurrent_submissions >= 1,
            "--client-max-in-flight and --max-concurrent-submissions must be at least 1",
        )?;
        ensure(
            self.client_calls_per_s.is_finite() && self.client_calls_per_s >= 0.0,
            "--client-calls-per-s must be a non-negative number",
        )?;
        ensure(
            self.client_burst.is_finite() && self.client_burst >= 1.0,
            "--client-burst must be at least 1",
        )?;
        Ok(ServeOptions {
            tokens,
            tls,
            reflection: !self.no_reflection,
            insecure: self.insecure,
            health_listen: self.health_listen,
            connections: ConnectionLimits {
                max: self.max_connections,
                handshake: seconds("--handshake-timeout-s", self.handshake_timeout_s)?,
                idle: seconds("--idle-timeout-s", self.idle_timeout_s)?,
            },
            client_limits: ClientLimits {
                concurrent: self.client_max_in_flight,
                per_second: self.client_calls_per_s,
                burst: self.client_burst,
                submissions: self.max_concurrent_submissions,
            },
        })
    }
}

/// A positive number of seconds from `flag`.
fn seconds(flag: &str, s: f64) -> Result<Duration, FlagError> {
    ensure(s.is_finite() && s > 0.0, format!("{flag} must be positive"))?;
    Ok(Duration::from_secs_f64(s))
}

/// How many tokens a token variable's value lists (comma, space or newline separated).
fn tokens_in_list(list: &str) -> usize {
    list.split(|c: char| c == ',' || c.is_whitespace())
        .filter(|t| !t.is_empty())
        .count()
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        security: super::SecurityArgs,
    }

    /// Token files of every role are read (one token per line, comments skipped) and a file
    /// without a token is refused, naming the file but not printing any token.
    #[test]
    fn token_files_are_read_by_role() {
        let dir = tempfile::tempdir().expect("tempdir");
        let client = dir.path().join("client.tokens");
        std::fs::write(
            &client,
            "# rotated\nclient-token-aaaaaaaaaaaa\nclient-token-bbbbbbbbbbbb\n",
        )
        .expect("write");
        let worker = dir.path().join("worker.tokens");
        std::fs::write(&worker, "worker-token-cccccccccccc\n").expect("write");
        let empty = dir.path().join("empty.tokens");
        std::fs::write(&empty, "# nothing yet\n").expect("write");
        let path = |p: &std::path::Path| p.to_str().expect("utf-8").to_string();
        let args = Cli::parse_from([
            "x".to_string(),
            "--client-token-file".into(),
            path(&client),
            "--worker-token-file".into(),
            path(&worker),
        ]);
        let o = args.security.options().expect("options");
        assert_eq!(
            format!("{:?}", o.tokens),
            "Tokens(client: 2, worker: 1, admin: 0)"
        );
        assert!(o.reflection && o.tls.is_none());
        let args = Cli::parse_from(["x".to_string(), "--admin-token-file".into(), path(&empty)]);
        let e = args.security.options().expect_err("empty file");
        assert!(e.to_string().contains("empty.tokens"), "{e}");
        // A certificate needs its key.
        assert!(Cli::try_parse_from(["x", "--tls-cert", "c.pem"]).is_err());
    }
}
