//! Per-client limits on SearchService: how many calls one client may have in flight, and how
//! many it may start per second (a token bucket), so that one client's flood of requests,
//! each bounded on its own, cannot take every core and writer turn from the others.
//!
//! A client is its bearer token (its SHA-256; all clients without one, such as everyone on
//! an unauthenticated loopback server, share one key). A call over either limit is answered
//! `ResourceExhausted` at once, before it is decoded. WorkService is not limited here: workers
//! are bounded by their leases, and every worker token is shared by a fleet.

use std::num::NonZeroUsize;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Instant;

use lru::LruCache;
use sha2::{Digest, Sha256};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::codegen::http;
use tower::{Layer, Service};

/// How much one client may ask of SearchService.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClientLimits {
    /// Calls of one client in flight at once (a stream counts until its first response).
    pub concurrent: u32,
    /// Calls one client may start per second, on average.
    pub per_second: f64,
    /// Calls one client may start at once after being idle (the bucket's size).
    pub burst: f64,
}

impl Default for ClientLimits {
    fn default() -> Self {
        Self {
            concurrent: 32,
            per_second: 500.0,
            burst: 1000.0,
        }
    }
}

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
    let d = Sha256::digest(header);
    let mut k = [0u8; 16];
    k.copy_from_slice(&d[..16]);
    k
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
                let call = self.inner.call(req);
                Box::pin(async move {
                    let r = call.await;
                    drop(permit);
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
            },
            clients: Mutex::new(LruCache::new(CLIENTS)),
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
