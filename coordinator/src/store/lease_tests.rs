//! Lease transitions of the store: a failed scene takes its leased shards with it, and
//! hand-backs are no failed attempts, leases that ran out while no coordinator ran are renewed
//! at start. And ListBatches' pages, and cancellations that change nothing.

use super::corruption_tests::{batch, replay_store, report, scene};
use crate::ids::{PolicyVersion, WorkerId};
use crate::store::Store;
use crate::store::leases::{ActiveShard, FailureOutcome, LeaseClock, Renewed};
use crate::store::workers::Role;
use std::time::Duration;

const NOW: i64 = 1_000_000;
const LEASE_MS: i64 = 60_000;
const STALL_MS: i64 = 5 * LEASE_MS;

fn clock(now: i64) -> LeaseClock {
    LeaseClock {
        now,
        lease_ms: LEASE_MS,
        stall_ms: STALL_MS,
    }
}

async fn store_with_batch(agents: usize) -> (tempfile::TempDir, Store, WorkerId, WorkerId) {
    let dir = tempfile::tempdir().expect("tempdir");
    let (store, version) = replay_store(&dir.path().join("l.db"), NOW).await;
    let a = store
        .register_worker(Role::Search, 1, "a", 1, "", NOW)
        .await
        .expect("a");
    let b = store
        .register_worker(Role::Search, 1, "b", 1, "", NOW)
        .await
        .expect("b");
    store
        .insert_batch(&batch(&version, "k", vec![scene(agents)], None), NOW)
        .await
        .expect("batch");
    (dir, store, a, b)
}

async fn status(store: &Store, shard: i64) -> String {
    sqlx::query_scalar("SELECT status FROM shards WHERE id = ?")
        .bind(shard)
        .fetch_one(store.pool())
        .await
        .expect("status")
}

#[tokio::test]
async fn a_failed_scene_cancels_its_leased_shards_and_stores_none_of_their_results() {
    let (_dir, store, a, b) = store_with_batch(1).await;
    let la = store.lease_shards(&a, 1, NOW, LEASE_MS).await.expect("a")[0].clone();
    let lb = store.lease_shards(&b, 1, NOW, LEASE_MS).await.expect("b")[0].clone();
    let failed = store
        .fail_shard(&a, la.shard, la.attempt, false, "bad input", 3, NOW + 1)
        .await
        .expect("fail");
    assert_eq!(failed, FailureOutcome::Failed);
    assert_eq!(status(&store, lb.shard.0).await, "cancelled");
    // Its holder learns at its next poll, and its results go nowhere.
    let (revoked, _) = store
        .poll(&b, &[ActiveShard::waiting(lb.shard)], 0, 0, clock(NOW + 2))
        .await
        .expect("poll");
    assert_eq!(revoked, vec![lb.shard]);
    let span = store.shard_span(lb.shard).await.expect("span");
    let done = store
        .complete_shard(report(&b, &lb, span, NOW + 3))
        .await
        .expect("complete");
    assert!(done.discarded && done.inserted == 0, "{done:?}");
    let rows: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM combination_results")
        .fetch_one(store.pool())
        .await
        .expect("rows");
    assert_eq!(rows, 0);
}

