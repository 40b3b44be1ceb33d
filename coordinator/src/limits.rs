//! Per-client limits on SearchService: how many calls one client may have in flight, and how
//! many it may start per second (a token bucket), so that one client's flood of requests,
//! each bounded on its own, cannot take every core and writer turn from the others.
//!
//! A client is its bearer token (its SHA-256; all clients without one, such as everyone on
//! an unauthenticated loopback server, share one key). A call over either limit is answered
//! `ResourceExhausted` at once, before it is decoded. WorkService is not limited here: workers
//! are bounded by their leases, and every worker token is shared by a fleet.
//!
//! And all clients together: decoding and validating a submission takes a core for as long
//! as its size says, so at most [`ClientLimits::submissions`] `SubmitBatch` calls are decoded
//! and validated at once (by default half the cores); the others wait their turn, in order,
//! with their bodies left unread. However many clients submit, the other cores stay free for
//! the workers' polls and reports.

use std::num::NonZeroUsize;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Instant;

use lru::LruCache;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::codegen::http;
use tower::{Layer, Service};

use crate::ids::ClientKey;

/// How much one client may ask of SearchService.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClientLimits {
    /// Calls of one client in flight at once (a stream counts until its first response).
    pub concurrent: u32,
    /// Calls one client may start per second, on average.
    pub per_second: f64,
    /// Calls one client may start at once after being idle (the bucket's size).
    pub burst: f64,
    /// `SubmitBatch` calls of all clients decoded and validated at once; later ones wait.
    pub submissions: u32,
}

impl Default for ClientLimits {
    fn default() -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        Self {
            concurrent: 32,
            per_second: 500.0,
            burst: 1000.0,
            submissions: (cores / 2).max(1) as u32,
        }
    }
}

/// The one method whose requests [`ClientLimits::submissions`] bounds.
const SUBMIT_BATCH: &str = "/drfsearch.v1.SearchService/SubmitBatch";

/// Clients remembered at most (least recently seen forgotten first).
const CLIENTS: NonZeroUsize = NonZeroUsize::new(10_000).expect("not zero");

#[derive(Debug)]
struct Client {
    slots: Arc<Semaphore>,
    tokens: f64,
    refilled: Instant,
}

/// The state the layer's services share.
#[derive(Debug)]
struct Limiter {
    limits: ClientLimits,
    clients: Mutex<LruCache<[u8; 16], Client>>,
    /// Turns of all clients' submissions (fair: waiters are served in order).
    submissions: Arc<Semaphore>,
}

impl Limiter {
    /// A slot for one call of `key`, or why not.
    fn admit(&self, key: [u8; 16]) -> Result<OwnedSemaphorePermit, &'static str> {
        let mut clients = self.clients.lock().unwrap_or_else(|e| e.into_inner());
        let now = Instant::now();
        let l = self.limits;
        let c = clients.get_or_insert_mut(key, || Client {
            slots: Arc::new(Semaphore::new(l.concurrent as usize)),
            tokens: l.burst,
            refilled: now,
        });
        let elapsed = now.duration_since(c.refilled).as_secs_f64();
        c.tokens = (c.tokens + elapsed * l.per_second).min(l.burst);
        c.refilled = now;
        if c.tokens < 1.0 {
            return Err("too many calls per second from this client: slow down and retry");
        }
        let permit =
            c.slots.clone().try_acquire_owned().map_err(
                |_| "too many calls in flight from this client: wait for some to finish",
            )?;
        c.tokens -= 1.0;
        Ok(permit)
    }
}

/// The layer in front of the server's services (it limits SearchService calls only).
#[derive(Debug, Clone)]
pub struct ClientLimitLayer(Arc<Limiter>);

impl ClientLimitLayer {
    pub fn new(limits: ClientLimits) -> Self {
        Self(Arc::new(Limiter {
            limits,
            clients: Mutex::new(LruCache::new(CLIENTS)),
            submissions: Arc::new(Semaphore::new(limits.submissions.max(1) as usize)),
        }))
    }
}

impl<S> Layer<S> for ClientLimitLayer {
    type Service = ClientLimit<S>;

    fn layer(&self, inner: S) -> ClientLimit<S> {
        ClientLimit {
            inner,
            limiter: self.0.clone(),
        }
    }
}

/// A service behind [`ClientLimitLayer`].
#[derive(Debug, Clone)]
pub struct ClientLimit<S> {
    inner: S,
    limiter: Arc<Limiter>,
}

/// The key of a call's client: its bearer header's digest (or the shared key of calls without).
fn key<B>(req: &http::Request<B>) -> [u8; 16] {
    let header = req
        .headers()
        .get(http::header::AUTHORIZATION)
        .map(|v| v.as_bytes())
        .unwrap_or_default();
    ClientKey::of_authorization(header).0
}

