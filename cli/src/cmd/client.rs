//! What the networked subcommands share: the `--coordinator` address with the token and TLS
//! files a client presents, a tokio runtime, SearchService and WorkService clients, and a
//! shutdown token cancelled by Ctrl-C or SIGTERM.

use anyhow::Context;
use drfsearch_proto::client::Channel;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use tokio_util::sync::CancellationToken;

/// Largest message the CLI sends or accepts (scene results with every series, a policy's
/// weights in one PublishPolicy message): the contract's default, which is also the
/// coordinator's default `Config::max_message_bytes`.
pub use drfsearch_proto::MAX_MESSAGE_BYTES;

pub use drfsearch_proto::flags::CoordinatorAddr;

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
