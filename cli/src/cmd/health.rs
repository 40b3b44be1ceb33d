//! `drfsearch health`: one gRPC health check (`drfsearch_proto::health::check`), for container
//! health checks and scripts. Prints `SERVING` and exits 0, or prints one line on stderr and
//! exits 1.

use std::time::Duration;

use anyhow::Context;
use drfsearch_proto::health::{HealthError, check};

/// `drfsearch health`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The server's gRPC address: `http://HOST:PORT` or `HOST:PORT`.
    #[arg(
        long,
        default_value = "http://127.0.0.1:50051",
        env = "DRFSEARCH_HEALTH_ADDR"
    )]
    pub addr: String,
    /// The service to ask about, e.g. `drfsearch.v1.SearchService` (default: the server as a
    /// whole).
    #[arg(long, default_value = "", env = "DRFSEARCH_HEALTH_SERVICE")]
    pub service: String,
    /// Seconds to wait for the connection, and again for the answer.
    #[arg(long, default_value_t = 5.0, env = "DRFSEARCH_HEALTH_TIMEOUT_S")]
    pub timeout_s: f64,
}

impl Args {
    /// The check itself (the part tests call).
    pub async fn probe(&self) -> Result<(), HealthError> {
        let timeout = Duration::try_from_secs_f64(self.timeout_s)
            .ok()
            .filter(|t| !t.is_zero())
            .unwrap_or(Duration::from_secs(5));
        check(&self.addr, &self.service, timeout).await
    }
}

/// Runs the check; exits the process with 1 and a one-line message when it fails.
pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.timeout_s.is_finite() && a.timeout_s > 0.0,
        "--timeout-s must be a positive number of seconds"
    );
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    match rt.block_on(a.probe()) {
        Ok(()) => {
            println!("SERVING");
            Ok(())
        }
        Err(e) => {
            eprintln!("drfsearch health: {e}");
            std::process::exit(1)
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    fn args(argv: &[&str]) -> super::Args {
        #[derive(Debug, Parser)]
        struct Cli {
            #[command(flatten)]
            a: super::Args,
        }
        Cli::try_parse_from(argv).expect("args").a
    }

    /// A live coordinator on loopback answers SERVING for the server and for each service; a
    /// closed port and an unknown service fail with one line that names the address.
    #[test]
    fn serving_closed_port_and_unknown_service() {
        let rt = crate::cmd::client::runtime().expect("runtime");
        rt.block_on(async {
            let dir = tempfile::tempdir().expect("tempdir");
            let coordinator = drfsearch_coordinator::Coordinator::open(
                &dir.path().join("h.db"),
                drfsearch_coordinator::Config::default(),
            )
            .await
            .expect("open");
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
                .await
                .expect("bind");
            let addr = listener.local_addr().expect("addr");
            let shutdown = tokio_util::sync::CancellationToken::new();
            let server = tokio::spawn(drfsearch_coordinator::serve(
                listener,
                coordinator,
                shutdown.clone(),
            ));

            let url = format!("http://{addr}");
            args(&["h", "--addr", &url]).probe().await.expect("SERVING");
            args(&["h", "--addr", &addr.to_string()])
                .probe()
                .await
                .expect("HOST:PORT works too");
            args(&["h", "--addr", &url, "--service", "drfsearch.v1.WorkService"])
                .probe()
                .await
                .expect("the work service is SERVING");

            let unknown = args(&["h", "--addr", &url, "--service", "nope.Nope"])
                .probe()
                .await
                .expect_err("unknown service")
                .to_string();
            assert!(
                unknown.starts_with(&url) && unknown.contains("NotFound"),
                "{unknown}"
            );

            shutdown.cancel();
            server.await.expect("join").expect("serve");

            // The same port, now closed.
            let closed = args(&["h", "--addr", &url, "--timeout-s", "2"])
                .probe()
                .await
                .expect_err("closed port")
                .to_string();
            assert!(!closed.contains('\n'), "one line: {closed}");
            assert!(
                closed.starts_with(&format!("{url}: unreachable: ")),
                "{closed}"
            );
            assert!(closed.to_lowercase().contains("refused"), "{closed}");
        });
    }
}
