//! WatchBatch: one feed per watched batch, shared by every stream that watches it.
//!
//! The feed re-reads the batch's row (its status and progress counts) when the coordinator
//! signals a change, or every `watch_interval`, and reads scenes only when that row says more
//! of them ended, and then only the ones it has not read yet. It publishes an immutable
//! [`Snapshot`] on a `watch` channel; each stream turns the snapshots it sees into events
//! (tonic's streaming example: mpsc) and ends after the batch ends, when its client goes away
//! or on shutdown. So a hundred streams on one batch cost one row read per change and one
//! read of each scene, where a reader per stream would read every scene of the batch for
//! every stream on every change. The feed ends with the batch, on shutdown, or when its last
//! stream goes.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use drfsearch_proto::v1 as pb;
use tokio::sync::{mpsc, watch};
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

/// The running feeds by batch.
#[derive(Debug, Default)]
pub struct BatchFeeds(Mutex<HashMap<BatchId, FeedSender>>);

impl BatchFeeds {
    /// A receiver of `batch`'s feed, starting the feed if none runs.
    fn subscribe(
        &self,
        c: &Arc<Coordinator>,
        batch: &BatchId,
        shutdown: &CancellationToken,
    ) -> watch::Receiver<FeedState> {
        let mut feeds = self.0.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(tx) = feeds.get(batch) {
            return tx.subscribe();
        }
        let (tx, rx) = watch::channel(None);
        let tx = Arc::new(tx);
        feeds.insert(batch.clone(), tx.clone());
        tokio::spawn(feed(c.clone(), batch.clone(), tx, shutdown.clone()));
        rx
    }

    /// Removes `tx`'s entry if nobody watches it any more (checked under the lock that
    /// [`Self::subscribe`] takes, so no stream joins a feed that is leaving).
    fn retire_if_unwatched(&self, batch: &BatchId, tx: &FeedSender) -> bool {
        let mut feeds = self.0.lock().unwrap_or_else(|p| p.into_inner());
        if tx.receiver_count() > 0 {
            return false;
        }
        if feeds.get(batch).is_some_and(|t| Arc::ptr_eq(t, tx)) {
            feeds.remove(batch);
        }
        true
    }

    fn remove(&self, batch: &BatchId, tx: &FeedSender) {
        let mut feeds = self.0.lock().unwrap_or_else(|p| p.into_inner());
        if feeds.get(batch).is_some_and(|t| Arc::ptr_eq(t, tx)) {
            feeds.remove(batch);
        }
    }

    /// Feeds running now.
    pub fn len(&self) -> usize {
        self.0.lock().map_or(0, |f| f.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The feed of `batch`: reads, publishes, waits for a change, until the batch ends, shutdown,
/// or its last stream goes.
async fn feed(c: Arc<Coordinator>, batch: BatchId, tx: FeedSender, shutdown: CancellationToken) {
    let mut changes = c.subscribe();
    let mut reader = Reader::default();
    loop {
        let state = reader.read(&c, &batch).await;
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
            _ = changes.changed() => {}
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