#[tokio::test]
async fn hand_backs_are_not_failed_attempts() {
    let (_dir, store, a, _) = store_with_batch(0).await;
    let max_attempts = 3;
    for i in 0..2 * max_attempts {
        let l = store
            .lease_shards(&a, 1, NOW, LEASE_MS)
            .await
            .expect("lease")[0]
            .clone();
        assert_eq!(l.attempt, i + 1, "attempts count leases");
        let back = store
            .hand_back_shard(&a, l.shard, l.attempt, "stopping", NOW)
            .await
            .expect("hand back");
        assert_eq!(back, FailureOutcome::Requeued);
        assert_eq!(status(&store, l.shard.0).await, "pending");
        // A second hand-back of the same lease is stale.
        let again = store
            .hand_back_shard(&a, l.shard, l.attempt, "stopping", NOW)
            .await
            .expect("again");
        assert_eq!(again, FailureOutcome::Stale);
    }
    // Failed attempts still count, from the first one on.
    for i in 1..=max_attempts {
        let l = store
            .lease_shards(&a, 1, NOW, LEASE_MS)
            .await
            .expect("lease")[0]
            .clone();
        let out = store
            .fail_shard(&a, l.shard, l.attempt, true, "crash", max_attempts, NOW)
            .await
            .expect("fail");
        let expected = if i < max_attempts {
            FailureOutcome::Requeued
        } else {
            FailureOutcome::Failed
        };
        assert_eq!(out, expected, "failed attempt {i}");
    }
    // And so do expired leases (the reaper) of shards whose unroll had reported progress,
    // which are no hand-backs.
    let (_dir, store, a, _) = store_with_batch(0).await;
    for i in 1..=max_attempts {
        let l = store
            .lease_shards(&a, 1, NOW, LEASE_MS)
            .await
            .expect("lease")[0]
            .clone();
        store
            .poll(
                &a,
                &[ActiveShard {
                    shard: l.shard,
                    progress: Some(8),
                }],
                0,
                0,
                clock(NOW),
            )
            .await
            .expect("progress");
        let reaped = store
            .reap_expired(NOW + LEASE_MS + 1, max_attempts, STALL_MS)
            .await
            .expect("reap");
        assert_eq!(reaped.failed.len(), usize::from(i == max_attempts), "{i}");
    }
}

/// A page token whose id is empty (a client building one by hand from a timestamp) continues
/// after that time; it must not start over from the newest batch.
#[tokio::test]
async fn a_page_token_with_an_empty_id_continues_after_its_time() {
    let (_dir, store, _, _) = store_with_batch(0).await;
    let version = PolicyVersion("replay".into());
    store
        .insert_batch(&batch(&version, "newer", vec![scene(0)], None), NOW + 10)
        .await
        .expect("newer batch");
    let all = store.list_batches(10, None).await.expect("all");
    assert_eq!(all.len(), 2);
    assert_eq!(all[0].created_ms, NOW + 10, "newest first");
    let after = store
        .list_batches(10, Some((NOW + 10, String::new())))
        .await
        .expect("page");
    let ids: Vec<_> = after.iter().map(|b| b.id.clone()).collect();
    assert_eq!(ids, vec![all[1].id.clone()]);
}

/// Cancelling a batch that has ended changes nothing, so it costs a read and never waits for
/// the writer's turn: a client repeating CancelBatch cannot hold back result writes.
#[tokio::test]
async fn cancelling_an_ended_batch_takes_no_write_turn() {
    let (_dir, store, _, _) = store_with_batch(0).await;
    let id = store.list_batches(1, None).await.expect("list")[0]
        .id
        .clone();
    store.cancel_batch(&id, NOW).await.expect("cancel");
    // A result writer holds the turn while the batch is cancelled again.
    let held = store.write_bulk().await.expect("turn");
    let again = tokio::time::timeout(
        std::time::Duration::from_secs(5),
        store.cancel_batch(&id, NOW + 1),
    )
    .await
    .expect("a cancellation that changes nothing waited for the writer's turn");
    again.expect("cancel again");
    drop(held);
}

