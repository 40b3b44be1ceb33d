//! Polls that wait for work, over real gRPC on loopback with a real SQLite file: a poll that
//! finds nothing to lease and asks for a wait is answered as soon as work arrives (a batch
//! submitted, a lease handed back), well before the coordinator's idle interval; shutdown ends
//! a waiting poll at once; a worker has one waiting poll at a time. A real search worker
//! (`drfsearch_worker::service::run`) that idles before a batch is submitted starts it at once.

use std::time::{Duration, Instant};

use drfsearch_coordinator::Config;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;

use super::coordinator_grpc::support::{Harness, Worker, poll, request, start, test_config};
use super::distributed::{self, RunningCoordinator, start_worker_with, wait_finished};

/// Far longer than any wait these tests allow: a poll answered within it was woken, not timed
/// out, and a worker that sleeps it between polls misses every bound below.
const IDLE: Duration = Duration::from_secs(5);

fn idle_config() -> Config {
    Config {
        idle_poll_interval: IDLE,
        ..test_config()
    }
}

/// A poll in flight: its answer and how long it took.
type PollTask = tokio::task::JoinHandle<(Result<pb::PollWorkResponse, tonic::Status>, Duration)>;

/// A poll of `worker` for `slots` leases that may wait up to `wait` for work.
fn waiting_poll(h: &Harness, worker: &Worker, slots: u32, wait: Duration) -> PollTask {
    let mut work: WorkServiceClient<_> = h.work.clone();
    let req = pb::PollWorkRequest {
        worker_id: worker.id.clone(),
        worker_secret: worker.secret.clone(),
        free_slots: slots,
        wait_ms: wait.as_millis() as u32,
        ..Default::default()
    };
    tokio::spawn(async move {
        let t0 = Instant::now();
        let r = work.poll_work(req).await.map(|r| r.into_inner());
        (r, t0.elapsed())
    })
}

/// Waits until the poll `p` is waiting on the coordinator (or panics after a second).
async fn until_waiting(h: &Harness, p: &PollTask) {
    let t0 = Instant::now();
    while h.coordinator.waiting_polls() == 0 {
        assert!(
            !p.is_finished(),
            "the poll was answered before any work arrived"
        );
        assert!(
            t0.elapsed() < Duration::from_secs(1),
            "the poll never waited"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

/// An empty coordinator in `dir` with the idle interval [`IDLE`], and a registered worker
/// whose poll for `slots` leases waits on it.
async fn one_poll_waiting(dir: &std::path::Path, slots: u32) -> (Harness, Worker, PollTask) {
    let mut h = start(&dir.join("r.db"), idle_config(), None).await;
    let w = h.register().await;
    let p = waiting_poll(&h, &w, slots, IDLE);
    until_waiting(&h, &p).await;
    (h, w, p)
}

#[tokio::test]
async fn a_waiting_poll_gets_the_lease_of_a_batch_submitted_meanwhile() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (mut h, w, p) = one_poll_waiting(dir.path(), 2).await;
    // Still waiting a while later: nothing arrived.
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert!(!p.is_finished(), "the poll ended with no work to lease");
    let submitted = Instant::now();
    h.search
        .submit_batch(request(1, 3, ""))
        .await
        .expect("submit");
    let (r, _) = p.await.expect("poll task");
    let heard = submitted.elapsed();
    let r = r.expect("the waiting poll");
    assert_eq!(r.leases.len(), 2, "the batch's first leases");
    assert_eq!(r.poll_after_ms, 0);
    assert!(
        heard < Duration::from_millis(1000),
        "the lease came {heard:?} after the submit (the idle interval is {IDLE:?})"
    );
    assert_eq!(h.coordinator.waiting_polls(), 0, "the permit is given back");

    // A lease handed back wakes a poll waiting for work too: the queue is empty now.
    let rest = poll(&mut h.work, &w, 8).await;
    assert_eq!(rest.len(), 2, "4 combinations of 1 scene, 2 per shard");
    let other = h.register().await;
    let p = waiting_poll(&h, &other, 1, IDLE);
    until_waiting(&h, &p).await;
    let back = &r.leases[0];
    h.work
        .complete_shard(pb::CompleteShardRequest {
            worker_id: w.id.clone(),
            worker_secret: w.secret.clone(),
            shard_id: back.shard_id.clone(),
            attempt: back.attempt,
            outcome: Some(pb::complete_shard_request::Outcome::HandBack(
                pb::HandBack {
                    reason: "stopping".into(),
                },
            )),
        })
        .await
        .expect("hand back");
    let (r, took) = p.await.expect("poll task");
    let r = r.expect("the waiting poll");
    assert_eq!(r.leases.len(), 1);
    assert_eq!(r.leases[0].shard_id, back.shard_id, "the lease handed back");
    assert!(took < IDLE, "answered by the hand-back, not the wait");
    h.stop().await;
}

#[tokio::test]
async fn shutdown_ends_a_waiting_poll_at_once() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (h, _, p) = one_poll_waiting(dir.path(), 1).await;
    let stopping = Instant::now();
    h.shutdown.cancel();
    let (r, _) = tokio::time::timeout(Duration::from_secs(2), p)
        .await
        .expect("the waiting poll outlived the shutdown")
        .expect("poll task");
    let r = r.expect("the poll is answered, not dropped");
    assert!(r.leases.is_empty());
    assert_eq!(
        r.poll_after_ms,
        IDLE.as_millis() as u64,
        "a poll cut short comes back after the idle interval"
    );
    tokio::time::timeout(Duration::from_secs(2), h.server)
        .await
        .expect("the server stopped while a poll still waited")
        .expect("server task");
    assert!(stopping.elapsed() < Duration::from_secs(2));
    h.coordinator.store.close().await;
}

#[tokio::test]
async fn a_worker_has_one_waiting_poll_and_a_poll_without_a_wait_answers_at_once() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (mut h, w, p) = one_poll_waiting(dir.path(), 1).await;
    // The same worker again: answered at once, told to come back after the idle interval.
    let (second, took) = waiting_poll(&h, &w, 1, IDLE).await.expect("poll task");
    let second = second.expect("second poll");
    assert!(second.leases.is_empty());
    assert_eq!(second.poll_after_ms, IDLE.as_millis() as u64);
    assert!(took < Duration::from_secs(1), "the second poll waited too");
    // A poll asking for no wait is answered at once, as before.
    let (none, took) = waiting_poll(&h, &w, 1, Duration::ZERO)
        .await
        .expect("poll task");
    assert!(none.expect("poll").leases.is_empty());
    assert!(took < Duration::from_secs(1));
    assert_eq!(h.coordinator.waiting_polls(), 1);
    // The wait asked for is what the poll waits with nothing arriving (under the cap).
    let other = h.register().await;
    let (short, took) = waiting_poll(&h, &other, 1, Duration::from_millis(150))
        .await
        .expect("poll task");
    let short = short.expect("poll");
    assert!(short.leases.is_empty());
    assert_eq!(short.poll_after_ms, 0, "a wait run out: poll again at once");
    assert!(
        took >= Duration::from_millis(150) && took < Duration::from_secs(2),
        "waited {took:?}"
    );
    h.shutdown.cancel();
    let _ = p.await;
    h.server.await.expect("server task");
    h.coordinator.store.close().await;
}

