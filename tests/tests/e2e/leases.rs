//! Leases under the operations operators do every day, with the real coordinator and workers:
//!
//! - a shard the reaper requeued and that the next poll of the same worker both revokes and
//!   grants again is run again at once, not left leased to nobody until the new lease expires;
//! - a coordinator away for longer than the lease spends no attempt: the leases held when it
//!   went are renewed when it starts;
//! - workers drained again and again (SIGTERM: rolling deploys, scale-downs) hand their leases
//!   back without using up the shards' attempts: the batch still succeeds under the default
//!   `max_attempts`.

use std::time::{Duration, Instant};

use drfsearch_coordinator::Config;

use super::distributed::{
    RunningCoordinator, config, loopback, request, start_worker_with, stop_workers, submit,
    wait_finished,
};

/// Polls `sql` (a count) until it is at least `at_least`; panics after `limit`.
async fn wait_count(c: &RunningCoordinator, sql: &'static str, at_least: i64, limit: Duration) {
    let t0 = Instant::now();
    loop {
        let n = c.scalar(sql).await;
        if n >= at_least {
            return;
        }
        assert!(t0.elapsed() < limit, "`{sql}` stayed at {n} for {limit:?}");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_shard_revoked_and_granted_again_in_one_poll_runs_again_at_once() {
    let dir = tempfile::tempdir().expect("tempdir");
    // A lease far longer than the test's patience: a shard left leased to nobody would only
    // come back after it.
    let cfg = Config {
        lease_duration: Duration::from_secs(60),
        ..config(256)
    };
    let c = RunningCoordinator::start(&dir.path().join("r.db"), cfg, loopback()).await;
    let mut client = c.client().await;
    // One shard of 256 combinations: long enough to be running across a poll.
    let batch = submit(&mut client, request("replay", &[10], 8, "regrant")).await;
    let worker = start_worker_with(c.addr, "w", 1, dir.path(), |w| {
        w.poll_interval = Duration::from_millis(50);
    });
    wait_count(
        &c,
        "SELECT COUNT(*) FROM shards WHERE status = 'leased'",
        1,
        Duration::from_secs(20),
    )
    .await;
    // What the reaper does to a lease that ran out (its worker looked dead): the shard is
    // pending again, its attempt spent. The worker still runs it and lists it in its next poll, which
    // revokes it and, the shard being the oldest pending one, grants it to the same worker.
    let requeued = sqlx::query(
        "UPDATE shards SET status = 'pending', lease_owner = NULL, lease_deadline_ms = NULL
         WHERE status = 'leased' AND NOT EXISTS (SELECT 1 FROM combination_results)",
    )
    .execute(c.coordinator().store.pool())
    .await
    .expect("requeue")
    .rows_affected();
    assert_eq!(
        requeued, 1,
        "the shard finished before it could be requeued"
    );
    let t0 = Instant::now();
    let b = wait_finished(&mut client, &batch, Duration::from_secs(30)).await;
    let waited = t0.elapsed();
    assert_eq!(
        b.batch.as_ref().map(|s| s.status()),
        Some(drfsearch_proto::v1::BatchStatus::Succeeded)
    );
    let attempts = c.scalar("SELECT MAX(attempts) FROM shards").await;
    assert_eq!(attempts, 2, "the second lease ran; no third was needed");
    assert!(waited < Duration::from_secs(30), "{waited:?}");
    stop_workers(vec![worker]).await;
    c.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drained_workers_never_use_up_attempts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = Config {
        max_attempts: Config::default().max_attempts,
        ..config(8)
    };
    let max_attempts = i64::from(cfg.max_attempts);
    let c = RunningCoordinator::start(&dir.path().join("r.db"), cfg, loopback()).await;
    let mut client = c.client().await;
    let batch = submit(&mut client, request("replay", &[10], 6, "drains")).await;
    // More drains than attempts: each worker leases the oldest pending shards (the ones the
    // last one handed back) and is stopped at once, its drain handing everything back.
    for i in 0..max_attempts + 2 {
        let w = start_worker_with(c.addr, &format!("d{i}"), 1, dir.path(), |w| {
            w.prefetch = 2;
            w.drain_timeout = Duration::ZERO;
        });
        wait_count(
            &c,
            "SELECT COUNT(*) FROM shards WHERE status = 'leased'",
            1,
            Duration::from_secs(20),
        )
        .await;
        stop_workers(vec![w]).await;
        let failed = c
            .scalar("SELECT COUNT(*) FROM shards WHERE status = 'failed'")
            .await;
        assert_eq!(failed, 0, "drain {i} failed a shard");
    }
    let most = c.scalar("SELECT MAX(attempts) FROM shards").await;
    assert!(
        most > max_attempts,
        "a shard was leased {most} times: the drains did not reach the attempt limit"
    );
    let w = start_worker_with(c.addr, "last", 2, dir.path(), |_| {});
    let b = wait_finished(&mut client, &batch, Duration::from_secs(60)).await;
    assert_eq!(
        b.batch.as_ref().map(|s| s.status()),
        Some(drfsearch_proto::v1::BatchStatus::Succeeded),
        "{:?}",
        b.batch
    );
    stop_workers(vec![w]).await;
    c.stop().await;
}

/// A coordinator away for longer than the lease: when it is back, every lease held when it
/// went is renewed for a lease period (no worker could heartbeat meanwhile), so the workers
/// that held them go on with them, the reaper takes none back (no attempt spent on the
/// outage) and no shard waits a lease period. Measured: restart to batch completion, against
/// the lease.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn after_an_outage_longer_than_the_lease_no_shard_waits_a_lease_period() {
    let dir = tempfile::tempdir().expect("tempdir");
    let db = dir.path().join("r.db");
    let lease = Duration::from_secs(5);
    let cfg = || Config {
        lease_duration: lease,
        ..config(64)
    };
    let c = RunningCoordinator::start(&db, cfg(), loopback()).await;
    let addr = c.addr;
    let mut client = c.client().await;
    let batch = submit(&mut client, request("replay", &[10, 60], 6, "outage")).await;
    // One worker holding both shards (one running, one queued) when the coordinator goes.
    let worker = start_worker_with(addr, "w", 1, dir.path(), |w| {
        w.poll_interval = Duration::from_millis(50);
    });
    wait_count(
        &c,
        "SELECT COUNT(*) FROM shards WHERE status = 'leased'",
        2,
        Duration::from_secs(20),
    )
    .await;
    drop(client);
    c.stop().await;
    tokio::time::sleep(lease + Duration::from_secs(1)).await;
    let restarted = Instant::now();
    let c = RunningCoordinator::start(&db, cfg(), addr).await;
    let mut client = c.client().await;
    let b = wait_finished(&mut client, &batch, 4 * lease).await;
    let took = restarted.elapsed();
    println!(
        "outage of {:?} with a {lease:?} lease: restart to batch end {took:?}",
        lease + Duration::from_secs(1)
    );
    assert_eq!(
        b.batch.as_ref().map(|s| s.status()),
        Some(drfsearch_proto::v1::BatchStatus::Succeeded),
        "{:?}",
        b.batch
    );
    let expired = c
        .scalar("SELECT COUNT(*) FROM shards WHERE last_error LIKE 'lease expired%'")
        .await;
    assert_eq!(
        expired, 0,
        "the reaper took back leases that ran out during the outage"
    );
    assert!(
        took < lease,
        "the batch waited {took:?}, a lease is {lease:?}"
    );
    stop_workers(vec![worker]).await;
    c.stop().await;
}
