//! The coordinator's shared state: the store, the configuration, the clock, a change signal for
//! WatchBatch streams and a cache of lease payloads. It holds nothing that is not derived from
//! the database, so a restarted coordinator rebuilds it by opening the same file.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use tokio::sync::watch;

use crate::clock::{SharedClock, SystemClock};
use crate::config::Config;
use crate::error::{Error, Result};
use crate::ids::SceneId;
use crate::service::lease::LeaseTemplate;
use crate::store::Store;

/// Lease payloads kept in memory at most: one per scene being worked on, each a few hundred kB
/// (its decoded scenario window). A scene's entry goes when the scene completes; past this
/// many the cache is emptied and rebuilt from the database as leases need it.
const PAYLOAD_CACHE: usize = 256;

/// Everything the services share.
#[derive(Debug)]
pub struct Coordinator {
    pub store: Store,
    pub config: Config,
    pub clock: SharedClock,
    /// Bumped after every write that changes a batch's progress.
    changes: watch::Sender<u64>,
    payloads: Mutex<HashMap<SceneId, Arc<LeaseTemplate>>>,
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
        let store = Store::open(db).await?;
        Ok(Arc::new(Coordinator {
            store,
            config,
            clock,
            changes: watch::channel(0).0,
            payloads: Mutex::new(HashMap::new()),
        }))
    }

    pub fn now(&self) -> i64 {
        self.clock.now_ms()
    }

    /// Wakes every WatchBatch stream.
    pub fn notify(&self) {
        self.changes.send_modify(|v| *v = v.wrapping_add(1));
    }

    pub fn subscribe(&self) -> watch::Receiver<u64> {
        self.changes.subscribe()
    }

    pub(crate) fn cached_payload(&self, scene: SceneId) -> Option<Arc<LeaseTemplate>> {
        self.payloads.lock().ok()?.get(&scene).cloned()
    }

    /// Drops a scene's lease payload (the scene is complete: no lease will need it again).
    pub(crate) fn forget_payload(&self, scene: SceneId) {
        if let Ok(mut m) = self.payloads.lock() {
            m.remove(&scene);
        }
    }

    pub(crate) fn cache_payload(&self, scene: SceneId, t: Arc<LeaseTemplate>) {
        if let Ok(mut m) = self.payloads.lock() {
            if m.len() >= PAYLOAD_CACHE {
                m.clear();
            }
            m.insert(scene, t);
        }
    }
}
