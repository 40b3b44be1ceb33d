//! A search worker's whole life follows the one shutdown token it was started with (what
//! SIGTERM cancels in `drfsearch worker`), including the loop that registers it again after the
//! coordinator forgot it. Real coordinators on loopback and the real worker; between them a
//! TCP relay that can only cut connections, as a network or a dying coordinator would.
//!
//! The path under test: the worker registered with coordinator A and polls. A disappears and a
//! coordinator B with an empty database answers at the same address: B does not know the
//! worker, so its poll gets `NotFound` and the worker registers again. Right after that answer
//! B becomes unreachable too, so the new registration is retried with backoff. Cancelling the
//! token then must end the worker at once; a registration retried under a token of its own
//! would keep the worker alive as long as the coordinator stays away.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use drfsearch_worker::service::WorkerConfig;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

use super::distributed::{RunningCoordinator, config, loopback};

/// Where the relay sends new connections.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Route {
    /// Relay to this coordinator.
    To(SocketAddr),
    /// Relay to this coordinator until it has answered one RPC, then cut that connection and
    /// refuse every later one.
    OneAnswerFrom(SocketAddr),
    /// Accept and close at once (the client sees the connection fail).
    Refuse,
}

/// A loopback TCP relay in front of the coordinators. It reads the HTTP/2 frame headers of the
/// server-to-client direction only to count answered RPCs (a gRPC response always ends with a
/// HEADERS frame carrying END_STREAM); the bytes pass unchanged.
struct Relay {
    addr: SocketAddr,
    route: watch::Sender<Route>,
    /// RPCs answered through the relay.
    answered: Arc<AtomicUsize>,
    /// Connections accepted while refusing.
    refused: Arc<AtomicUsize>,
    stop: CancellationToken,
}

impl Relay {
    async fn start(to: SocketAddr) -> Self {
        let listener = TcpListener::bind(loopback()).await.expect("bind relay");
        let addr = listener.local_addr().expect("relay addr");
        let (route, mut routes) = watch::channel(Route::To(to));
        let answered = Arc::new(AtomicUsize::new(0));
        let refused = Arc::new(AtomicUsize::new(0));
        let stop = CancellationToken::new();
        let relay = Self {
            addr,
            route,
            answered: answered.clone(),
            refused: refused.clone(),
            stop: stop.clone(),
        };
        let route = relay.route.clone();
        tokio::spawn(async move {
            loop {
                let (client, _) = tokio::select! {
                    _ = stop.cancelled() => return,
                    a = listener.accept() => match a { Ok(a) => a, Err(_) => continue },
                };
                // Marked seen, so the connection's copy wakes only on a later change.
                let current = *routes.borrow_and_update();
                let target = match current {
                    Route::To(t) | Route::OneAnswerFrom(t) => t,
                    Route::Refuse => {
                        refused.fetch_add(1, Ordering::SeqCst);
                        drop(client);
                        continue;
                    }
                };
                let (routes, answered, route) = (routes.clone(), answered.clone(), route.clone());
                tokio::spawn(async move {
                    let Ok(server) = TcpStream::connect(target).await else {
                        return;
                    };
                    pipe(client, server, current, routes, answered, route).await;
                });
            }
        });
        relay
    }

    /// Sends new connections along `route` and cuts the open ones.
    fn reroute(&self, route: Route) {
        self.route.send_replace(route);
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.cancel();
    }
}

/// Relays one connection until either side closes or the route changes.
async fn pipe(
    client: TcpStream,
    server: TcpStream,
    route: Route,
    mut routes: watch::Receiver<Route>,
    answered: Arc<AtomicUsize>,
    control: watch::Sender<Route>,
) {
    let (mut client_rx, mut client_tx) = client.into_split();
    let (mut server_rx, mut server_tx) = server.into_split();
    let cut = {
        let up = async {
            let _ = tokio::io::copy(&mut client_rx, &mut server_tx).await;
        };
        let down = async {
            let mut frames = FrameCounter::default();
            let mut buf = vec![0u8; 16 * 1024];
            loop {
                let n = match server_rx.read(&mut buf).await {
                    Ok(0) | Err(_) => return false,
                    Ok(n) => n,
                };
                let ends = frames.feed(&buf[..n]);
                if client_tx.write_all(&buf[..n]).await.is_err() {
                    return false;
                }
                if ends > 0 {
                    answered.fetch_add(ends, Ordering::SeqCst);
                    if matches!(route, Route::OneAnswerFrom(_)) {
                        control.send_replace(Route::Refuse);
                        return true;
                    }
                }
            }
        };
        tokio::select! {
            _ = up => false,
            cut = down => cut,
            _ = routes.changed() => false,
        }
    };
    if cut {
        // Close like a server going away: FIN after the answer, then read what the client still
        // sends until it closes too (dropping unread input would reset the connection, and a
        // reset can destroy the answer before the client reads it).
        drop(server_tx);
        let _ = client_tx.shutdown().await;
        let mut sink = vec![0u8; 16 * 1024];
        let drain = async { while matches!(client_rx.read(&mut sink).await, Ok(n) if n > 0) {} };
        let _ = tokio::time::timeout(Duration::from_secs(5), drain).await;
    }
}

