//! The connections a coordinator accepts, over real TCP on loopback with a real SQLite file:
//! at most the configured number at once (one more is closed as it arrives, and a slot freed
//! by a closed connection serves again), and a connection that stays silent (no HTTP/2
//! preface, or nothing after it) is closed after the handshake or idle timeout.

use std::time::Duration;

use drfsearch_coordinator::ServeOptions;
use drfsearch_coordinator::connections::ConnectionLimits;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use super::coordinator_grpc::support::*;

async fn serve(dir: &std::path::Path, connections: ConnectionLimits) -> Server {
    start_server(
        &dir.join("r.db"),
        test_config(),
        None,
        ServeOptions {
            connections,
            ..Default::default()
        },
    )
    .await
}

/// A client on a connection of its own.
async fn client(s: &Server) -> SearchServiceClient<drfsearch_proto::client::Channel> {
    SearchServiceClient::new(connect(s.addr).await)
}

async fn list(c: &mut SearchServiceClient<drfsearch_proto::client::Channel>) -> tonic::Result<()> {
    c.list_batches(pb::ListBatchesRequest::default())
        .await
        .map(|_| ())
}

/// How long until the server closes `conn` (end of file or reset), waiting at most `within`;
/// `None`: still open then.
async fn closed_after(conn: &mut tokio::net::TcpStream, within: Duration) -> Option<Duration> {
    let t = tokio::time::Instant::now();
    let mut buf = [0u8; 4096];
    tokio::time::timeout(within, async {
        loop {
            match conn.read(&mut buf).await {
                Ok(0) | Err(_) => return t.elapsed(),
                // The server's own SETTINGS frame after a preface: keep reading.
                Ok(_) => {}
            }
        }
    })
    .await
    .ok()
}

#[tokio::test]
async fn a_connection_over_the_cap_is_closed_and_a_freed_slot_serves_again() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = serve(
        dir.path(),
        ConnectionLimits {
            max: 2,
            ..Default::default()
        },
    )
    .await;
    let mut first = client(&s).await;
    let mut second = client(&s).await;
    list(&mut first).await.expect("first connection");
    list(&mut second).await.expect("second connection");
    // The third: accepted by the kernel, closed by the server at once.
    let mut third = tokio::net::TcpStream::connect(s.addr)
        .await
        .expect("tcp connect");
    let closed = closed_after(&mut third, Duration::from_secs(5)).await;
    assert!(closed.is_some(), "the connection over the cap stayed open");
    // A gRPC client on a third connection fails; the first two still serve.
    let e = match tonic::transport::Channel::from_shared(format!("http://{}", s.addr))
        .expect("uri")
        .connect_timeout(Duration::from_secs(2))
        .connect()
        .await
    {
        Ok(channel) => SearchServiceClient::new(channel)
            .list_batches(pb::ListBatchesRequest::default())
            .await
            .map(|_| ())
            .expect_err("a call over the cap"),
        Err(e) => tonic::Status::unavailable(e.to_string()),
    };
    // The connection closes under the call: Unavailable, or Cancelled as hyper reports it.
    assert!(
        matches!(e.code(), tonic::Code::Unavailable | tonic::Code::Cancelled),
        "{e:?}"
    );
    list(&mut first).await.expect("first connection, still");
    list(&mut second).await.expect("second connection, still");
    // One closes: its slot serves a new connection (once the server has seen it close).
    drop(second);
    let t = tokio::time::Instant::now();
    loop {
        let mut again = client(&s).await;
        match list(&mut again).await {
            Ok(()) => break,
            Err(e) => assert!(t.elapsed() < Duration::from_secs(5), "no slot freed: {e:?}"),
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    list(&mut first).await.expect("first connection, still");
    s.stop().await;
}

#[tokio::test]
async fn a_connection_that_never_speaks_is_closed_after_the_handshake_timeout() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = serve(
        dir.path(),
        ConnectionLimits {
            handshake: Duration::from_millis(300),
            ..Default::default()
        },
    )
    .await;
    let mut silent = tokio::net::TcpStream::connect(s.addr)
        .await
        .expect("tcp connect");
    let closed = closed_after(&mut silent, Duration::from_secs(5))
        .await
        .expect("a connection without a preface stayed open for 5 s");
    assert!(
        closed >= Duration::from_millis(250),
        "closed after {closed:?}"
    );
    // A client that speaks is served.
    list(&mut client(&s).await).await.expect("a live client");
    s.stop().await;
}

#[tokio::test]
async fn a_connection_silent_after_its_preface_is_closed_after_the_idle_timeout() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = serve(
        dir.path(),
        ConnectionLimits {
            handshake: Duration::from_millis(300),
            idle: Duration::from_millis(1500),
            ..Default::default()
        },
    )
    .await;
    let mut quiet = tokio::net::TcpStream::connect(s.addr)
        .await
        .expect("tcp connect");
    // The HTTP/2 client preface and an empty SETTINGS frame, then nothing.
    quiet
        .write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00")
        .await
        .expect("preface");
    let closed = closed_after(&mut quiet, Duration::from_secs(6))
        .await
        .expect("a silent HTTP/2 connection stayed open for 6 s");
    // Past the handshake timeout (the preface reset it): the idle timeout closed it.
    assert!(
        closed >= Duration::from_millis(1200),
        "closed after {closed:?}"
    );
    list(&mut client(&s).await).await.expect("a live client");
    s.stop().await;
}