/// A lease is extended while its unroll's progress grows; once it stands still for the stall
/// timeout the heartbeats stop extending it, it expires, and the reaper says why. A lease
/// listed without progress (queued behind another) is extended as before.
#[tokio::test]
async fn a_lease_whose_progress_stands_still_expires_despite_its_heartbeats() {
    let (_dir, store, a, _) = store_with_batch(2).await;
    let leases = store
        .lease_shards(&a, 2, NOW, LEASE_MS)
        .await
        .expect("lease");
    let (running, queued) = (leases[0].shard, leases[1].shard);
    let deadline = |shard: i64| {
        let pool = store.pool().clone();
        async move {
            sqlx::query_scalar::<_, Option<i64>>(
                "SELECT lease_deadline_ms FROM shards WHERE id = ?",
            )
            .bind(shard)
            .fetch_one(&pool)
            .await
            .expect("deadline")
        }
    };
    let beat = |t: i64, steps: u64| {
        let (store, a) = (&store, &a);
        async move {
            let active = [
                ActiveShard {
                    shard: running,
                    progress: Some(steps),
                },
                ActiveShard::waiting(queued),
            ];
            let (revoked, _) = store.poll(a, &active, 0, 0, clock(t)).await.expect("poll");
            assert!(revoked.is_empty(), "{revoked:?}");
        }
    };
    // Progress grows: extended.
    let t1 = NOW + LEASE_MS / 2;
    beat(t1, 100).await;
    assert_eq!(deadline(running.0).await, Some(t1 + LEASE_MS));
    // It stands still, but within the stall timeout: still extended.
    let t2 = t1 + STALL_MS - 1;
    beat(t2, 100).await;
    assert_eq!(deadline(running.0).await, Some(t2 + LEASE_MS));
    // Past it: the deadline stays, the queued lease is extended all the same.
    let t3 = t1 + STALL_MS + 1;
    beat(t3, 100).await;
    assert_eq!(deadline(running.0).await, Some(t2 + LEASE_MS));
    assert_eq!(deadline(queued.0).await, Some(t3 + LEASE_MS));
    let reaped = store
        .reap_expired(t2 + LEASE_MS + 1, 3, STALL_MS)
        .await
        .expect("reap");
    assert_eq!(reaped.requeued, vec![running]);
    let why: String = sqlx::query_scalar("SELECT last_error FROM shards WHERE id = ?")
        .bind(running.0)
        .fetch_one(store.pool())
        .await
        .expect("error");
    assert!(
        why.contains("no progress") && why.contains("100 combination steps"),
        "{why}"
    );
}

/// A coordinator that was away for longer than the lease renews every open lease when it
/// starts: its first reaper pass takes nothing back and spends no attempt, even at the last
/// one; a lease still running out later (its holder died meanwhile) is reaped as ever.
#[tokio::test]
async fn leases_that_ran_out_while_no_coordinator_ran_are_renewed_at_start() {
    let (_dir, store, a, _) = store_with_batch(1).await;
    let lease = store
        .lease_shards(&a, 1, NOW, LEASE_MS)
        .await
        .expect("lease")[0]
        .clone();
    let back = NOW + 3 * LEASE_MS;
    let renewed = store
        .renew_leases_on_start(back, LEASE_MS, LEASE_MS)
        .await
        .expect("renew");
    assert_eq!(
        renewed,
        Renewed {
            shards: 1,
            shards_run_out: 1,
            rounds: 0
        }
    );
    let reaped = store
        .reap_expired(back + 1, 1, STALL_MS)
        .await
        .expect("reap");
    assert!(
        reaped.requeued.is_empty() && reaped.failed.is_empty(),
        "{reaped:?}"
    );
    assert_eq!(status(&store, lease.shard.0).await, "leased");
    // Its holder polls again: the lease goes on at the same attempt.
    let (revoked, _) = store
        .poll(
            &a,
            &[ActiveShard::waiting(lease.shard)],
            0,
            0,
            clock(back + 2),
        )
        .await
        .expect("poll");
    assert!(revoked.is_empty(), "{revoked:?}");
    let progress = [ActiveShard {
        shard: lease.shard,
        progress: Some(8),
    }];
    store
        .poll(&a, &progress, 0, 0, clock(back + 2))
        .await
        .expect("progress");
    // No poll for a lease period after the start: reaped (here its last attempt).
    let reaped = store
        .reap_expired(back + 2 + LEASE_MS + 1, 1, STALL_MS)
        .await
        .expect("reap");
    assert_eq!(reaped.failed, vec![lease.shard]);
}