/// Counts HEADERS frames with END_STREAM on nonzero streams in an HTTP/2 byte stream sent by a
/// server (which, unlike a client, sends no connection preface before its first frame).
#[derive(Default)]
struct FrameCounter {
    /// Bytes of the current frame header read so far.
    header: Vec<u8>,
    /// Payload bytes of the current frame still to skip.
    payload: usize,
}

impl FrameCounter {
    fn feed(&mut self, mut bytes: &[u8]) -> usize {
        let mut ends = 0;
        while !bytes.is_empty() {
            if self.payload > 0 {
                let n = self.payload.min(bytes.len());
                self.payload -= n;
                bytes = &bytes[n..];
                continue;
            }
            let n = (9 - self.header.len()).min(bytes.len());
            self.header.extend_from_slice(&bytes[..n]);
            bytes = &bytes[n..];
            if self.header.len() == 9 {
                let h = std::mem::take(&mut self.header);
                self.payload = usize::from(h[0]) << 16 | usize::from(h[1]) << 8 | usize::from(h[2]);
                let (kind, flags) = (h[3], h[4]);
                let stream = u32::from_be_bytes([h[5], h[6], h[7], h[8]]) & 0x7fff_ffff;
                // HEADERS (type 1) with END_STREAM (flag 1).
                if kind == 1 && flags & 1 == 1 && stream != 0 {
                    ends += 1;
                }
            }
        }
        ends
    }
}

async fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(t0.elapsed() < limit, "waited {limit:?} for {what}");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelling_stops_a_worker_that_is_registering_again() {
    let dir = tempfile::tempdir().expect("tempdir");
    let a = RunningCoordinator::start(&dir.path().join("a.db"), config(4), loopback()).await;
    let b = RunningCoordinator::start(&dir.path().join("b.db"), config(4), loopback()).await;
    let relay = Relay::start(a.addr).await;

    let cfg = WorkerConfig {
        coordinator: format!("http://{}", relay.addr),
        name: "w-shutdown".into(),
        poll_interval: Duration::from_millis(50),
        max_poll_wait: Duration::from_millis(50),
        policy_cache_dir: dir.path().join("cache"),
        rpc_timeout: Duration::from_secs(2),
        ..WorkerConfig::default()
    };
    let token = CancellationToken::new();
    let worker = tokio::spawn(drfsearch_worker::service::run(cfg, token.clone()));

    // Registered with A and polling: the registration and at least two polls answered.
    wait_for("registration and polls", Duration::from_secs(10), || {
        relay.answered.load(Ordering::SeqCst) >= 3
    })
    .await;
    let before = relay.answered.load(Ordering::SeqCst);

    // A goes; B, which never saw this worker, answers one poll (NotFound), then goes too.
    relay.reroute(Route::OneAnswerFrom(b.addr));
    wait_for("B's answer", Duration::from_secs(10), || {
        relay.answered.load(Ordering::SeqCst) > before
    })
    .await;
    // The worker registers again and keeps retrying: refused connections count its tries.
    wait_for("registration retries", Duration::from_secs(10), || {
        relay.refused.load(Ordering::SeqCst) >= 3
    })
    .await;
    assert!(!worker.is_finished(), "the worker gave up by itself");

    let cancelled = Instant::now();
    token.cancel();
    let ended = tokio::time::timeout(Duration::from_secs(3), worker).await;
    let took = cancelled.elapsed();
    let result = ended.unwrap_or_else(|_| {
        panic!("the worker still runs {took:?} after its shutdown token was cancelled")
    });
    result.expect("worker task").expect("worker run");
    assert!(took < Duration::from_secs(1), "stopping took {took:?}");

    drop(relay);
    a.stop().await;
    b.stop().await;
}
