//! WatchBatch: one feed per watched batch, shared by every stream that watches it.
//!
//! The feed re-reads the batch's row (its status and progress counts) when the coordinator
//! signals a change (at most every `MIN_READ_SPACING`: changes that come faster are read
//! together; a batch's end, which the coordinator signals to its feed, is read at once), or
//! every `watch_interval`, and reads scenes only when that row says more of them
//! ended, and then only the ones it has not read yet. It publishes an immutable
//! [`Snapshot`] on a `watch` channel; each stream turns the snapshots it sees into events
//! (tonic's streaming example: mpsc) and ends after the batch ends, when its client goes away
//! or on shutdown. So a hundred streams on one batch cost one row read per change and one
//! read of each scene, where a reader per stream would read every scene of the batch for
//! every stream on every change. The feed ends with the batch, on shutdown, or when its last
//! stream goes.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use drfsearch_proto::v1 as pb;
use tokio::sync::{Notify, mpsc, watch};
use tokio_util::sync::CancellationToken;
use tonic::Status;

use super::views::{batch_summary, scene_summary};
use crate::ids::{BatchId, SceneId};
use crate::state::Coordinator;
use crate::store::batches::SceneStatus;

/// What a feed knows of its batch after one read.
#[derive(Debug)]
pub struct Snapshot {
    summary: pb::BatchSummary,
    /// Every ended scene so far, in the order the feed read them: append-only, so a stream
    /// that missed snapshots sends what it has not sent from its own position.
    ended: Arc<Vec<Arc<pb::SceneSummary>>>,
    /// The batch has ended: this is the feed's last snapshot.
    done: bool,
}

/// A feed's latest state: nothing read yet, a snapshot, or the read error every stream ends
/// with.
type FeedState = Option<Result<Arc<Snapshot>, Status>>;
type FeedSender = Arc<watch::Sender<FeedState>>;

/// A running feed: its sender, and the signal that its batch ended (a feed waiting out
/// [`MIN_READ_SPACING`] reads at once: a batch's end is published without that delay).
#[derive(Debug, Clone)]
struct Feed {
    tx: FeedSender,
    ended: Arc<Notify>,
}

/// The running feeds by batch.
#[derive(Debug)]
pub struct BatchFeeds {
    feeds: Mutex<HashMap<BatchId, Feed>>,
    /// The least time between two reads of a feed ([`MIN_READ_SPACING`]; tests lengthen it).
    spacing: Mutex<Duration>,
    /// Reads of every feed so far (tests count them).
    #[cfg(test)]
    reads: std::sync::atomic::AtomicU64,
}

impl Default for BatchFeeds {
    fn default() -> Self {
        Self {
            feeds: Mutex::default(),
            spacing: Mutex::new(MIN_READ_SPACING),
            #[cfg(test)]
            reads: Default::default(),
        }
    }
}

impl BatchFeeds {
    /// A receiver of `batch`'s feed, starting the feed if none runs.
    fn subscribe(
        &self,
        c: &Arc<Coordinator>,
        batch: &BatchId,
        shutdown: &CancellationToken,
    ) -> watch::Receiver<FeedState> {
        let mut feeds = self.feeds.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(f) = feeds.get(batch) {
            return f.tx.subscribe();
        }
        let (tx, rx) = watch::channel(None);
        let f = Feed {
            tx: Arc::new(tx),
            ended: Arc::default(),
        };
        feeds.insert(batch.clone(), f.clone());
        tokio::spawn(feed(c.clone(), batch.clone(), f, shutdown.clone()));
        rx
    }

    /// Tells `batch`'s feed, if one runs, that the batch ended: it reads at once.
    pub(crate) fn ended(&self, batch: &BatchId) {
        let feeds = self.feeds.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(f) = feeds.get(batch) {
            // A permit is kept if the feed is not waiting yet: its next wait ends at once.
            f.ended.notify_one();
        }
    }

