//! Only the current lease owner at the current attempt is heard: a worker whose lease expired
//! and was granted to another worker can neither fail the shard (and with it the other
//! worker's scene) nor store its results; its reports are ignored and the scene completes with
//! the new owner's results. Real gRPC on loopback, a real SQLite file, the coordinator's clock
//! moved by hand so the lease expires without sleeping.

use std::time::Duration;

use drfsearch_coordinator::clock::ManualClock;
use drfsearch_coordinator::reaper::reap_once;
use drfsearch_proto::v1 as pb;

use super::coordinator_grpc::support::*;

fn failure(worker: &Worker, lease: &pb::ShardLease, attempt: u32) -> pb::CompleteShardRequest {
    pb::CompleteShardRequest {
        worker_id: worker.id.clone(),
        worker_secret: worker.secret.clone(),
        shard_id: lease.shard_id.clone(),
        attempt,
        outcome: Some(pb::complete_shard_request::Outcome::Failure(
            pb::ShardFailure {
                // Not retryable: were it heard, the shard and its scene would fail at once.
                retryable: false,
                reason: "stale worker gives up".into(),
            },
        )),
    }
}

/// Results that differ from the real ones (every cost 0, so index 0 would be critical).
fn wrong_results(
    worker: &Worker,
    lease: &pb::ShardLease,
    attempt: u32,
) -> pb::CompleteShardRequest {
    let mut results = fake_results(lease);
    for r in &mut results.results {
        r.cost = 0.0;
        r.terms = Some(pb::CostTerms {
            distance: 0.0,
            accidents: 0,
        });
    }
    pb::CompleteShardRequest {
        worker_id: worker.id.clone(),
        worker_secret: worker.secret.clone(),
        shard_id: lease.shard_id.clone(),
        attempt,
        outcome: Some(pb::complete_shard_request::Outcome::Results(results)),
    }
}

async fn shard_row(h: &Harness, shard: &str) -> (String, Option<String>, i64) {
    sqlx::query_as("SELECT status, lease_owner, attempts FROM shards WHERE id = ?")
        .bind(shard.parse::<i64>().expect("numeric shard id"))
        .fetch_one(h.coordinator.store.pool())
        .await
        .expect("shard row")
}

#[tokio::test]
async fn a_stale_workers_failure_and_completion_are_ignored() {
    let dir = tempfile::tempdir().expect("tempdir");
    let clock = ManualClock::new(1_000_000);
    let cfg = drfsearch_coordinator::Config {
        lease_duration: Duration::from_secs(10),
        max_attempts: 3,
        ..test_config()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, Some(clock.clone())).await;
    // One scene, M = 1: two combinations, one shard.
    let b = h
        .search
        .submit_batch(request(1, 1, ""))
        .await
        .expect("submit")
        .into_inner();
    let stale = h.register().await;
    let first = poll(&mut h.work, &stale, 1).await;
    assert_eq!(first.len(), 1);
    assert_eq!(first[0].attempt, 1);
    // The stale worker goes quiet; its lease expires and the shard goes to another worker.
    clock.advance(Duration::from_secs(11));
    let r = reap_once(&h.coordinator).await.expect("reap");
    assert_eq!(r.requeued.len(), 1);
    let owner = h.register().await;
    let second = poll(&mut h.work, &owner, 1).await;
    assert_eq!(second.len(), 1);
    assert_eq!(second[0].shard_id, first[0].shard_id);
    assert_eq!(second[0].attempt, 2);

    // The stale worker wakes up and fails the shard at its old attempt: ignored.
    let r = h
        .work
        .complete_shard(failure(&stale, &first[0], 1))
        .await
        .expect("stale failure")
        .into_inner();
    assert!(r.discarded && r.stale, "{r:?}");
    // The owner naming the wrong attempt is not heard either, nor the stale worker naming the
    // current one.
    for (w, attempt) in [(&owner, 1), (&stale, 2)] {
        let r = h
            .work
            .complete_shard(failure(w, &first[0], attempt))
            .await
            .expect("failure")
            .into_inner();
        assert!(r.stale, "worker {w:?} attempt {attempt}: {r:?}");
    }
    assert_eq!(
        shard_row(&h, &first[0].shard_id).await,
        ("leased".into(), Some(owner.id.clone()), 2),
        "the shard is still the owner's"
    );
    // Its results are not stored either.
    let r = h
        .work
        .complete_shard(wrong_results(&stale, &first[0], 1))
        .await
        .expect("stale results")
        .into_inner();
    assert!(r.discarded && r.stale, "{r:?}");
    assert_eq!(h.count("combination_results").await, 0);

    // The owner completes: the scene completes with its results.
    let r = complete(&mut h.work, &owner, &second[0]).await;
    assert!(!r.duplicate && !r.discarded && !r.stale, "{r:?}");
    // Reporting again (a retry after a lost answer) is a harmless duplicate, not stale.
    let again = complete(&mut h.work, &owner, &second[0]).await;
    assert!(again.duplicate && !again.stale, "{again:?}");
    // A stale report after completion changes nothing.
    let late = h
        .work
        .complete_shard(wrong_results(&stale, &first[0], 1))
        .await
        .expect("late stale results")
        .into_inner();
    assert!(late.stale, "{late:?}");
    let got = h
        .search
        .get_batch(pb::GetBatchRequest {
            batch_id: b.batch_id.clone(),
        })
        .await
        .expect("get")
        .into_inner();
    assert_eq!(
        got.batch.as_ref().map(|b| b.status),
        Some(pb::BatchStatus::Succeeded as i32)
    );
    let scene = &got.scenes[0];
    assert_eq!(scene.status, pb::SceneStatus::Complete as i32);
    let critical = scene.critical.as_ref().expect("critical pick");
    // fake_cost: 100 for index 0, 99 for index 1 (the stale worker's zeros are nowhere).
    assert_eq!((critical.index, critical.cost), (1, 99.0));
    let costs: Vec<f64> =
        sqlx::query_scalar("SELECT cost FROM combination_results ORDER BY combination")
            .fetch_all(h.coordinator.store.pool())
            .await
            .expect("costs");
    assert_eq!(costs, [100.0, 99.0]);
    h.stop().await;
}
