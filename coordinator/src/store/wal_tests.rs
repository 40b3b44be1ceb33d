//! The WAL stays bounded while a reader never lets go: two connections take turns holding read
//! snapshots, each opened before the other closes (a dashboard refreshing, Datasette serving
//! two users), while shards of results are written with a checkpoint pass after every 8 shards.
//! Passive checkpoints alone cannot reset the WAL under such a reader (the control arm shows
//! it growing past the bound); with truncation past the threshold it stays below
//! `threshold + 4 MiB` (one pass's writes here are well under 4 MiB).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use sqlx::sqlite::{SqliteConnectOptions, SqlitePoolOptions};

use super::corruption_tests::{batch, complete, replay_store, scene};
use crate::store::workers::Role;

const NOW: i64 = 1_000_000;

/// Writes `scenes` scenes of 2^10 results each with readers overlapping all along and a
/// checkpoint pass (truncating above `threshold`) after every 8 shards; returns the largest
/// WAL size a pass found.
async fn peak_wal(scenes: usize, threshold: u64) -> u64 {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("wal.db");
    let (store, version) = replay_store(&path, NOW).await;
    let worker = store
        .register_worker(Role::Search, 1, "w", 1, "", NOW)
        .await
        .expect("worker");
    let mut b = batch(
        &version,
        "wal",
        (0..scenes).map(|_| scene(10)).collect(),
        None,
    );
    b.shard_sizing.max_combinations = Some(256);
    store.insert_batch(&b, NOW).await.expect("batch");

    let stop = Arc::new(AtomicBool::new(false));
    let readers = SqlitePoolOptions::new()
        .max_connections(2)
        .connect_with(SqliteConnectOptions::new().filename(&path).read_only(true))
        .await
        .expect("readers");
    // Two snapshots alternate, each taken before the other is released: at every moment one
    // reader holds a snapshot, as a dashboard that never stops would.
    let reader = tokio::spawn({
        let (stop, readers) = (stop.clone(), readers.clone());
        async move {
            let mut held = readers.begin().await.expect("begin");
            let mut reads = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let mut next = readers.begin().await.expect("begin");
                let _: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM combination_results")
                    .fetch_one(&mut *next)
                    .await
                    .expect("read");
                tokio::time::sleep(Duration::from_millis(5)).await;
                held.commit().await.expect("end snapshot");
                held = next;
                reads += 1;
            }
            held.commit().await.expect("end snapshot");
            reads
        }
    });
    // A checkpoint pass after every lease's shards: what a pass has to absorb is fixed by
    // the writes (8 shards of 256 results), not by how the scheduler spaces a timer on a
    // loaded machine.
    let mut peak = 0;
    loop {
        let leases = store
            .lease_shards(&worker, 8, NOW, 60_000)
            .await
            .expect("lease");
        if leases.is_empty() {
            break;
        }
        for l in &leases {
            complete(&store, &worker, l).await;
        }
        let p = store.checkpoint(threshold).await.expect("checkpoint");
        peak = peak.max(p.wal_bytes);
    }
    stop.store(true, Ordering::Relaxed);
    let reads = reader.await.expect("reader");
    assert!(reads > 10, "the reader kept reading ({reads} snapshots)");
    let stored: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM combination_results")
        .fetch_one(store.pool())
        .await
        .expect("count");
    assert_eq!(stored, (scenes << 10) as i64);
    readers.close().await;
    store.close().await;
    peak
}

/// The light run: about 28 000 results and a 2 MiB threshold.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_wal_stays_bounded_under_a_reader_that_never_stops() {
    const THRESHOLD: u64 = 2 << 20;
    const BOUND: u64 = THRESHOLD + (4 << 20);
    let passive = peak_wal(28, u64::MAX).await;
    assert!(
        passive > BOUND,
        "control: passive checkpoints alone reach {passive} bytes, not past {BOUND}: \
         the reader does not hold the WAL"
    );
    let bounded = peak_wal(28, THRESHOLD).await;
    assert!(
        bounded < BOUND,
        "WAL peaked at {bounded} bytes (bound {BOUND})"
    );
}

/// The acceptance run, with the coordinator's own threshold: 262 144 results (more than the
/// 100 000 asked for: a shard's results are one columnar row, about 300 bytes of WAL per result,
/// so 102 400 results write some 30 MB and the passive control never reaches the 64 MiB
/// threshold; 256 scenes take it past the bound (78 MB), which shows the truncation working).
/// `cargo test -p drfsearch-coordinator --release --lib wal_bound_100k -- --ignored --nocapture`
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "heavy: 262 144 results (about 20 s in release)"]
async fn wal_bound_100k() {
    let threshold = super::WAL_TRUNCATE_BYTES;
    let bound = threshold + (4 << 20);
    let passive = peak_wal(256, u64::MAX).await;
    let bounded = peak_wal(256, threshold).await;
    println!("peak WAL: passive only {passive} bytes, truncating above {threshold}: {bounded}");
    assert!(passive > bound, "control: {passive}");
    assert!(
        bounded < bound,
        "WAL peaked at {bounded} bytes (bound {bound})"
    );
}
