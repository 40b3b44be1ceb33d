//! `serve`: the coordinator's gRPC server on a caller-owned listener, with health, reflection
//! (v1 and v1alpha), the reaper and the WAL checkpointer, until the caller's token is cancelled (mini-redis style).

use std::sync::Arc;

use drfsearch_proto::FILE_DESCRIPTOR_SET;
use drfsearch_proto::v1::search_service_server::SearchServiceServer;
use drfsearch_proto::v1::work_service_server::WorkServiceServer;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tonic::transport::server::TcpIncoming;
use tracing::info;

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
}

/// The accepted connections of `listener` with `TCP_NODELAY`. Without it Nagle's algorithm
/// holds a response's trailing HTTP/2 frames until the client's delayed ACK, about 40 ms
/// later: every small RPC (PollWork) took 40 ms on loopback.
fn incoming(listener: TcpListener) -> TcpIncoming {
    TcpIncoming::from(listener).with_nodelay(Some(true))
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
    let addr = listener.local_addr().ok();
    let tracker = TaskTracker::new();
    tracker.spawn(reaper::run(coordinator.clone(), shutdown.child_token()));
    tracker.spawn(checkpointer::run(
        coordinator.clone(),
        shutdown.child_token(),
    ));

    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<SearchServiceServer<SearchApi>>().await;
    health.set_serving::<WorkServiceServer<WorkApi>>().await;
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;

    let max = coordinator.config.max_message_bytes;
    let search = SearchServiceServer::new(SearchApi::new(coordinator.clone(), shutdown.clone()))
        .max_decoding_message_size(max)
        .max_encoding_message_size(max);
    let work = WorkServiceServer::new(WorkApi::new(coordinator.clone()))
        .max_decoding_message_size(max)
        .max_encoding_message_size(max);
    info!(addr = ?addr, "coordinator serving");
    let result = tonic::transport::Server::builder()
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(search)
        .add_service(work)
        .serve_with_incoming_shutdown(incoming(listener), shutdown.cancelled())
        .await;
    shutdown.cancel();
    tracker.close();
    tracker.wait().await;
    info!("coordinator stopped");
    result.map_err(ServeError::from)
}
