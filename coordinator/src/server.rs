//! `serve`: the coordinator's gRPC server on a caller-owned listener, with health, reflection
//! (v1 and v1alpha), the reaper and the WAL checkpointer, until the caller's token is cancelled (mini-redis style).
//!
//! [`serve_with`] adds what a server reachable by others needs ([`ServeOptions`]): bearer tokens
//! checked in front of both services, TLS (and mutual TLS for workers), reflection on or off
//! ([`crate::auth`]). Health stays open: probes carry no token.

use std::sync::Arc;

use drfsearch_proto::FILE_DESCRIPTOR_SET;
use drfsearch_proto::v1::search_service_server::SearchServiceServer;
use drfsearch_proto::v1::work_service_server::WorkServiceServer;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tonic::service::interceptor::InterceptedService;
use tracing::{info, warn};

use crate::auth::{Guard, ServerTls, Service, Tokens};
use crate::connections::{ConnectionLimits, incoming};
use crate::limits::{ClientLimitLayer, ClientLimits};
use crate::service::search::SearchApi;
use crate::service::work::WorkApi;
use crate::state::Coordinator;
use crate::{checkpointer, reaper};

/// Why the server stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("building the reflection service")]
    Reflection(#[from] tonic_reflection::server::Error),
    #[error("gRPC transport")]
    Transport(#[from] tonic::transport::Error),
    #[error("binding the health listener")]
    HealthListen(#[source] std::io::Error),
    /// Serving beyond loopback with no token configured, without `insecure`.
    #[error(
        "refusing to serve on {addr} without authentication: it is reachable beyond loopback and \
         no client, worker or admin token is configured (configure tokens, listen on 127.0.0.1, \
         or pass --insecure to serve anyone who reaches the port)"
    )]
    Insecure { addr: std::net::SocketAddr },
}

/// How the server faces its network: who may call it, over what, and what it shows.
/// `Default` is `up`'s and the tests': no tokens (open), plaintext, reflection on.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Bearer tokens by role; empty: authentication off.
    pub tokens: Tokens,
    /// TLS; with a client CA, WorkService needs a client certificate.
    pub tls: Option<ServerTls>,
    /// Serve gRPC reflection (v1 and v1alpha), so grpcurl and other tools can list and call
    /// the services; it reveals the schema only, never data.
    pub reflection: bool,
    /// Serve beyond loopback with no token configured (anyone who reaches the port may call
    /// every service). Off: such a server refuses to start ([`ServeError::Insecure`]).
    pub insecure: bool,
    /// How many connections at once and how long each may stay silent.
    pub connections: ConnectionLimits,
    /// How much one client may ask of SearchService ([`crate::limits`]).
    pub client_limits: ClientLimits,
    /// Also serve the health service alone, in plaintext, here: probes that speak no TLS
    /// (Kubernetes' gRPC probes) check a TLS-only coordinator there. It shows serving status
    /// only.
    pub health_listen: Option<std::net::SocketAddr>,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            tokens: Tokens::default(),
            tls: None,
            reflection: true,
            insecure: false,
            connections: ConnectionLimits::default(),
            health_listen: None,
            client_limits: ClientLimits::default(),
        }
    }
}

/// What reflection describes, identically in v1 and v1alpha (grpcurl 1.8 and Python's
/// reflection client speak only v1alpha; newer tools v1): our services, the health service, the
/// `google.rpc` error details our errors carry (so grpcurl decodes `BadRequest` field
/// violations), and both reflection services, so either version lists both.
fn reflection() -> tonic_reflection::server::Builder<'static> {
    tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_types::pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET)
}

/// Serves SearchService, WorkService, grpc.health.v1 and reflection on `listener` until
/// `shutdown` is cancelled, running the reaper and the checkpointer alongside; returns once in-flight requests and
/// background tasks have stopped.
pub async fn serve(
    listener: TcpListener,
    coordinator: Arc<Coordinator>,
    shutdown: CancellationToken,
) -> Result<(), ServeError> {
    serve_with(listener, coordinator, ServeOptions::default(), shutdown).await
}

