//! The coordinator's shared state: the store, the configuration, the clock, a change signal for
//! WatchBatch streams, a "work arrived" signal for the polls waiting for work and a cache of
//! lease payloads. It holds nothing that is not derived from the database, so a restarted
//! coordinator rebuilds it by opening the same file.
//!
//! A PollWork that finds nothing to lease may wait for work (`Coordinator::wait_permit`): an
//! idle worker then hears of a batch the moment it is submitted instead of after its next idle
//! interval. The work signal is its own, apart from the change signal that every lease and
//! result bumps, so a waiting poll wakes only when a lease may be granted now, and the polls
//! that wait are bounded: one per worker, [`MAX_WAITING_POLLS`] in all.

use std::collections::{HashMap, HashSet};
use std::future::Future;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Weak};

use lru::LruCache;
use tokio::sync::{OnceCell, watch};

use crate::clock::{SharedClock, SystemClock};
use crate::config::Config;
use crate::datasets::DatasetRoot;
use crate::error::{Error, Result};
use crate::identity::WorkerKeys;
use crate::ids::{PolicyVersion, SceneId, WorkerId};
use crate::service::lease::LeaseTemplate;
use crate::service::watch::BatchFeeds;
use crate::store::Store;
use crate::store::policies::PolicyRow;
use crate::windows::WindowSource;

/// Most PollWork calls waiting for work at once, over all workers: each holds a task and a
/// signal receiver, and every arrival of work wakes them all to try the queue. Polls beyond it
/// are answered at once, as polls that ask for no wait are.
pub const MAX_WAITING_POLLS: usize = 4096;

/// Most bytes of decoded lease payloads kept in memory (their windows' encoded size, about
/// their size in memory): one per scene being worked on, each a few hundred kB for a 40-step
/// window of the sample, so about a thousand such scenes, whatever the scenes' sizes.
const PAYLOAD_CACHE_BYTES: usize = 256 << 20;

/// Decoded lease payloads by scene, bounded by bytes and least recently used first out.
///
/// A scene's entry goes as soon as the scene completes (no lease will need it again). Past
/// [`PAYLOAD_CACHE_BYTES`], the scenes whose leases were built longest ago are evicted and
/// rebuilt from the database if a lease needs them again, so the scenes being leased now stay
/// cached (emptying the whole cache instead made every scene in flight decode its window again).
#[derive(Debug)]
struct PayloadCache(Mutex<Payloads>);

#[derive(Debug)]
struct Payloads {
    lru: LruCache<SceneId, Arc<LeaseTemplate>>,
    bytes: usize,
    most: usize,
}

impl PayloadCache {
    fn new(most_bytes: usize) -> Self {
        Self(Mutex::new(Payloads {
            lru: LruCache::unbounded(),
            bytes: 0,
            most: most_bytes,
        }))
    }

    /// The scene's payload, now the most recently used.
    fn get(&self, scene: SceneId) -> Option<Arc<LeaseTemplate>> {
        self.0.lock().ok()?.lru.get(&scene).cloned()
    }

    /// Keeps the scene's payload as the most recently used, evicting the least recently used
    /// ones while the cache holds more than its bytes (never the one just put).
    fn put(&self, scene: SceneId, t: Arc<LeaseTemplate>) {
        if let Ok(mut m) = self.0.lock() {
            m.bytes += t.scenario.len();
            if let Some(old) = m.lru.put(scene, t) {
                m.bytes -= old.scenario.len();
            }
            while m.bytes > m.most && m.lru.len() > 1 {
                match m.lru.pop_lru() {
                    Some((_, old)) => m.bytes -= old.scenario.len(),
                    None => break,
                }
            }
        }
    }

    fn forget(&self, scene: SceneId) {
        if let Ok(mut m) = self.0.lock()
            && let Some(old) = m.lru.pop(&scene)
        {
            m.bytes -= old.scenario.len();
        }
    }
}

/// The lease templates being built, by scene ([`Coordinator::payload`]), and a count of the
/// templates built (`drfsearch_lease_templates_built_total`: far more than the scenes leased
/// says the payload cache is too small for the scenes in flight).
#[derive(Debug, Default)]
struct TemplateBuilds {
    cells: Mutex<HashMap<SceneId, Arc<OnceCell<Arc<LeaseTemplate>>>>>,
    built: AtomicU64,
}

