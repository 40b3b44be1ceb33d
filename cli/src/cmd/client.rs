//! What the networked subcommands share: the `--coordinator` address, a tokio runtime, a
//! SearchService client, and a shutdown token cancelled by Ctrl-C or SIGTERM.

use std::time::Duration;

use anyhow::Context;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use tokio_util::sync::CancellationToken;
use tonic::transport::{Channel, Endpoint};

/// Largest message the CLI sends or accepts (scene results with every series, a policy's
/// weights in one PublishPolicy message): the contract's default, which is also the
/// coordinator's default `Config::max_message_bytes`.
pub use drfsearch_proto::MAX_MESSAGE_BYTES;

/// Where the coordinator listens.
#[derive(Debug, Clone, clap::Args)]
pub struct CoordinatorAddr {
    /// The coordinator's gRPC endpoint.
    #[arg(
        long = "coordinator",
        default_value = "http://127.0.0.1:50051",
        env = "DRFSEARCH_COORDINATOR"
    )]
    pub url: String,
}

impl CoordinatorAddr {
    pub async fn connect(&self) -> anyhow::Result<SearchServiceClient<Channel>> {
        connect(&self.url).await
    }

    pub async fn connect_work(&self) -> anyhow::Result<WorkServiceClient<Channel>> {
        connect_work(&self.url).await
    }
}

/// A connected channel to the coordinator at `url`.
async fn channel(url: &str) -> anyhow::Result<Channel> {
    Endpoint::from_shared(url.to_string())
        .with_context(|| format!("coordinator address `{url}`"))?
        .connect_timeout(Duration::from_secs(10))
        .connect()
        .await
        .with_context(|| format!("connecting to the coordinator at {url}"))
}

/// A SearchService client on `url`.
pub async fn connect(url: &str) -> anyhow::Result<SearchServiceClient<Channel>> {
    Ok(SearchServiceClient::new(channel(url).await?)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// A WorkService client on `url` (`publish` sends a policy's weights in one PublishPolicy
/// message, so it needs the same limit as the server's `max_message_bytes`).
pub async fn connect_work(url: &str) -> anyhow::Result<WorkServiceClient<Channel>> {
    Ok(WorkServiceClient::new(channel(url).await?)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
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