/// A real worker idle before the batch exists: its poll waits on the coordinator, so it starts
/// the batch at once instead of sleeping out the coordinator's idle interval.
#[tokio::test]
async fn an_idle_worker_starts_a_batch_submitted_while_it_waits() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = Config {
        lease_duration: Duration::from_secs(30),
        idle_poll_interval: IDLE,
        ..distributed::config(64)
    };
    let coord = RunningCoordinator::start(
        &dir.path().join("c.db"),
        cfg,
        "127.0.0.1:0".parse().expect("addr"),
    )
    .await;
    let (stop, worker) = start_worker_with(coord.addr, "w0", 1, dir.path(), |c| {
        // Nothing but the coordinator's answer makes it poll sooner than the idle interval.
        c.max_poll_wait = IDLE;
        c.poll_interval = IDLE;
        // A drain waits for the poll in flight: a short wait keeps the stop quick.
        c.poll_wait = Duration::from_millis(500);
    });
    let mut client = coord.client().await;
    // Registered, and idle a while: its first poll found nothing.
    let t0 = Instant::now();
    while coord.scalar("SELECT COUNT(*) FROM workers").await == 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "the worker never registered"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let submitted = Instant::now();
    let b = client
        .submit_batch(distributed::request("replay", &[100], 2, ""))
        .await
        .expect("submit")
        .into_inner();
    let done = wait_finished(&mut client, &b.batch_id, Duration::from_secs(20)).await;
    let took = submitted.elapsed();
    assert_eq!(
        done.batch.expect("summary").status(),
        pb::BatchStatus::Succeeded
    );
    assert!(
        took < Duration::from_millis(2000),
        "the batch took {took:?} (the idle interval is {IDLE:?})"
    );
    stop.cancel();
    worker.await.expect("worker");
    coord.stop().await;
}

/// A poll whose free slots would all queue behind running leases (prefetch) does not wait for
/// work, however long it asks to: its worker must hear of its unrolls' ends, and the poll
/// after one asks with an idle slot.
#[tokio::test]
async fn a_poll_with_only_prefetch_slots_is_answered_at_once() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), idle_config(), None).await;
    let w = h.register().await;
    let mut work: WorkServiceClient<_> = h.work.clone();
    let t0 = Instant::now();
    let r = work
        .poll_work(pb::PollWorkRequest {
            worker_id: w.id.clone(),
            worker_secret: w.secret.clone(),
            free_slots: 1,
            prefetch_slots: 1,
            wait_ms: IDLE.as_millis() as u32,
            ..Default::default()
        })
        .await
        .expect("poll")
        .into_inner();
    let took = t0.elapsed();
    assert!(r.leases.is_empty(), "{r:?}");
    assert!(
        took < IDLE / 2,
        "a prefetch-only poll waited {took:?} for work (the idle interval is {IDLE:?})"
    );
    assert_eq!(h.coordinator.waiting_polls(), 0);
}