type BoxFuture<T> = Pin<Box<dyn std::future::Future<Output = T> + Send>>;

impl<S, B, R> Service<http::Request<B>> for ClientLimit<S>
where
    S: Service<http::Request<B>, Response = http::Response<R>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    R: Default + Send + 'static,
{
    type Response = http::Response<R>;
    type Error = S::Error;
    type Future = BoxFuture<Result<http::Response<R>, S::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        if !req.uri().path().starts_with("/drfsearch.v1.SearchService/") {
            return Box::pin(self.inner.call(req));
        }
        match self.limiter.admit(key(&req)) {
            Ok(permit) => {
                let submissions =
                    (req.uri().path() == SUBMIT_BATCH).then(|| self.limiter.submissions.clone());
                // The call's future decodes its request only when first polled: after its turn.
                let call = self.inner.call(req);
                Box::pin(async move {
                    let turn = match submissions {
                        Some(s) => Some(s.acquire_owned().await.ok()),
                        None => None,
                    };
                    let r = call.await;
                    drop((turn, permit));
                    r
                })
            }
            Err(why) => {
                metrics::counter!("drfsearch_client_calls_limited_total").increment(1);
                let response = tonic::Status::resource_exhausted(why).into_http();
                Box::pin(async move { Ok(response) })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_client_over_its_limits_is_refused_and_others_are_not() {
        let l = Limiter {
            limits: ClientLimits {
                concurrent: 2,
                per_second: 0.0,
                burst: 3.0,
                submissions: 1,
            },
            clients: Mutex::new(LruCache::new(CLIENTS)),
            submissions: Arc::new(Semaphore::new(1)),
        };
        let a = l.admit([1; 16]).expect("1st");
        let b = l.admit([1; 16]).expect("2nd");
        assert!(l.admit([1; 16]).is_err(), "a third call in flight");
        assert!(l.admit([2; 16]).is_ok(), "another client");
        drop((a, b));
        let _c = l.admit([1; 16]).expect("3rd after the first two ended");
        assert!(l.admit([1; 16]).is_err(), "the bucket is empty (no refill)");
    }
}

#[cfg(test)]
mod submission_tests {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::time::Duration;

    use super::*;

    /// Counts the calls it is running at once (the most ever seen too) and takes 20 ms each.
    #[derive(Clone, Default)]
    struct Slow {
        running: Arc<AtomicUsize>,
        most: Arc<AtomicUsize>,
    }

    impl Service<http::Request<()>> for Slow {
        type Response = http::Response<()>;
        type Error = std::convert::Infallible;
        type Future = BoxFuture<Result<http::Response<()>, Self::Error>>;

        fn poll_ready(&mut self, _: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
            Poll::Ready(Ok(()))
        }

        fn call(&mut self, _: http::Request<()>) -> Self::Future {
            let (running, most) = (self.running.clone(), self.most.clone());
            Box::pin(async move {
                let now = running.fetch_add(1, Ordering::SeqCst) + 1;
                most.fetch_max(now, Ordering::SeqCst);
                tokio::time::sleep(Duration::from_millis(20)).await;
                running.fetch_sub(1, Ordering::SeqCst);
                Ok(http::Response::new(()))
            })
        }
    }

    fn call(s: &mut ClientLimit<Slow>, method: &str, token: &str) -> BoxFuture<()> {
        let req = http::Request::builder()
            .uri(format!("/drfsearch.v1.SearchService/{method}"))
            .header(http::header::AUTHORIZATION, token)
            .body(())
            .expect("request");
        let f = s.call(req);
        Box::pin(async move {
            f.await.expect("infallible");
        })
    }

    /// Submissions of several clients run one at a time (they wait, none is refused), while
    /// other calls do not wait for them.
    #[tokio::test]
    async fn submissions_of_all_clients_take_turns_and_other_calls_pass() {
        let slow = Slow::default();
        let mut s = ClientLimitLayer::new(ClientLimits {
            submissions: 1,
            ..ClientLimits::default()
        })
        .layer(slow.clone());
        let started = Instant::now();
        let submissions: Vec<_> = (0..4)
            .map(|i| call(&mut s, "SubmitBatch", &format!("Bearer client-{i}")))
            .collect();
        let reads: Vec<_> = (0..4)
            .map(|i| call(&mut s, "GetBatch", &format!("Bearer client-{i}")))
            .collect();
        futures::future::join_all(reads.into_iter().chain(submissions)).await;
        // Four submissions in turn: 80 ms at least; the reads ran beside them.
        assert!(started.elapsed() >= Duration::from_millis(80));
        assert_eq!(
            slow.most.load(Ordering::SeqCst),
            5,
            "one submission and four reads"
        );
    }
}
