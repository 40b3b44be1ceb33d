//! Worker identity bound to its registration, not to a bearer value.
//!
//! A worker token says only that its holder may call WorkService; every worker holds one. The
//! worker id, though, names whose leases a report completes or fails, and ids travel in logs
//! and dashboards. So RegisterWorker returns a random secret beside the id ([`new_secret`]) and
//! keeps only its SHA-256; every later call naming the id must carry the secret
//! ([`WorkerKeys::verify`]), compared in constant time. Another worker's id with one's own
//! token then gets `Unauthenticated`, and nothing of the other worker's changes.
//!
//! Verified digests are kept in memory (bounded, least recently used first out) so a poll costs
//! no extra read; they are only a cache of the database's column.

use std::num::NonZeroUsize;
use std::sync::Mutex;

use lru::LruCache;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use crate::error::{Error, Result};
use crate::ids::WorkerId;
use crate::store::Store;

/// Worker digests kept in memory at most (a worker is 32 bytes and its id).
const CACHED_WORKERS: NonZeroUsize = NonZeroUsize::new(16_384).expect("not zero");

/// A new registration secret (64 hex digits from 256 random bits) and its SHA-256 (hex).
pub fn new_secret() -> (String, String) {
    let secret = format!(
        "{}{}",
        uuid::Uuid::new_v4().simple(),
        uuid::Uuid::new_v4().simple()
    );
    let digest = hex::encode(Sha256::digest(secret.as_bytes()));
    (secret, digest)
}

/// The registration digests of recently verified workers.
#[derive(Debug)]
pub struct WorkerKeys(Mutex<LruCache<WorkerId, [u8; 32]>>);

impl Default for WorkerKeys {
    fn default() -> Self {
        Self(Mutex::new(LruCache::new(CACHED_WORKERS)))
    }
}

impl WorkerKeys {
    fn cached(&self, id: &WorkerId) -> Option<[u8; 32]> {
        self.0.lock().ok()?.get(id).copied()
    }

    /// The worker `raw_id` names, if `secret` is its registration's secret: `InvalidArgument`
    /// for a malformed id, `NotFound` for an unknown worker or one registered before secrets
    /// existed (it registers again), `Unauthenticated` for a wrong secret.
    pub async fn verify(&self, store: &Store, raw_id: &str, secret: &str) -> Result<WorkerId> {
        let id = WorkerId::parse(raw_id).map_err(|e| Error::invalid("worker_id", e.to_string()))?;
        let expected = match self.cached(&id) {
            Some(d) => d,
            None => {
                let stored =
                    store
                        .worker_secret_sha256(&id)
                        .await?
                        .ok_or_else(|| Error::NotFound {
                            kind: "worker registration with a secret (register again)",
                            id: id.0.clone(),
                        })?;
                let mut d = [0u8; 32];
                hex::decode_to_slice(&stored, &mut d).map_err(|e| {
                    crate::store::corrupt("workers", "secret_sha256", &id, e.to_string())
                })?;
                if let Ok(mut m) = self.0.lock() {
                    m.put(id.clone(), d);
                }
                d
            }
        };
        let presented: [u8; 32] = Sha256::digest(secret.as_bytes()).into();
        if bool::from(presented.ct_eq(&expected)) {
            Ok(id)
        } else {
            metrics::counter!("drfsearch_auth_rejected_total",
                "service" => "WorkService", "code" => "WorkerSecret")
            .increment(1);
            tracing::warn!(worker = %id, "a call named a worker without its registration's secret");
            Err(Error::Unauthenticated(
                "worker_secret does not match this worker's registration".into(),
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn secrets_are_random_and_only_their_digest_is_kept() {
        let (a, da) = new_secret();
        let (b, _) = new_secret();
        assert_ne!(a, b);
        assert_eq!(a.len(), 64);
        assert_eq!(da, hex::encode(Sha256::digest(a.as_bytes())));
        assert!(!da.contains(&a));
    }
}
