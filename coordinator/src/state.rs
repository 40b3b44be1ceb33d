//! The coordinator's shared state: the store, the configuration, the clock, a change signal for
//! WatchBatch streams and a cache of lease payloads. It holds nothing that is not derived from
//! the database, so a restarted coordinator rebuilds it by opening the same file.

use std::num::NonZeroUsize;
use std::path::Path;
use std::sync::{Arc, Mutex};

use lru::LruCache;
use tokio::sync::watch;

use crate::clock::{SharedClock, SystemClock};
use crate::config::Config;
use crate::datasets::DatasetRoot;
use crate::error::{Error, Result};
use crate::ids::SceneId;
use crate::service::lease::LeaseTemplate;
use crate::service::watch::BatchFeeds;
use crate::store::Store;

/// Lease payloads kept in memory at most: one per scene being worked on, each a few hundred kB
/// (its decoded scenario window), so at most about 100 MB.
const PAYLOAD_CACHE: NonZeroUsize = NonZeroUsize::new(256).expect("256 is not zero");

/// Decoded lease payloads by scene, bounded and least recently used first out.
///
/// A scene's entry goes as soon as the scene completes (no lease will need it again). Past
/// [`PAYLOAD_CACHE`] scenes in flight, the one whose leases were built longest ago is evicted
/// and rebuilt from the database if a lease needs it again, so the scenes being leased now stay
/// cached (emptying the whole cache instead made every scene in flight decode its window again).
#[derive(Debug)]
struct PayloadCache(Mutex<LruCache<SceneId, Arc<LeaseTemplate>>>);

impl PayloadCache {
    fn new(capacity: NonZeroUsize) -> Self {
        Self(Mutex::new(LruCache::new(capacity)))
    }

    /// The scene's payload, now the most recently used.
    fn get(&self, scene: SceneId) -> Option<Arc<LeaseTemplate>> {
        self.0.lock().ok()?.get(&scene).cloned()
    }

    /// Keeps the scene's payload as the most recently used, evicting the least recently used
    /// one when full.
    fn put(&self, scene: SceneId, t: Arc<LeaseTemplate>) {
        if let Ok(mut m) = self.0.lock() {
            m.put(scene, t);
        }
    }

    fn forget(&self, scene: SceneId) {
        if let Ok(mut m) = self.0.lock() {
            m.pop(&scene);
        }
    }
}

/// Everything the services share.
#[derive(Debug)]
pub struct Coordinator {
    pub store: Store,
    pub config: Config,
    /// `config.dataset_roots`, canonicalised at open.
    pub dataset_roots: Arc<Vec<DatasetRoot>>,
    pub clock: SharedClock,
    /// Bumped after every write that changes a batch's progress.
    changes: watch::Sender<u64>,
    /// WatchBatch's feeds, one per watched batch.
    pub(crate) feeds: BatchFeeds,
    payloads: PayloadCache,
}

impl Coordinator {
    /// Opens (creating and migrating) the database at `db` with the system clock.
    pub async fn open(db: &Path, config: Config) -> Result<Arc<Coordinator>> {
        Self::open_with_clock(db, config, Arc::new(SystemClock)).await
    }

    /// As [`Coordinator::open`] with an injected clock (tests).
    pub async fn open_with_clock(
        db: &Path,
        config: Config,
        clock: SharedClock,
    ) -> Result<Arc<Coordinator>> {
        config
            .validate()
            .map_err(|e| Error::FailedPrecondition(e.to_string()))?;
        let dataset_roots = config
            .dataset_roots
            .iter()
            .map(|r| {
                DatasetRoot::new(r).map_err(|e| {
                    Error::FailedPrecondition(format!("dataset root {}: {e}", r.display()))
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let store = Store::open(db).await?;
        Ok(Arc::new(Coordinator {
            store,
            config,
            dataset_roots: Arc::new(dataset_roots),
            clock,
            changes: watch::channel(0).0,
            feeds: BatchFeeds::default(),
            payloads: PayloadCache::new(PAYLOAD_CACHE),
        }))
    }

    pub fn now(&self) -> i64 {
        self.clock.now_ms()
    }

    /// Wakes every WatchBatch feed.
    pub fn notify(&self) {
        self.changes.send_modify(|v| *v = v.wrapping_add(1));
    }

    /// WatchBatch feeds running now: one per batch being watched, however many streams.
    pub fn watch_feeds(&self) -> usize {
        self.feeds.len()
    }

    pub fn subscribe(&self) -> watch::Receiver<u64> {
        self.changes.subscribe()
    }

    pub(crate) fn cached_payload(&self, scene: SceneId) -> Option<Arc<LeaseTemplate>> {
        self.payloads.get(scene)
    }

    /// Drops a scene's lease payload (the scene is complete: no lease will need it again).
    pub(crate) fn forget_payload(&self, scene: SceneId) {
        self.payloads.forget(scene);
    }

    pub(crate) fn cache_payload(&self, scene: SceneId, t: Arc<LeaseTemplate>) {
        self.payloads.put(scene, t);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn template(batch: &str) -> Arc<LeaseTemplate> {
        Arc::new(LeaseTemplate {
            batch_id: batch.to_owned(),
            scenario: Default::default(),
            agents: Vec::new(),
            aggressive: Default::default(),
            cautious: Default::default(),
            weights: Default::default(),
            metrics: Default::default(),
            policy_version: String::new(),
            policy_sha256: String::new(),
        })
    }

    fn cached(c: &PayloadCache, scene: i64) -> Option<String> {
        c.get(SceneId(scene)).map(|t| t.batch_id.clone())
    }

    #[test]
    fn the_least_recently_used_scene_is_evicted_first() {
        let c = PayloadCache::new(NonZeroUsize::new(3).expect("3"));
        for s in 1..=3 {
            c.put(SceneId(s), template(&format!("b{s}")));
        }
        // Scene 1 is leased again: scene 2 is now the least recently used.
        assert_eq!(cached(&c, 1).as_deref(), Some("b1"));
        c.put(SceneId(4), template("b4"));
        assert_eq!(cached(&c, 2), None);
        // The others stay: nothing is emptied wholesale.
        assert_eq!(cached(&c, 1).as_deref(), Some("b1"));
        assert_eq!(cached(&c, 3).as_deref(), Some("b3"));
        assert_eq!(cached(&c, 4).as_deref(), Some("b4"));
        // Now 1 is the oldest use.
        c.put(SceneId(5), template("b5"));
        assert_eq!(cached(&c, 1), None);
        assert_eq!(cached(&c, 5).as_deref(), Some("b5"));
    }

    #[test]
    fn a_completed_scene_is_forgotten_and_frees_its_place() {
        let c = PayloadCache::new(NonZeroUsize::new(2).expect("2"));
        c.put(SceneId(1), template("b1"));
        c.put(SceneId(2), template("b2"));
        c.forget(SceneId(1));
        assert_eq!(cached(&c, 1), None);
        // Its place is free: adding a scene evicts nobody.
        c.put(SceneId(3), template("b3"));
        assert_eq!(cached(&c, 2).as_deref(), Some("b2"));
        assert_eq!(cached(&c, 3).as_deref(), Some("b3"));
        // Forgetting a scene that is not cached is harmless.
        c.forget(SceneId(9));
    }
}
