//! `drfsearch coordinator`: run the coordinator (gRPC SearchService + WorkService, health,
//! reflection, the reaper, optionally a Prometheus endpoint) until Ctrl-C or SIGTERM.
//!
//! Only wiring: flags -> `drfsearch_coordinator::Config` (the flags `up` shares, in
//! `cmd/serve.rs`) and `ServeOptions` (tokens, TLS, reflection: [`SecurityArgs`]), bind the
//! listener, `serve_with`.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use drfsearch_coordinator::auth::{Role, ServerTls, Tokens};
use drfsearch_coordinator::connections::ConnectionLimits;
use drfsearch_coordinator::limits::ClientLimits;
use drfsearch_coordinator::{Config, ServeOptions, serve_with};

use crate::cmd::serve::{CoordinatorConfigArgs, open};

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
    pub fn options(&self) -> anyhow::Result<ServeOptions> {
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
                anyhow::ensure!(
                    tokens_in_list(&list) > 0,
                    "{var} is set but holds no token (unset it, or put the tokens in it)"
                );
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
        anyhow::ensure!(
            self.max_connections >= 1,
            "--max-connections must be at least 1"
        );
        anyhow::ensure!(
            self.client_max_in_flight >= 1 && self.max_concurrent_submissions >= 1,
            "--client-max-in-flight and --max-concurrent-submissions must be at least 1"
        );
        anyhow::ensure!(
            self.client_calls_per_s.is_finite() && self.client_calls_per_s >= 0.0,
            "--client-calls-per-s must be a non-negative number"
        );
        anyhow::ensure!(
            self.client_burst.is_finite() && self.client_burst >= 1.0,
            "--client-burst must be at least 1"
        );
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
fn seconds(flag: &str, s: f64) -> anyhow::Result<std::time::Duration> {
    anyhow::ensure!(s.is_finite() && s > 0.0, "{flag} must be positive");
    Ok(std::time::Duration::from_secs_f64(s))
}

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

/// How many tokens a token variable's value lists (comma, space or newline separated).
fn tokens_in_list(list: &str) -> usize {
    list.split(|c: char| c == ',' || c.is_whitespace())
        .filter(|t| !t.is_empty())
        .count()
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