impl TemplateBuilds {
    /// The scene's build: the one under way, else a new one.
    fn join(&self, scene: SceneId) -> Arc<OnceCell<Arc<LeaseTemplate>>> {
        self.cells.lock().map_or_else(
            |_| Arc::default(),
            |mut m| m.entry(scene).or_default().clone(),
        )
    }

    /// Takes a finished (or failed) build off the table: its waiters hold it, and a later
    /// caller finds the template cached, or builds it again if the cache has let it go.
    fn finish(&self, scene: SceneId, cell: &Arc<OnceCell<Arc<LeaseTemplate>>>) {
        if let Ok(mut m) = self.cells.lock()
            && m.get(&scene).is_some_and(|c| Arc::ptr_eq(c, cell))
        {
            m.remove(&scene);
        }
    }
}

/// The workers whose poll waits for work now (at most one each).
#[derive(Debug, Default)]
struct WaitingPolls(Mutex<HashSet<WorkerId>>);

/// A poll's leave to wait for work ([`Coordinator::wait_permit`]), given back when dropped.
#[derive(Debug)]
pub(crate) struct WaitPermit<'a> {
    polls: &'a WaitingPolls,
    worker: WorkerId,
}

impl Drop for WaitPermit<'_> {
    fn drop(&mut self) {
        if let Ok(mut w) = self.polls.0.lock() {
            w.remove(&self.worker);
            metrics::gauge!("drfsearch_waiting_polls").set(w.len() as f64);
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
    /// Cuts the windows stored as dataset references again, under `dataset_roots`.
    pub(crate) windows: Arc<WindowSource>,
    pub clock: SharedClock,
    /// Bumped after every write that changes a batch's progress.
    changes: watch::Sender<u64>,
    /// Bumped after every write that may make a lease grantable (a submit, a requeue, a
    /// hand-back): wakes the polls waiting for work.
    work: watch::Sender<u64>,
    /// The polls waiting for work now, by worker.
    waiting: WaitingPolls,
    /// WatchBatch's feeds, one per watched batch.
    pub(crate) feeds: BatchFeeds,
    payloads: PayloadCache,
    /// The lease templates being built, and how many were.
    builds: TemplateBuilds,
    /// Registration digests of the workers verified lately ([`crate::identity`]).
    pub(crate) worker_keys: WorkerKeys,
    /// Policy weights being streamed, one copy per version however many FetchPolicy streams
    /// send it (weak: dropped with the last stream). Locked while a missing version loads, so
    /// concurrent first fetches wait for one read instead of each reading its own copy.
    weights: tokio::sync::Mutex<StreamedWeights>,
}

/// Each version being streamed: its row and a weak handle on its one copy of the weights.
type StreamedWeights = HashMap<PolicyVersion, (PolicyRow, Weak<Vec<u8>>)>;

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
        let dataset_roots = Arc::new(dataset_roots);
        Ok(Arc::new(Coordinator {
            store,
            config,
            windows: Arc::new(WindowSource::new(dataset_roots.clone())),
            dataset_roots,
            clock,
            changes: watch::channel(0).0,
            work: watch::channel(0).0,
            waiting: WaitingPolls::default(),
            feeds: BatchFeeds::default(),
            payloads: PayloadCache::new(PAYLOAD_CACHE_BYTES),
            builds: TemplateBuilds::default(),
            worker_keys: WorkerKeys::default(),
            weights: Default::default(),
        }))
    }

    /// The worker `id` names, if `secret` is its registration's ([`WorkerKeys::verify`]).
    pub async fn authenticate_worker(&self, id: &str, secret: &str) -> Result<WorkerId> {
        self.worker_keys.verify(&self.store, id, secret).await
    }

    /// A version's row and weights, shared with every other stream sending them now.
    pub async fn policy_weights(
        &self,
        version: &PolicyVersion,
    ) -> Result<(PolicyRow, Arc<Vec<u8>>)> {
        let mut shared = self.weights.lock().await;
        if let Some((row, w)) = shared.get(version)
            && let Some(w) = w.upgrade()
        {
            return Ok((row.clone(), w));
        }
        let (row, weights) = self.store.policy_weights(version).await?;
        let weights = Arc::new(weights);
        shared.retain(|_, (_, w)| w.strong_count() > 0);
        shared.insert(version.clone(), (row.clone(), Arc::downgrade(&weights)));
        Ok((row, weights))
    }

    /// Registers `version` as an admin would (no parent) unless the registry already has it:
    /// what a stack started in one process does with its built-in scripted versions and a
    /// shipped checkpoint. Returns whether it was registered now.
    pub async fn register_if_absent(
        &self,
        version: &PolicyVersion,
        manifest_json: &str,
        weights: &[u8],
    ) -> Result<bool> {
        if self
            .store
            .policies()
            .await?
            .iter()
            .any(|p| &p.version == version)
        {
            return Ok(false);
        }
        let sha256 = crate::store::policies::sha256_hex(weights);
        self.store
            .register_policy(version, manifest_json, weights, &sha256, None, self.now())
            .await?;
        Ok(true)
    }

    /// Closes the database (after the server stopped): every write is on disk when it returns.
    pub async fn close(&self) {
        self.store.close().await;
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

    /// Wakes the polls waiting for work, and every WatchBatch feed: a write made a lease
    /// grantable (a batch submitted, a lease requeued, handed back or failed for a retry).
    pub fn work_arrived(&self) {
        self.work.send_modify(|v| *v = v.wrapping_add(1));
        self.notify();
    }

    /// A receiver of [`Coordinator::work_arrived`], subscribed now: taken before a poll tries
    /// the queue, it also sees work that arrives between that try and the wait.
    pub(crate) fn work_arrivals(&self) -> watch::Receiver<u64> {
        self.work.subscribe()
    }

    /// Leave for `worker`'s poll to wait for work, while it is held; `None` when the worker
    /// has a poll waiting already or [`MAX_WAITING_POLLS`] wait.
    pub(crate) fn wait_permit(&self, worker: &WorkerId) -> Option<WaitPermit<'_>> {
        let mut w = self.waiting.0.lock().ok()?;
        if w.len() >= MAX_WAITING_POLLS || w.contains(worker) {
            return None;
        }
        w.insert(worker.clone());
        metrics::gauge!("drfsearch_waiting_polls").set(w.len() as f64);
        Some(WaitPermit {
            polls: &self.waiting,
            worker: worker.clone(),
        })
    }

    /// PollWork calls waiting for work now.
    pub fn waiting_polls(&self) -> usize {
        self.waiting.0.lock().map_or(0, |w| w.len())
    }

    /// Drops a scene's lease payload (the scene is complete: no lease will need it again).
    pub(crate) fn forget_payload(&self, scene: SceneId) {
        self.payloads.forget(scene);
    }

    /// A scene's lease template: the cached one, or the one `build` makes, cached. Polls that
    /// need it while it is built wait for that build instead of each reading the window from
    /// the database (and cutting a dataset reference) again: a batch's first leases of a
    /// sharded scene go to many workers at once.
    pub(crate) async fn payload<F, Fut>(
        &self,
        scene: SceneId,
        build: F,
    ) -> Result<Arc<LeaseTemplate>>
    where
        F: FnOnce() -> Fut,
        Fut: Future<Output = Result<LeaseTemplate>>,
    {
        if let Some(t) = self.payloads.get(scene) {
            return Ok(t);
        }
        let cell = self.builds.join(scene);
        let template = cell
            .get_or_try_init(|| async {
                // Built and cached by another caller since the look above.
                if let Some(t) = self.payloads.get(scene) {
                    return Ok(t);
                }
                let t = Arc::new(build().await?);
                self.builds.built.fetch_add(1, Ordering::Relaxed);
                metrics::counter!("drfsearch_lease_templates_built_total").increment(1);
                self.payloads.put(scene, t.clone());
                Ok(t)
            })
            .await
            .cloned();
        // Whoever comes out first takes the build off the table (a failed build's waiters
        // each try again: the error path, a scene failed).
        self.builds.finish(scene, &cell);
        template
    }

    /// Lease templates built since this coordinator started.
    pub fn templates_built(&self) -> u64 {
        self.builds.built.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn template(batch: &str) -> Arc<LeaseTemplate> {
        Arc::new(LeaseTemplate {
            batch_id: batch.to_owned(),
            scenario: vec![0; 100].into(),
            steps: 1,
            agents: Vec::new(),
            aggressive: Default::default(),
            cautious: Default::default(),
            weights: Default::default(),
            metrics: Default::default(),
            keep_series: None,
            policy_version: String::new(),
            policy_sha256: String::new(),
        })
    }

    fn cached(c: &PayloadCache, scene: i64) -> Option<String> {
        c.get(SceneId(scene)).map(|t| t.batch_id.clone())
    }

    #[test]
    fn the_least_recently_used_scene_is_evicted_first() {
        let c = PayloadCache::new(300);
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
        let c = PayloadCache::new(200);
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
