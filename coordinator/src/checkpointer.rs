//! The checkpointer: a loop that copies the WAL into the database file with `PASSIVE`
//! checkpoints, which never take SQLite's write lock, and truncates the WAL once it has grown
//! past [`WAL_TRUNCATE_BYTES`] (see [`crate::store`]: readers that keep overlapping would
//! otherwise let it grow without bound). Automatic checkpoints are off on the store's
//! connections because SQLite runs them inside the commit that crosses the threshold, and
//! every writer queued behind that commit (polls included) waited tens of milliseconds. Each
//! pass sets the `drfsearch_wal_bytes` gauge. It stops when its token is cancelled.

use std::sync::Arc;
use std::time::Duration;

use tokio_util::sync::CancellationToken;
use tracing::{debug, error, warn};

use crate::state::Coordinator;
use crate::store::WAL_TRUNCATE_BYTES;

/// How often the WAL is checkpointed: at the coordinator's peak write rate (about 100 MB/s of
/// results) the WAL grows by some 25 MB between passes.
pub const CHECKPOINT_INTERVAL: Duration = Duration::from_millis(250);

/// Runs a passive checkpoint every [`CHECKPOINT_INTERVAL`] until `shutdown`.
pub async fn run(c: Arc<Coordinator>, shutdown: CancellationToken) {
    let mut tick = tokio::time::interval(CHECKPOINT_INTERVAL);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => return,
            _ = tick.tick() => match c.store.checkpoint(WAL_TRUNCATE_BYTES).await {
                Ok(p) => {
                    metrics::gauge!("drfsearch_wal_bytes").set(p.wal_bytes as f64);
                    if p.truncated == Some(false) {
                        warn!(wal_bytes = p.wal_bytes, "the WAL could not be truncated: \
                              readers hold old snapshots; retrying");
                    }
                    debug!(wal_pages = p.wal_pages, checkpointed = p.checkpointed_pages,
                           wal_bytes = p.wal_bytes, truncated = ?p.truncated, "WAL checkpoint");
                }
                Err(e) => error!(cause = %crate::error::Chain(&e), "WAL checkpoint failed"),
            },
        }
    }
}
