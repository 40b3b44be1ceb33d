//! The one worker lifecycle both roles share (`drfsearch_worker::lifecycle`), over real gRPC
//! and SQLite: a search worker and a trainer registered with a coordinator whose database is
//! then replaced (a coordinator restarted on a new volume, or a new one at the same address)
//! are answered `NotFound` on their next poll, register again, and go on working: the batch
//! submitted to the new coordinator succeeds on the re-registered search worker, and the
//! trainer keeps polling (its heartbeat advances) instead of exiting.

use std::time::{Duration, Instant};

use drfsearch_coordinator::Config;
use drfsearch_proto::v1 as pb;

use super::distributed::{
    RunningCoordinator, loopback, request, start_worker, stop_workers, submit, wait_finished,
};
use super::trainer::{cycle_config, trainer};

/// Polls `sql` on `c` until it is at least `want`; panics after `limit`, naming `what`.
async fn wait_at_least(c: &RunningCoordinator, sql: &'static str, want: i64, what: &str) {
    let t0 = Instant::now();
    while c.scalar(sql).await < want {
        assert!(t0.elapsed() < Duration::from_secs(30), "{what}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn both_roles_register_again_with_a_coordinator_that_forgot_them() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = || Config {
        idle_poll_interval: Duration::from_millis(50),
        ..cycle_config(Duration::from_secs(2))
    };
    let a = RunningCoordinator::start(&dir.path().join("a.db"), cfg(), loopback()).await;
    let addr = a.addr;
    let (stop, t) = trainer(&a, &dir.path().join("t"), 8);
    let worker = start_worker(addr, "s", 1, dir.path());
    let searchers = "SELECT COUNT(*) FROM workers WHERE role = 'search'";
    let trainers = "SELECT COUNT(*) FROM workers WHERE role = 'trainer'";
    wait_at_least(&a, searchers, 1, "the search worker never registered").await;
    wait_at_least(&a, trainers, 1, "the trainer never registered").await;
    a.stop().await;

    // A coordinator with an empty database at the same address: both roles' next polls are
    // answered NotFound.
    let b = RunningCoordinator::start(&dir.path().join("b.db"), cfg(), addr).await;
    wait_at_least(&b, searchers, 1, "the search worker never registered again").await;
    wait_at_least(&b, trainers, 1, "the trainer never registered again").await;
    assert!(!worker.1.is_finished(), "the search worker exited");
    assert!(!t.is_finished(), "the trainer exited");

    // The search worker works for the new coordinator...
    let mut client = b.client().await;
    let batch = submit(&mut client, request("replay", &[0, 40], 3, "again")).await;
    let done = wait_finished(&mut client, &batch, Duration::from_secs(60)).await;
    assert_eq!(
        done.batch.as_ref().map(|s| s.status()),
        Some(pb::BatchStatus::Succeeded)
    );
    assert_eq!(
        b.scalar("SELECT COUNT(*) FROM shards WHERE status = 'done'")
            .await,
        b.scalar("SELECT COUNT(*) FROM shards").await,
    );
    // ...and the trainer keeps polling it.
    let seen = "SELECT MAX(last_seen_ms) FROM workers WHERE role = 'trainer'";
    let first = b.scalar(seen).await;
    let t0 = Instant::now();
    while b.scalar(seen).await <= first {
        assert!(!t.is_finished(), "the trainer exited");
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the trainer stopped polling"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    stop_workers(vec![worker]).await;
    stop.cancel();
    tokio::time::timeout(Duration::from_secs(10), t)
        .await
        .expect("the trainer stops")
        .expect("trainer task");
    b.stop().await;
}
