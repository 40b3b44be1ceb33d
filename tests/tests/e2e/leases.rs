//! Leases under the operations operators do every day, with the real coordinator and workers:
//!
//! - a shard the reaper requeued and that the next poll of the same worker both revokes and
//!   grants again is run again at once, not left leased to nobody until the new lease expires;
//! - a coordinator away for longer than the lease spends no attempt: the leases held when it
//!   went are renewed when it starts;
//! - workers drained again and again (SIGTERM: rolling deploys, scale-downs) hand their leases
//!   back without using up the shards' attempts: the batch still succeeds under the default
//!   `max_attempts`.
//! - a worker drained while the coordinator is away hands its leases back when it is back;
//! - a shard whose policy a worker could not fetch because the coordinator was going away is
//!   handed back, not failed: the restart costs it no attempt.

use std::time::{Duration, Instant};

use drfsearch_coordinator::{Config, PolicyVersion};
use drfsearch_worker::service::PolicyPackage;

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
    // last one handed back) and is stopped at once, its drain handing back all it has not
    // finished. It may finish the shard it runs first (a few milliseconds of work): with five
    // more held ready, the shards behind it are leased by every drain all the same.
    for i in 0..max_attempts + 2 {
        let w = start_worker_with(c.addr, &format!("d{i}"), 1, dir.path(), |w| {
            w.prefetch = 5;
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

/// A worker drained (SIGTERM) while the coordinator is away hands its leases back once the
/// coordinator is back, instead of trying once and leaving them leased to a worker that is
/// gone: another worker finishes the batch long before those leases would have expired.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drain_during_an_outage_hands_back_once_the_coordinator_is_back() {
    let dir = tempfile::tempdir().expect("tempdir");
    let db = dir.path().join("r.db");
    // Far longer than the test's patience: a lease left to run out would fail it.
    let lease = Duration::from_secs(120);
    let cfg = || Config {
        lease_duration: lease,
        ..config(8)
    };
    let c = RunningCoordinator::start(&db, cfg(), loopback()).await;
    let addr = c.addr;
    let mut client = c.client().await;
    let batch = submit(&mut client, request("replay", &[10], 6, "drain-outage")).await;
    let w = start_worker_with(addr, "gone", 1, dir.path(), |w| {
        w.prefetch = 2;
        w.drain_timeout = Duration::from_millis(100);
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
    // Drained while no coordinator answers: its hand-backs cannot be heard yet.
    w.0.cancel();
    let t0 = Instant::now();
    while !w.1.is_finished() && t0.elapsed() < Duration::from_secs(2) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let c = RunningCoordinator::start(&db, cfg(), addr).await;
    let restarted = Instant::now();
    let mut client = c.client().await;
    wait_count(
        &c,
        "SELECT COUNT(*) FROM shards WHERE handed_back > 0",
        1,
        Duration::from_secs(30),
    )
    .await;
    tokio::time::timeout(Duration::from_secs(10), w.1)
        .await
        .expect("the drained worker stops once its hand-backs are delivered")
        .expect("worker task");
    let next = start_worker_with(addr, "next", 2, dir.path(), |_| {});
    let b = wait_finished(&mut client, &batch, Duration::from_secs(60)).await;
    assert_eq!(
        b.batch.as_ref().map(|s| s.status()),
        Some(drfsearch_proto::v1::BatchStatus::Succeeded),
        "{:?}",
        b.batch
    );
    assert!(restarted.elapsed() < lease, "a lease ran out");
    assert_eq!(
        c.scalar("SELECT COUNT(*) FROM shards WHERE status = 'leased'")
            .await,
        0
    );
    stop_workers(vec![next]).await;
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
    // One worker running both shards when the coordinator goes (two slots: a queued lease
    // is not granted while its shard is one of the last, one per live worker).
    let worker = start_worker_with(addr, "w", 2, dir.path(), |w| {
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

/// A coordinator that goes away just as a worker is to fetch a shard's policy: the fetch fails
/// for want of a coordinator, which says nothing against the shard, so the worker hands the
/// lease back and the shard runs again after the restart without spending an attempt (one
/// attempt allowed here: a fetch failure counted as a failed attempt fails the batch).
///
/// The order is made, not waited for: the shard (of a policy the worker has not cached) is
/// submitted and parked (cancelled) before the worker starts. Under SQLite's write lock, taken
/// by the test, it is made pending again, so the worker's next poll waits for the lock; the
/// coordinator's graceful stop begins while that poll is in flight, and only then is the lock
/// released. The poll's answer grants the shard, and its policy fetch finds a coordinator that
/// answers no new call.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_policy_fetch_cut_off_by_a_coordinator_restart_spends_no_attempt() {
    let dir = tempfile::tempdir().expect("tempdir");
    let db = dir.path().join("r.db");
    let cfg = || Config {
        max_attempts: 1,
        ..config(256)
    };
    let c = RunningCoordinator::start(&db, cfg(), loopback()).await;
    let addr = c.addr;
    let stop = PolicyPackage::scripted("stop");
    c.coordinator()
        .store
        .register_policy(
            &PolicyVersion::parse("stop").expect("version"),
            &stop.manifest_json,
            &stop.weights,
            &stop.sha256(),
            None,
            c.coordinator().now(),
        )
        .await
        .expect("register `stop`");
    let mut client = c.client().await;
    let batch = submit(&mut client, request("stop", &[60], 2, "fetch")).await;
    let pool = c.coordinator().store.pool().clone();
    let park = |status: &'static str| {
        sqlx::query("UPDATE shards SET status = ? WHERE batch_id = ?")
            .bind(status)
            .bind(batch.clone())
    };
    park("cancelled").execute(&pool).await.expect("park");
    let worker = start_worker_with(addr, "w", 1, dir.path(), |w| {
        w.poll_interval = Duration::from_millis(50);
    });
    wait_count(
        &c,
        "SELECT COUNT(*) FROM workers",
        1,
        Duration::from_secs(20),
    )
    .await;
    let mut lock = pool.acquire().await.expect("a connection");
    sqlx::query("BEGIN IMMEDIATE")
        .execute(&mut *lock)
        .await
        .expect("the write lock");
    park("pending").execute(&mut *lock).await.expect("unpark");
    // The idle worker polls every 50 ms: within this, a poll is waiting for the lock (well
    // inside its 5 s RPC timeout and SQLite's 30 s busy timeout).
    tokio::time::sleep(Duration::from_secs(1)).await;
    c.begin_stop();
    sqlx::query("COMMIT")
        .execute(&mut *lock)
        .await
        .expect("commit");
    drop(lock);
    drop(pool);
    drop(client);
    c.stop().await;
    // The outage: the shard's fetch fails within milliseconds of the poll's answer.
    tokio::time::sleep(Duration::from_secs(1)).await;
    let c = RunningCoordinator::start(&db, cfg(), addr).await;
    let mut client = c.client().await;
    let b = wait_finished(&mut client, &batch, Duration::from_secs(30)).await;
    assert_eq!(
        b.batch.as_ref().map(|s| s.status()),
        Some(drfsearch_proto::v1::BatchStatus::Succeeded),
        "the failed fetch spent the shard's only attempt: {:?}",
        b.batch
    );
    let (handed_back, failed_attempts): (i64, i64) =
        sqlx::query_as("SELECT handed_back, attempts - handed_back FROM shards WHERE batch_id = ?")
            .bind(&batch)
            .fetch_one(c.coordinator().store.pool())
            .await
            .expect("the shard");
    assert_eq!(
        handed_back, 1,
        "the policy was not fetched during the outage: the test did not run its case"
    );
    assert_eq!(failed_attempts, 1, "only the lease that ran counts");
    stop_workers(vec![worker]).await;
    c.stop().await;
}