/// A report that arrived in time but waits for the writer (busy with polls and other reports)
/// until after its lease's deadline is stored: the reaper, whose small write goes first, does
/// not take the shard back from under it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_report_waiting_for_the_writer_keeps_its_lease_from_the_reaper() {
    let (_dir, store, a, _b) = store_with_batch(1).await;
    let lease = store
        .lease_shards(&a, 1, NOW, LEASE_MS)
        .await
        .expect("lease")[0]
        .clone();
    let span = store.shard_span(lease.shard).await.expect("span");
    let busy = store.write().await.expect("the writer");
    let waiting = |n: usize| {
        let gate = store.gate.clone();
        async move {
            tokio::time::timeout(Duration::from_secs(10), async {
                while gate.waiting() < n {
                    tokio::time::sleep(Duration::from_millis(1)).await;
                }
            })
            .await
            .expect("the writer queued");
        }
    };
    let (s, w, l) = (store.clone(), a.clone(), lease.clone());
    let report = tokio::spawn(async move { s.complete_shard(report(&w, &l, span, NOW + 1)).await });
    waiting(1).await;
    // The lease runs out while the report waits; the reaper queues behind the busy writer too.
    let s = store.clone();
    let reaper = tokio::spawn(async move { s.reap_expired(NOW + LEASE_MS + 1, 3, STALL_MS).await });
    waiting(2).await;
    drop(busy);
    let reaped = reaper.await.expect("reaper").expect("reap");
    let done = report.await.expect("report").expect("stored");
    assert!(
        reaped.requeued.is_empty() && reaped.failed.is_empty(),
        "{reaped:?}"
    );
    assert!(
        done.completed && done.inserted > 0 && !done.discarded,
        "{done:?}"
    );
    assert_eq!(status(&store, lease.shard.0).await, "done");
}

/// A lease that runs out before its worker reported a single combination step (queued behind
/// another, or its worker killed or frozen before its first heartbeat) lost no work: it goes
/// back to the queue like a hand-back, not as a failed attempt, so a worker holding prefetched
/// leases costs their shards nothing when it dies. Only while the shard has had fewer than
/// twice `max_attempts` leases: a shard that kills every worker before its first heartbeat
/// still fails. Once progress was reported, an expiry is a failed attempt as ever.
#[tokio::test]
async fn a_lease_that_runs_out_before_any_progress_is_no_failed_attempt_within_a_bound() {
    let (_dir, store, a, _) = store_with_batch(0).await;
    let max_attempts = 3u32;
    let mut t = NOW;
    let mut lease = || {
        t += 2 * LEASE_MS;
        let (store, a, now) = (&store, &a, t);
        async move {
            let l = store
                .lease_shards(a, 1, now, LEASE_MS)
                .await
                .expect("lease");
            assert_eq!(l.len(), 1, "the shard is pending again at {now}");
            let reaped = store
                .reap_expired(now + LEASE_MS + 1, max_attempts, STALL_MS)
                .await
                .expect("reap");
            (l[0].attempt, reaped)
        }
    };
    // Leases 1 to 2 x max_attempts - 1 run out without progress: each requeued, none failed
    // (on a store that counts them, the third one fails the shard).
    for _ in 1..2 * max_attempts {
        let (attempt, reaped) = lease().await;
        assert!(
            reaped.failed.is_empty() && reaped.requeued.len() == 1,
            "lease {attempt} ran out before any progress: {reaped:?}"
        );
    }
    let (handed_back, why): (i64, String) =
        sqlx::query_as("SELECT handed_back, last_error FROM shards")
            .fetch_one(store.pool())
            .await
            .expect("shard");
    assert_eq!(handed_back, i64::from(2 * max_attempts - 1));
    assert!(why.contains("before any progress"), "{why}");
    // From the bound on, they count: max_attempts more and the shard fails.
    for i in 1..=max_attempts {
        let (attempt, reaped) = lease().await;
        assert_eq!(
            reaped.failed.len(),
            usize::from(i == max_attempts),
            "lease {attempt}: {reaped:?}"
        );
    }
}