    fn spacing(&self) -> Duration {
        *self.spacing.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Removes `tx`'s entry if nobody watches it any more (checked under the lock that
    /// [`Self::subscribe`] takes, so no stream joins a feed that is leaving).
    fn retire_if_unwatched(&self, batch: &BatchId, tx: &FeedSender) -> bool {
        let mut feeds = self.feeds.lock().unwrap_or_else(|p| p.into_inner());
        if tx.receiver_count() > 0 {
            return false;
        }
        if feeds.get(batch).is_some_and(|f| Arc::ptr_eq(&f.tx, tx)) {
            feeds.remove(batch);
        }
        true
    }

    fn remove(&self, batch: &BatchId, tx: &FeedSender) {
        let mut feeds = self.feeds.lock().unwrap_or_else(|p| p.into_inner());
        if feeds.get(batch).is_some_and(|f| Arc::ptr_eq(&f.tx, tx)) {
            feeds.remove(batch);
        }
    }

    /// Feeds running now.
    pub fn len(&self) -> usize {
        self.feeds.lock().map_or(0, |f| f.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The least time between two reads of a feed (or `watch_interval`, when shorter): a read costs
/// time in proportion to its batch (the row's counts run over the batch's scenes and shards),
/// and with changes arriving faster than reads finish (every lease and report is one) a feed
/// would read back to back. Ten reads a second at most bound a watched batch's cost, while its
/// progress still moves several times a second.
const MIN_READ_SPACING: Duration = Duration::from_millis(100);

/// The feed of `batch`: reads, publishes, waits for a change, until the batch ends, shutdown,
/// or its last stream goes.
async fn feed(c: Arc<Coordinator>, batch: BatchId, f: Feed, shutdown: CancellationToken) {
    let Feed { tx, ended } = f;
    let mut changes = c.subscribe();
    let mut reader = Reader::default();
    let spacing = c.feeds.spacing().min(c.config.watch_interval);
    loop {
        let read_at = tokio::time::Instant::now();
        let state = reader.read(&c, &batch).await;
        #[cfg(test)]
        c.feeds
            .reads
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let last = match &state {
            Ok(s) => s.done,
            Err(_) => true,
        };
        tx.send_if_modified(|old| {
            let moved = match (old.as_ref(), &state) {
                (Some(Ok(old)), Ok(new)) => {
                    old.summary.status != new.summary.status
                        || old.summary.progress != new.summary.progress
                        || old.ended.len() != new.ended.len()
                        || new.done
                }
                _ => true,
            };
            if moved {
                *old = Some(state.map(Arc::new));
            }
            moved
        });
        if last {
            break;
        }
        tokio::select! {
            _ = shutdown.cancelled() => break,
            _ = tx.closed() => {
                if c.feeds.retire_if_unwatched(&batch, &tx) {
                    return;
                }
            }
            _ = changes.changed() => {
                // The changes that come meanwhile are read together, unless the batch ends.
                tokio::select! {
                    _ = shutdown.cancelled() => break,
                    _ = ended.notified() => {}
                    _ = tokio::time::sleep_until(read_at + spacing) => {}
                }
            }
            _ = ended.notified() => {}
            _ = tokio::time::sleep(c.config.watch_interval) => {}
        }
    }
    c.feeds.remove(&batch, &tx);
}

/// A feed's memory of what it has read.
#[derive(Debug, Default)]
struct Reader {
    ended: Arc<Vec<Arc<pb::SceneSummary>>>,
    ended_ids: Vec<SceneId>,
    /// Complete or failed scenes among `ended` (the batch row counts these two).
    complete_or_failed: u32,
}

impl Reader {
    async fn read(&mut self, c: &Coordinator, batch: &BatchId) -> Result<Snapshot, Status> {
        let row = c.store.batch(batch).await?;
        let done = row.status.is_terminal();
        // Cancelled scenes are not counted in the row: the batch's end reads them.
        if done || row.scenes_complete + row.scenes_failed > self.complete_or_failed {
            let new = c.store.ended_scenes_except(batch, &self.ended_ids).await?;
            if !new.is_empty() {
                let ended = Arc::make_mut(&mut self.ended);
                for s in &new {
                    self.ended_ids.push(s.id);
                    if matches!(s.status, SceneStatus::Complete | SceneStatus::Failed) {
                        self.complete_or_failed += 1;
                    }
                    ended.push(Arc::new(scene_summary(s)));
                }
            }
        }
        Ok(Snapshot {
            summary: batch_summary(&row),
            ended: self.ended.clone(),
            done,
        })
    }
}

/// Streams events of `batch` into `tx` until it ends.
pub async fn run(
    c: Arc<Coordinator>,
    batch: BatchId,
    tx: mpsc::Sender<Result<pb::BatchEvent, Status>>,
    shutdown: CancellationToken,
) {
    let mut rx = c.feeds.subscribe(&c, &batch, &shutdown);
    let mut sent = 0;
    let mut last: Option<pb::BatchSummary> = None;
    loop {
        let state = rx.borrow_and_update().clone();
        match state {
            None => {}
            Some(Err(e)) => {
                let _ = tx.send(Err(e)).await;
                return;
            }
            Some(Ok(snap)) => {
                let summary = &snap.summary;
                let finished: Vec<pb::SceneSummary> = snap.ended[sent.min(snap.ended.len())..]
                    .iter()
                    .map(|s| (**s).clone())
                    .collect();
                let moved = last
                    .as_ref()
                    .is_none_or(|l| l.status != summary.status || l.progress != summary.progress);
                if moved || !finished.is_empty() || snap.done {
                    let event = pb::BatchEvent {
                        batch: Some(summary.clone()),
                        scenes_finished: finished,
                        finished: snap.done,
                    };
                    if tx.send(Ok(event)).await.is_err() {
                        return;
                    }
                    sent = snap.ended.len();
                    last = Some(summary.clone());
                }
                if snap.done {
                    return;
                }
            }
        }
        tokio::select! {
            _ = shutdown.cancelled() => {
                let _ = tx.send(Err(Status::unavailable("the coordinator is shutting down"))).await;
                return;
            }
            _ = tx.closed() => return,
            r = rx.changed() => {
                if r.is_err() {
                    // The feed ended before the batch did: the coordinator is shutting down.
                    let _ = tx.send(Err(Status::unavailable("the coordinator is shutting down"))).await;
                    return;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::Ordering;
    use std::time::{Duration, Instant};

    use super::*;
    use crate::config::Config;
    use crate::store::corruption_tests::{batch, replay_store, scene};

    /// Changes far faster than reads (a notification every millisecond, as a busy fleet's
    /// leases and reports make) cost a watched batch at most one read per `MIN_READ_SPACING`,
    /// and the feed still follows them.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_feed_reads_at_a_bounded_rate_however_fast_changes_come() {
        let dir = tempfile::tempdir().expect("tempdir");
        let db = dir.path().join("c.db");
        let (store, version) = replay_store(&db, 1_000).await;
        let b = batch(&version, "watched", vec![scene(2), scene(2)], None);
        let id = b.id.clone();
        store.insert_batch(&b, 1_000).await.expect("batch");
        store.close().await;
        let c = Coordinator::open(&db, Config::default())
            .await
            .expect("open");
        let (tx, mut events) = mpsc::channel(64);
        let shutdown = CancellationToken::new();
        tokio::spawn(run(c.clone(), id, tx, shutdown.clone()));
        events.recv().await.expect("a first event").expect("ok");
        let before = c.feeds.reads.load(Ordering::Relaxed);
        let churn = Duration::from_millis(600);
        let t0 = Instant::now();
        while t0.elapsed() < churn {
            c.notify();
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        let reads = c.feeds.reads.load(Ordering::Relaxed) - before;
        shutdown.cancel();
        let most = (churn.as_millis() / MIN_READ_SPACING.as_millis()) as u64 + 2;
        assert!(
            reads <= most,
            "{reads} reads of the batch in {churn:?} of changes (at most {most})"
        );
        assert!(
            reads >= 2,
            "the feed stopped following changes ({reads} reads)"
        );
    }

    /// A batch's end is published at once, however long the feed would wait before its next
    /// read of ordinary changes: `submit --wait` and `bench-up` see a batch end when it ends.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_batch_end_is_read_at_once_whatever_the_read_spacing() {
        let dir = tempfile::tempdir().expect("tempdir");
        let db = dir.path().join("c.db");
        let (store, version) = replay_store(&db, 1_000).await;
        let b = batch(&version, "ending", vec![scene(2)], None);
        let id = b.id.clone();
        store.insert_batch(&b, 1_000).await.expect("batch");
        store.close().await;
        // Neither the spacing nor the periodic read would show the end within the test.
        let cfg = Config {
            watch_interval: Duration::from_secs(600),
            ..Config::default()
        };
        let c = Coordinator::open(&db, cfg).await.expect("open");
        *c.feeds.spacing.lock().expect("spacing") = Duration::from_secs(600);
        let (tx, mut events) = mpsc::channel(64);
        let shutdown = CancellationToken::new();
        tokio::spawn(run(c.clone(), id.clone(), tx, shutdown.clone()));
        events.recv().await.expect("a first event").expect("ok");
        // The feed has read the batch (the first event) and waits out the spacing before it
        // reads again. The batch ends, as CancelBatch ends it.
        c.store.cancel_batch(&id, 2_000).await.expect("cancel");
        c.feeds.ended(&id);
        c.notify();
        let last = tokio::time::timeout(Duration::from_secs(10), async {
            loop {
                let e = events.recv().await.expect("an event").expect("ok");
                if e.finished {
                    return e;
                }
            }
        })
        .await
        .expect("the batch's end is published within seconds, not after the spacing");
        assert_eq!(
            last.batch.expect("the batch").status,
            pb::BatchStatus::Cancelled as i32
        );
        shutdown.cancel();
    }
}