/// As [`serve`], with tokens, TLS and reflection as `options` say.
pub async fn serve_with(
    listener: TcpListener,
    coordinator: Arc<Coordinator>,
    options: ServeOptions,
    shutdown: CancellationToken,
) -> Result<(), ServeError> {
    let addr = listener.local_addr().ok();
    // Keep-alive pings every 30 s, answered within 20 s or the connection closes: a client
    // that stops answering (a paused VM, a dead peer) does not keep its streams open for ever.
    let mut server = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(std::time::Duration::from_secs(30)))
        .http2_keepalive_timeout(Some(std::time::Duration::from_secs(20)))
        .max_concurrent_streams(256)
        .layer(ClientLimitLayer::new(options.client_limits));
    if let Some(tls) = &options.tls {
        server = server.tls_config(tls.config())?;
    }
    let mutual_tls = options
        .tls
        .as_ref()
        .is_some_and(|t| t.client_ca_pem.is_some());
    let loopback = addr.is_some_and(|a| a.ip().is_loopback());
    if !loopback {
        if options.tokens.is_empty() {
            match (options.insecure, addr) {
                (false, Some(addr)) => return Err(ServeError::Insecure { addr }),
                _ => {
                    warn!(addr = ?addr, "--insecure: no tokens configured, anyone who reaches this port may call every service")
                }
            }
        } else if options.tls.is_none() {
            warn!(addr = ?addr, "tokens travel in plaintext beyond loopback: anyone on the network path can read and replay them (configure --tls-cert and --tls-key)");
        }
    }
    let tracker = TaskTracker::new();
    tracker.spawn(reaper::run(coordinator.clone(), shutdown.child_token()));
    tracker.spawn(checkpointer::run(
        coordinator.clone(),
        shutdown.child_token(),
    ));

    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<SearchServiceServer<SearchApi>>().await;
    health.set_serving::<WorkServiceServer<WorkApi>>().await;
    if let Some(at) = options.health_listen {
        let listener = TcpListener::bind(at)
            .await
            .map_err(ServeError::HealthListen)?;
        let health_only = health_service.clone();
        let stop = shutdown.child_token();
        tracker.spawn(async move {
            let served = tonic::transport::Server::builder()
                .add_service(health_only)
                .serve_with_incoming_shutdown(
                    incoming(listener, ConnectionLimits::default()),
                    stop.cancelled(),
                )
                .await;
            if let Err(e) = served {
                warn!(cause = %e, "the plaintext health listener stopped");
            }
        });
    }
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;

    let (reflection_v1, reflection_v1alpha) = if options.reflection {
        (Some(reflection_v1), Some(reflection_v1alpha))
    } else {
        (None, None)
    };

    let max = coordinator.config.max_message_bytes;
    let search = SearchServiceServer::new(SearchApi::new(coordinator.clone(), shutdown.clone()))
        .max_decoding_message_size(max)
        .max_encoding_message_size(max);
    let work = WorkServiceServer::new(WorkApi::new(coordinator.clone(), shutdown.clone()))
        .max_decoding_message_size(max)
        .max_encoding_message_size(max);
    let search =
        InterceptedService::new(search, Guard::new(Service::Search, &options.tokens, false));
    let work =
        InterceptedService::new(work, Guard::new(Service::Work, &options.tokens, mutual_tls));
    info!(addr = ?addr, tls = options.tls.is_some(), mutual_tls, tokens = ?options.tokens,
          reflection = options.reflection, "coordinator serving");
    let serving = server
        .add_service(health_service)
        .add_optional_service(reflection_v1)
        .add_optional_service(reflection_v1alpha)
        .add_service(search)
        .add_service(work)
        .serve_with_incoming_shutdown(
            incoming(listener, options.connections),
            shutdown.cancelled(),
        );
    let grace = coordinator.config.shutdown_grace;
    let result = tokio::select! {
        r = serving => r,
        _ = async {
            shutdown.cancelled().await;
            tokio::time::sleep(grace).await;
        } => {
            warn!(grace_s = grace.as_secs_f64(),
                  "connections still open after the shutdown grace period (a client that does not answer); closing them");
            Ok(())
        }
    };
    shutdown.cancel();
    tracker.close();
    tracker.wait().await;
    info!("coordinator stopped");
    result.map_err(ServeError::from)
}
