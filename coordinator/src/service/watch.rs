//! WatchBatch: a task per stream that re-reads the batch whenever the coordinator signals a
//! change (or every `watch_interval`), sends an event when something moved, and ends after
//! the batch ends, when the client goes away or on shutdown (tonic's streaming example: mpsc).

use std::collections::HashSet;
use std::sync::Arc;

use drfsearch_proto::v1 as pb;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tonic::Status;

use super::views::{batch_summary, scene_summary};
use crate::ids::BatchId;
use crate::state::Coordinator;

/// Streams events of `batch` into `tx` until it ends.
pub async fn run(
    c: Arc<Coordinator>,
    batch: BatchId,
    tx: mpsc::Sender<Result<pb::BatchEvent, Status>>,
    shutdown: CancellationToken,
) {
    let mut changes = c.subscribe();
    let mut reported: HashSet<i64> = HashSet::new();
    let mut last: Option<pb::BatchSummary> = None;
    loop {
        let (row, scenes) = match (c.store.batch(&batch).await, c.store.scenes(&batch).await) {
            (Ok(b), Ok(s)) => (b, s),
            (Err(e), _) | (_, Err(e)) => {
                let _ = tx.send(Err(e.into())).await;
                return;
            }
        };
        let summary = batch_summary(&row);
        let finished: Vec<pb::SceneSummary> = scenes
            .iter()
            .filter(|s| s.status.is_terminal())
            .filter(|s| reported.insert(s.id.0))
            .map(scene_summary)
            .collect();
        let done = row.status.is_terminal();
        let moved = last
            .as_ref()
            .is_none_or(|l| l.status != summary.status || l.progress != summary.progress);
        if moved || !finished.is_empty() || done {
            let event = pb::BatchEvent {
                batch: Some(summary.clone()),
                scenes_finished: finished,
                finished: done,
            };
            if tx.send(Ok(event)).await.is_err() {
                return;
            }
            last = Some(summary);
        }
        if done {
            return;
        }
        tokio::select! {
            _ = shutdown.cancelled() => {
                let _ = tx.send(Err(Status::unavailable("the coordinator is shutting down"))).await;
                return;
            }
            _ = tx.closed() => return,
            _ = changes.changed() => {}
            _ = tokio::time::sleep(c.config.watch_interval) => {}
        }
    }
}
