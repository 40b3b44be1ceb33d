//! What the networked subcommands share: the `--coordinator` address with the token and TLS
//! files a client presents, a tokio runtime, SearchService and WorkService clients, and a
//! shutdown token cancelled by Ctrl-C or SIGTERM.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use drfsearch_proto::client::{Channel, ClientSecurity, ClientTls, Token};
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use tokio_util::sync::CancellationToken;

/// Largest message the CLI sends or accepts (scene results with every series, a policy's
/// weights in one PublishPolicy message): the contract's default, which is also the
/// coordinator's default `Config::max_message_bytes`.
pub use drfsearch_proto::MAX_MESSAGE_BYTES;

/// Where the coordinator listens, and what this client presents to it.
#[derive(Debug, Clone, clap::Args)]
pub struct CoordinatorAddr {
    /// The coordinator's gRPC endpoint (`https://` for TLS).
    #[arg(
        long = "coordinator",
        default_value = "http://127.0.0.1:50051",
        env = "DRFSEARCH_COORDINATOR"
    )]
    pub url: String,
    /// File holding this client's bearer token (its first line; `#` comments skipped). Without
    /// it the token is read from the DRFSEARCH_TOKEN variable, if set; never from an argument.
    #[arg(long, env = "DRFSEARCH_TOKEN_FILE")]
    pub token_file: Option<PathBuf>,
    /// PEM file of the CA that signed the coordinator's certificate (`https://` URLs; default:
    /// the system's roots).
    #[arg(long, env = "DRFSEARCH_CA_FILE")]
    pub ca_file: Option<PathBuf>,
    /// PEM client certificate, for a coordinator that requires one from workers (mutual TLS).
    #[arg(long, env = "DRFSEARCH_CLIENT_CERT", requires = "client_key")]
    pub client_cert: Option<PathBuf>,
    /// PEM key of `--client-cert`.
    #[arg(long, env = "DRFSEARCH_CLIENT_KEY", requires = "client_cert")]
    pub client_key: Option<PathBuf>,
}

impl CoordinatorAddr {
    /// The token and TLS settings the flags (and DRFSEARCH_TOKEN) name, read now.
    pub fn security(&self) -> anyhow::Result<ClientSecurity> {
        Ok(ClientSecurity {
            token: Token::from_file_or_env(self.token_file.as_deref())?,
            tls: ClientTls::from_files(
                self.ca_file.as_deref(),
                self.client_cert.as_deref(),
                self.client_key.as_deref(),
            )?,
        })
    }

    pub async fn connect(&self) -> anyhow::Result<SearchServiceClient<Channel>> {
        Ok(
            SearchServiceClient::new(channel(&self.url, &self.security()?).await?)
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
    }

    /// A WorkService client (`publish` sends a policy's weights in one PublishPolicy message,
    /// so it needs the same limit as the server's `max_message_bytes`).
    pub async fn connect_work(&self) -> anyhow::Result<WorkServiceClient<Channel>> {
        Ok(
            WorkServiceClient::new(channel(&self.url, &self.security()?).await?)
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
    }
}

/// A connected channel to the coordinator at `url`.
async fn channel(url: &str, security: &ClientSecurity) -> anyhow::Result<Channel> {
    let endpoint = security
        .endpoint(url)?
        .connect_timeout(Duration::from_secs(10));
    security
        .connect(endpoint)
        .await
        .with_context(|| format!("connecting to the coordinator at {url}"))
}

/// A SearchService client on `url` without a token (the CLI's own loopback coordinator).
pub async fn connect(url: &str) -> anyhow::Result<SearchServiceClient<Channel>> {
    Ok(drfsearch_harness::loopback::search_client(url).await?)
}

/// A multi-threaded runtime for one subcommand.
pub fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")
}

/// A token cancelled on the first Ctrl-C or SIGTERM (must be called inside the runtime).
pub fn shutdown_on_signal() -> CancellationToken {
    let token = CancellationToken::new();
    let t = token.clone();
    tokio::spawn(async move {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            match signal(SignalKind::terminate()) {
                Ok(mut term) => {
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {}
                        _ = term.recv() => {}
                    }
                }
                Err(_) => {
                    let _ = tokio::signal::ctrl_c().await;
                }
            }
        }
        #[cfg(not(unix))]
        {
            let _ = tokio::signal::ctrl_c().await;
        }
        tracing::info!("shutdown requested");
        t.cancel();
    });
    token
}

/// A status error with its message only (no transport internals).
pub fn status(what: &str, s: tonic::Status) -> anyhow::Error {
    anyhow::anyhow!("{what}: {} ({:?})", s.message(), s.code())
}
