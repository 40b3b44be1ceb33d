//! The coordinator over real gRPC on loopback with a real SQLite file: submission and
//! validation, idempotency, lease exclusivity, expiry and re-lease, idempotent results,
//! critical picks, restart recovery, health, policies.

pub(super) mod support;

use std::collections::HashSet;
use std::time::Duration;

use drfsearch_coordinator::clock::ManualClock;
use drfsearch_coordinator::reaper::reap_once;
use drfsearch_proto::v1 as pb;
use support::*;
use tonic::Code;
use tonic_types::StatusExt;

#[tokio::test]
async fn submit_is_idempotent_per_key_and_body() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), test_config(), None).await;
    let first = h
        .search
        .submit_batch(request(2, 3, "key-1"))
        .await
        .expect("submit")
        .into_inner();
    assert!(!first.deduplicated);
    assert_eq!(first.scene_ids.len(), 2);
    assert_eq!(first.total_combinations, 16);
    let again = h
        .search
        .submit_batch(request(2, 3, "key-1"))
        .await
        .expect("resubmit")
        .into_inner();
    assert!(again.deduplicated);
    assert_eq!(again.batch_id, first.batch_id);
    assert_eq!(again.scene_ids, first.scene_ids);
    let err = h
        .search
        .submit_batch(request(1, 3, "key-1"))
        .await
        .expect_err("same key, other body");
    assert_eq!(err.code(), Code::AlreadyExists, "{err:?}");
    assert_eq!(h.count("batches").await, 1);
    // 2 scenes x 2^3 combinations in shards of 2.
    assert_eq!(h.count("shards").await, 8);
    let got = h
        .search
        .get_batch(pb::GetBatchRequest {
            batch_id: first.batch_id.clone(),
        })
        .await
        .expect("get")
        .into_inner();
    let b = got.batch.expect("summary");
    assert_eq!(b.status, pb::BatchStatus::Pending as i32);
    assert_eq!(got.scenes[0].agent_track_ids, vec![100, 101, 102]);
    assert_eq!(got.settings.expect("settings").agents, 3);
    h.stop().await;
}

#[tokio::test]
async fn bad_batches_are_rejected_with_field_details_and_write_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    // The temp folder is a dataset root: a missing dataset inside it is an ordinary bad field.
    let cfg = drfsearch_coordinator::Config {
        dataset_roots: vec![dir.path().to_path_buf()],
        ..test_config()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, None).await;
    let mut cases: Vec<(&str, pb::SubmitBatchRequest, Code, &str)> = Vec::new();
    cases.push((
        "M above the limit",
        request(1, 7, ""),
        Code::InvalidArgument,
        "settings.agents",
    ));
    let mut r = request(1, 3, "");
    r.scenes.clear();
    cases.push(("no scenes", r, Code::InvalidArgument, "scenes"));
    let mut r = request(1, 3, "");
    if let Some(settings) = &mut r.settings {
        settings.keep_series = Some(0);
    }
    cases.push((
        "no series kept",
        r,
        Code::InvalidArgument,
        "settings.keep_series",
    ));
    let mut r = request(1, 3, "");
    if let Some(pb::scene_input::Source::Inline(s)) = &mut r.scenes[0].source {
        s.frames.clear();
    }
    cases.push((
        "empty scene",
        r,
        Code::InvalidArgument,
        "scenes[0].inline.frames",
    ));
    let mut r = request(2, 3, "");
    if let Some(pb::scene_input::Source::Inline(s)) = &mut r.scenes[1].source {
        s.frames[1].agents[0].x = f64::NAN;
    }
    cases.push((
        "NaN coordinate",
        r,
        Code::InvalidArgument,
        "scenes[1].inline.frames[1].agents[0].x",
    ));
    let mut r = request(1, 3, "");
    if let Some(pb::scene_input::Source::Inline(s)) = &mut r.scenes[0].source {
        s.frames[2].ego = Some(pb::Pose2 {
            x: f64::INFINITY,
            y: 0.0,
            yaw: 0.0,
        });
    }
    cases.push((
        "infinite ego",
        r,
        Code::InvalidArgument,
        "scenes[0].inline.frames[2].ego.x",
    ));
    let mut r = request(1, 3, "");
    r.policy_version = "il-v9".into();
    cases.push(("unknown policy", r, Code::NotFound, ""));
    let mut r = request(1, 3, "");
    r.policy_version = "bad version!".into();
    cases.push((
        "malformed policy",
        r,
        Code::InvalidArgument,
        "policy_version",
    ));
    let mut r = request(1, 3, "");
    r.scenes[0] = pb::SceneInput {
        source: Some(pb::scene_input::Source::Dataset(pb::DatasetSceneRef {
            dataset_path: dir.path().join("missing.zarr").display().to_string(),
            scene_index: 0,
            start_frame: 0,
        })),
        ..Default::default()
    };
    cases.push((
        "unreadable dataset",
        r,
        Code::InvalidArgument,
        "scenes[0].dataset.dataset_path",
    ));
    cases.push((
        "too few agents",
        request(1, 6, "").tap_cars(2),
        Code::InvalidArgument,
        "scenes[0]",
    ));
    for (what, req, code, field) in cases {
        let err = h.search.submit_batch(req).await.expect_err(what);
        assert_eq!(err.code(), code, "{what}: {err:?}");
        if !field.is_empty() {
            let br = err
                .get_details_bad_request()
                .unwrap_or_else(|| panic!("{what}: no details"));
            let fields: Vec<_> = br
                .field_violations
                .iter()
                .map(|f| f.field.as_str())
                .collect();
            assert!(fields.contains(&field), "{what}: {fields:?}");
        }
    }
    for table in ["batches", "scenes", "shards", "combination_results"] {
        assert_eq!(h.count(table).await, 0, "{table} was written");
    }
    h.stop().await;
}

trait TapCars {
    fn tap_cars(self, cars: usize) -> Self;
}
impl TapCars for pb::SubmitBatchRequest {
    /// Keeps only `cars` agents in every frame.
    fn tap_cars(mut self, cars: usize) -> Self {
        for s in &mut self.scenes {
            if let Some(pb::scene_input::Source::Inline(sc)) = &mut s.source {
                for f in &mut sc.frames {
                    f.agents.truncate(cars);
                }
            }
        }
        self
    }
}

#[tokio::test]
async fn concurrent_polls_never_lease_a_shard_twice() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), test_config(), None).await;
    // 3 scenes x 2^5 combinations / 2 per shard = 48 shards.
    h.search
        .submit_batch(request(3, 5, ""))
        .await
        .expect("submit");
    let mut tasks = Vec::new();
    for _ in 0..8 {
        let mut work = h.work.clone();
        let worker = h.register().await;
        tasks.push(tokio::spawn(async move {
            let mut got = Vec::new();
            loop {
                let leases = poll(&mut work, &worker, 3).await;
                if leases.is_empty() {
                    return got;
                }
                got.extend(leases.into_iter().map(|l| l.shard_id));
            }
        }));
    }
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await.expect("poller"));
    }
    let unique: HashSet<_> = all.iter().collect();
    assert_eq!(all.len(), 48, "every shard leased");
    assert_eq!(unique.len(), 48, "no shard leased twice");
    h.stop().await;
}

#[tokio::test]
async fn leases_leave_out_the_scenario_windows_a_worker_holds() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), test_config(), None).await;
    // 2 scenes x 2^3 combinations / 2 per shard = 8 shards, 4 per scene.
    h.search
        .submit_batch(request(2, 3, ""))
        .await
        .expect("submit");
    let w = h.register().await;
    let first = poll(&mut h.work, &w, 1).await;
    assert!(
        first[0].scenario.is_some(),
        "a first lease carries its window"
    );
    let held = pb::SceneRef {
        batch_id: first[0].batch_id.clone(),
        scene_id: first[0].scene_id.clone(),
    };
    // The same scene id under another batch is another scene: its windows still come.
    let elsewhere = pb::SceneRef {
        batch_id: drfsearch_coordinator::BatchId::random().0,
        scene_id: held.scene_id.clone(),
    };
    let r = h
        .work
        .poll_work(pb::PollWorkRequest {
            worker_id: w.id.clone(),
            worker_secret: w.secret.clone(),
            free_slots: 7,
            active_shard_ids: vec![first[0].shard_id.clone()],
            cached_scenes: vec![held.clone(), elsewhere.clone()],
            ..Default::default()
        })
        .await
        .expect("poll listing a held scene")
        .into_inner();
    assert_eq!(r.leases.len(), 7);
    let (same, other): (Vec<_>, Vec<_>) =
        r.leases.iter().partition(|l| l.scene_id == held.scene_id);
    assert_eq!((same.len(), other.len()), (3, 4));
    assert!(
        same.iter().all(|l| l.scenario.is_none()),
        "held window resent"
    );
    assert!(
        other.iter().all(|l| l.scenario.is_some()),
        "a window not held"
    );

    let bad = h
        .work
        .poll_work(pb::PollWorkRequest {
            worker_id: w.id.clone(),
            worker_secret: w.secret.clone(),
            free_slots: 0,
            cached_scenes: vec![
                held,
                pb::SceneRef {
                    batch_id: elsewhere.batch_id,
                    scene_id: "scene seven".into(),
                },
            ],
            ..Default::default()
        })
        .await
        .expect_err("a malformed scene id");
    assert_eq!(bad.code(), Code::InvalidArgument);
    let fields: Vec<String> = bad
        .get_details_bad_request()
        .expect("field details")
        .field_violations
        .into_iter()
        .map(|v| v.field)
        .collect();
    assert_eq!(fields, ["cached_scenes[1].scene_id"]);
    h.stop().await;
}

#[tokio::test]
async fn expired_leases_are_requeued_then_fail_after_max_attempts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let clock = ManualClock::new(1_000_000);
    let cfg = drfsearch_coordinator::Config {
        lease_duration: Duration::from_secs(10),
        ..test_config()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, Some(clock.clone())).await;
    let mut req = request(1, 1, "");
    req.scenes.truncate(1);
    let b = h
        .search
        .submit_batch(req)
        .await
        .expect("submit")
        .into_inner();
    let w = h.register().await;
    let first = poll(&mut h.work, &w, 5).await;
    assert_eq!(first.len(), 1);
    assert_eq!(first[0].attempt, 1);
    assert_eq!(first[0].deadline_unix_ms, 1_010_000);
    // A heartbeat listing the shard (its unroll under way: an expiry before any progress is
    // no failed attempt) extends its lease past the first deadline.
    clock.advance(Duration::from_secs(8));
    let beat = |shard: &str| pb::PollWorkRequest {
        worker_id: w.id.clone(),
        worker_secret: w.secret.clone(),
        free_slots: 0,
        active_shard_ids: vec![shard.to_string()],
        progress: vec![pb::ShardProgress {
            shard_id: shard.to_string(),
            combination_steps: 8,
        }],
        ..Default::default()
    };
    let hb = h
        .work
        .poll_work(beat(&first[0].shard_id))
        .await
        .expect("heartbeat")
        .into_inner();
    assert!(hb.revoked_shard_ids.is_empty());
    clock.advance(Duration::from_secs(8));
    let r = reap_once(&h.coordinator).await.expect("reap");
    assert!(r.requeued.is_empty(), "the heartbeat extended the lease");
    clock.advance(Duration::from_secs(11));
    let r = reap_once(&h.coordinator).await.expect("reap");
    assert_eq!(r.requeued.len(), 1);
    let second = poll(&mut h.work, &w, 5).await;
    assert_eq!(second.len(), 1);
    assert_eq!(
        (second[0].shard_id.as_str(), second[0].attempt),
        (first[0].shard_id.as_str(), 2)
    );
    h.work
        .poll_work(beat(&second[0].shard_id))
        .await
        .expect("heartbeat");
    clock.advance(Duration::from_secs(11));
    let r = reap_once(&h.coordinator).await.expect("reap");
    assert_eq!(r.failed.len(), 1, "second attempt was the last");
    let got = h
        .search
        .get_batch(pb::GetBatchRequest {
            batch_id: b.batch_id,
        })
        .await
        .expect("get")
        .into_inner();
    let summary = got.batch.expect("summary");
    assert_eq!(summary.status, pb::BatchStatus::Failed as i32);
    assert!(summary.error.contains("lease expired"), "{}", summary.error);
    assert_eq!(got.scenes[0].status, pb::SceneStatus::Failed as i32);
    // A late report of the failed shard is discarded, not stored.
    let late = complete(&mut h.work, &w, &second[0]).await;
    assert!(late.discarded);
    assert_eq!(h.count("combination_results").await, 0);
    h.stop().await;
}

#[tokio::test]
async fn results_are_idempotent_and_complete_scenes_pick_the_critical_combination() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), test_config(), None).await;
    let b = h
        .search
        .submit_batch(request(2, 4, ""))
        .await
        .expect("submit")
        .into_inner();
    let mut watch = h
        .search
        .watch_batch(pb::WatchBatchRequest {
            batch_id: b.batch_id.clone(),
        })
        .await
        .expect("watch")
        .into_inner();
    let w = h.register().await;
    let mut first_lease = None;
    loop {
        let leases = poll(&mut h.work, &w, 4).await;
        if leases.is_empty() {
            break;
        }
        for l in &leases {
            let r = complete(&mut h.work, &w, l).await;
            assert!(!r.duplicate && !r.discarded);
            first_lease.get_or_insert_with(|| l.clone());
        }
    }
    let again = complete(&mut h.work, &w, &first_lease.expect("a lease")).await;
    assert!(again.duplicate, "a second report changes nothing");
    assert_eq!(h.count("combination_results").await, 32);
    assert_eq!(h.count("augmentation_jobs").await, 2);
    let status: Vec<String> = sqlx::query_scalar("SELECT status FROM augmentation_jobs")
        .fetch_all(h.coordinator.store.pool())
        .await
        .expect("jobs");
    assert_eq!(status, ["pending", "pending"]);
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
    for s in &got.scenes {
        assert_eq!(s.status, pb::SceneStatus::Complete as i32);
        let c = s.critical.as_ref().expect("critical pick");
        assert_eq!(
            (c.index, c.cost),
            (4, 96.0),
            "argmin cost, ties to the lowest index"
        );
        assert!(!c.augmentation_job_id.is_empty());
    }
    let page = h
        .search
        .get_scene_results(pb::GetSceneResultsRequest {
            scene_id: b.scene_ids[0].clone(),
            start_index: 0,
            limit: 10,
            omit_series: false,
        })
        .await
        .expect("results")
        .into_inner();
    assert_eq!(page.results.len(), 10);
    assert_eq!(page.next_start_index, Some(10));
    assert_eq!(
        page.results[3].metrics.as_ref().map(|m| m.collisions.len()),
        Some(1)
    );
    let rest = h
        .search
        .get_scene_results(pb::GetSceneResultsRequest {
            scene_id: b.scene_ids[0].clone(),
            start_index: 10,
            limit: 10,
            omit_series: true,
        })
        .await
        .expect("results")
        .into_inner();
    assert_eq!(rest.results.len(), 6);
    assert_eq!(rest.next_start_index, None);
    let table2: (i64, i64, i64) = sqlx::query_as(
        "SELECT critical_scenes, collisions_rear, collisions_front FROM policy_metrics
         WHERE policy_version = ?",
    )
    .bind(POLICY)
    .fetch_one(h.coordinator.store.pool())
    .await
    .expect("policy_metrics view");
    assert_eq!(table2, (2, 0, 0), "critical index 4 is even: no collision");
    let mut last = None;
    while let Some(ev) = watch.message().await.expect("event") {
        last = Some(ev);
    }
    let last = last.expect("at least one event");
    assert!(last.finished);
    assert_eq!(
        last.batch
            .and_then(|b| b.progress)
            .map(|p| p.done_combinations),
        Some(32)
    );
    h.stop().await;
}

/// Many WatchBatch streams on one batch share one feed (the batch is read once per change,
/// not once per stream), each stream still reports every scene exactly once and ends with
/// the batch, a stream that leaves early does not end the others, one that joins after the
/// end gets every scene in one event, and no feed outlives its batch.
#[tokio::test]
async fn watchers_share_one_feed_and_each_reports_every_scene_once() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), test_config(), None).await;
    let b = h
        .search
        .submit_batch(request(6, 3, ""))
        .await
        .expect("submit")
        .into_inner();
    let watch = |mut search: pb::search_service_client::SearchServiceClient<_>| {
        let id = b.batch_id.clone();
        async move {
            search
                .watch_batch(pb::WatchBatchRequest { batch_id: id })
                .await
                .expect("watch")
                .into_inner()
        }
    };
    let mut streams = Vec::new();
    for _ in 0..30 {
        streams.push(watch(h.search.clone()).await);
    }
    let early = watch(h.search.clone()).await;
    // Every stream's first event (the batch as submitted) comes from the one feed.
    let mut firsts = Vec::new();
    for s in &mut streams {
        firsts.push(s.message().await.expect("event").expect("first event"));
    }
    assert!(
        firsts
            .iter()
            .all(|e| !e.finished && e.scenes_finished.is_empty())
    );
    assert_eq!(h.coordinator.watch_feeds(), 1, "31 streams, one feed");
    drop(early);
    let followers: Vec<_> = streams
        .into_iter()
        .map(|mut s| {
            tokio::spawn(async move {
                let mut scenes = Vec::new();
                let mut last = None;
                while let Some(e) = s.message().await.expect("event") {
                    scenes.extend(e.scenes_finished.iter().map(|s| s.scene_id.clone()));
                    last = Some(e);
                }
                (scenes, last.expect("an event"))
            })
        })
        .collect();
    let w = h.register().await;
    loop {
        let leases = poll(&mut h.work, &w, 1).await;
        if leases.is_empty() {
            break;
        }
        for l in &leases {
            complete(&mut h.work, &w, l).await;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut want = b.scene_ids.clone();
    want.sort();
    for f in followers {
        let (mut scenes, last) = f.await.expect("follower");
        scenes.sort();
        assert_eq!(scenes, want, "every scene once");
        assert!(last.finished);
        let summary = last.batch.expect("summary");
        assert_eq!(summary.status, pb::BatchStatus::Succeeded as i32);
        assert_eq!(summary.progress.map(|p| p.done_combinations), Some(48));
    }
    let mut late = watch(h.search.clone()).await;
    let e = late.message().await.expect("event").expect("one event");
    assert!(e.finished);
    assert_eq!(e.scenes_finished.len(), 6);
    assert!(late.message().await.expect("end").is_none());
    for _ in 0..100 {
        if h.coordinator.watch_feeds() == 0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert_eq!(h.coordinator.watch_feeds(), 0, "feeds end with their batch");
    h.stop().await;
}

#[tokio::test]
async fn a_restarted_coordinator_resumes_from_the_database() {
    let dir = tempfile::tempdir().expect("tempdir");
    let db = dir.path().join("r.db");
    let mut h = start(&db, test_config(), None).await;
    let b = h
        .search
        .submit_batch(request(1, 3, "k"))
        .await
        .expect("submit")
        .into_inner();
    let w0 = h.register().await;
    let leases = poll(&mut h.work, &w0, 2).await;
    complete(&mut h.work, &w0, &leases[0]).await;
    h.stop().await;

    let mut h = start(&db, test_config(), None).await;
    let again = h
        .search
        .submit_batch(request(1, 3, "k"))
        .await
        .expect("resubmit")
        .into_inner();
    assert_eq!(
        again.batch_id, b.batch_id,
        "the idempotency key survives a restart"
    );
    let w = h.register().await;
    // The shard leased before the restart is still leased to the old worker (the lease is in
    // the database): it finishes it late, and only it may.
    let r = complete(&mut h.work, &w, &leases[1]).await;
    assert!(
        r.stale,
        "another worker's report of a leased shard is stale: {r:?}"
    );
    let r = complete(&mut h.work, &w0, &leases[1]).await;
    assert!(!r.stale && !r.discarded, "{r:?}");
    loop {
        let more = poll(&mut h.work, &w, 4).await;
        if more.is_empty() {
            break;
        }
        for l in &more {
            complete(&mut h.work, &w, l).await;
        }
    }
    let got = h
        .search
        .get_batch(pb::GetBatchRequest {
            batch_id: b.batch_id,
        })
        .await
        .expect("get")
        .into_inner();
    assert_eq!(
        got.batch.map(|b| b.status),
        Some(pb::BatchStatus::Succeeded as i32)
    );
    assert_eq!(h.count("combination_results").await, 8);
    h.stop().await;
}

#[tokio::test]
async fn health_policies_and_protocol_checks() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), test_config(), None).await;
    let mut health = tonic_health::pb::health_client::HealthClient::new(h.channel.clone());
    let s = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "drfsearch.v1.SearchService".into(),
        })
        .await
        .expect("health")
        .into_inner();
    assert_eq!(
        s.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    let err = h
        .work
        .register_worker(pb::RegisterWorkerRequest {
            protocol_version: 99,
            role: pb::WorkerRole::Search as i32,
            capacity: 1,
            name: String::new(),
        })
        .await
        .expect_err("wrong protocol");
    assert_eq!(err.code(), Code::FailedPrecondition);

    let list = h
        .search
        .list_policies(pb::ListPoliciesRequest {
            with_manifests: true,
            ..Default::default()
        })
        .await
        .expect("list")
        .into_inner();
    assert_eq!(list.policies.len(), 1);
    let mut stream = h
        .work
        .fetch_policy(pb::FetchPolicyRequest {
            version: POLICY.into(),
        })
        .await
        .expect("fetch")
        .into_inner();
    let mut bytes = Vec::new();
    let mut sha = String::new();
    while let Some(c) = stream.message().await.expect("chunk") {
        if c.offset == 0 {
            sha = c.weights_sha256.clone();
        }
        assert_eq!(c.offset as usize, bytes.len());
        bytes.extend_from_slice(&c.data);
    }
    assert_eq!(bytes, WEIGHTS);
    assert_eq!(sha, list.policies[0].weights_sha256);

    let bad = h
        .work
        .publish_policy(pb::PublishPolicyRequest {
            version: "il-v2".into(),
            manifest_json: "{}".into(),
            weights_sha256: "00".repeat(32),
            weights: b"other".to_vec(),
            parent_version: POLICY.into(),
            ..Default::default()
        })
        .await
        .expect_err("hash mismatch");
    assert_eq!(bad.code(), Code::InvalidArgument);
    assert_eq!(h.count("policies").await, 1);
    h.stop().await;
}

#[tokio::test]
async fn dataset_references_are_resolved_on_the_real_lyft_sample() {
    let sample = drfsearch_sim::testdata::require_lyft_sample();
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = drfsearch_coordinator::Config {
        dataset_roots: vec![sample.clone()],
        ..test_config()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, None).await;
    let dataset = |start_frame| pb::SceneInput {
        source: Some(pb::scene_input::Source::Dataset(pb::DatasetSceneRef {
            dataset_path: sample.display().to_string(),
            scene_index: 0,
            start_frame,
        })),
        ..Default::default()
    };
    let req = pb::SubmitBatchRequest {
        scenes: vec![dataset(0)],
        settings: Some(pb::SearchSettings {
            agents: 2,
            steps: 20,
            allow_fewer: true,
            ..Default::default()
        }),
        policy_version: POLICY.into(),
        ..Default::default()
    };
    let b = h
        .search
        .submit_batch(req.clone())
        .await
        .expect("submit")
        .into_inner();
    let got = h
        .search
        .get_batch(pb::GetBatchRequest {
            batch_id: b.batch_id,
        })
        .await
        .expect("get")
        .into_inner();
    let s = &got.scenes[0];
    // Stored canonical: the trainer reads the same dataset at that path.
    let canonical = sample.canonicalize().expect("canonical sample path");
    assert_eq!(s.dataset_path, canonical.display().to_string());
    assert_eq!(s.total_combinations, 1 << s.agent_track_ids.len());
    let w = h.register().await;
    let lease = poll(&mut h.work, &w, 1).await.remove(0);
    let scenario = lease_window(&lease).expect("the window in the lease");
    assert_eq!(scenario.steps, 20);
    assert!(scenario.frames.len() > 20);
    // A window past the end of the scene is rejected on its start frame.
    let mut bad = req;
    bad.scenes = vec![dataset(1_000_000)];
    let err = h.search.submit_batch(bad).await.expect_err("out of scene");
    let fields: Vec<String> = err
        .get_details_bad_request()
        .map(|b| b.field_violations.into_iter().map(|f| f.field).collect())
        .unwrap_or_default();
    assert_eq!(fields, ["scenes[0].dataset.start_frame"]);
    h.stop().await;
}

/// A shard of 64 combinations is stored as one `shard_results` row that the
/// `combination_results` view shows as 64: every combination once, the scene's count
/// recounted to the total, the scene completed exactly once, and a second report of it
/// changes nothing.
#[tokio::test]
async fn a_shard_is_one_row_that_the_view_shows_once_per_combination() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = drfsearch_coordinator::Config {
        shard_size: Some(64),
        ..test_config()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, None).await;
    // The inline scene's cars are 10 m apart: six of them need a radius beyond 60 m.
    let mut req = request(1, 6, "");
    if let Some(s) = req.settings.as_mut() {
        s.radius_m = 80.0;
    }
    let b = h
        .search
        .submit_batch(req)
        .await
        .expect("submit")
        .into_inner();
    let w = h.register().await;
    let leases = poll(&mut h.work, &w, 4).await;
    assert_eq!(leases.len(), 1, "one shard of 64 combinations");
    let l = &leases[0];
    assert_eq!((l.combination_start, l.combination_end), (0, 64));
    let r = complete(&mut h.work, &w, l).await;
    assert!(!r.duplicate && !r.discarded);
    assert_eq!(h.count("shard_results").await, 1);
    assert_eq!(h.count("combination_results").await, 64);
    let (status, done): (String, i64) =
        sqlx::query_as("SELECT status, done_combinations FROM scenes")
            .fetch_one(h.coordinator.store.pool())
            .await
            .expect("scene");
    assert_eq!((status.as_str(), done), ("complete", 64));
    let again = complete(&mut h.work, &w, l).await;
    assert!(again.duplicate, "a second report changes nothing");
    assert_eq!(h.count("shard_results").await, 1);
    assert_eq!(h.count("combination_results").await, 64);
    assert_eq!(h.count("critical_picks").await, 1);
    assert_eq!(h.count("augmentation_jobs").await, 1);
    let got = h
        .search
        .get_batch(pb::GetBatchRequest {
            batch_id: b.batch_id.clone(),
        })
        .await
        .expect("get")
        .into_inner();
    let critical = got.scenes[0].critical.as_ref().expect("critical pick");
    assert_eq!((critical.index, critical.cost), (4, 96.0));
    h.stop().await;
}

/// Runs one batch of a scene at M = 4 (16 combinations, shards of 2) to the end with fake
/// results and returns its results, series included where stored.
async fn results_of_a_batch(
    h: &mut Harness,
    keep_series: Option<u32>,
) -> Vec<pb::CombinationResult> {
    let mut r = request(1, 4, "");
    if let Some(settings) = &mut r.settings {
        settings.keep_series = keep_series;
    }
    let b = h.search.submit_batch(r).await.expect("submit").into_inner();
    let w = h.register().await;
    loop {
        let leases = poll(&mut h.work, &w, 4).await;
        if leases.is_empty() {
            break;
        }
        for l in &leases {
            complete(&mut h.work, &w, l).await;
        }
    }
    let got = h
        .search
        .get_batch(pb::GetBatchRequest {
            batch_id: b.batch_id.clone(),
        })
        .await
        .expect("get")
        .into_inner();
    assert_eq!(
        got.settings.as_ref().and_then(|s| s.keep_series),
        keep_series,
        "GetBatch states the setting"
    );
    h.search
        .get_scene_results(pb::GetSceneResultsRequest {
            scene_id: b.scene_ids[0].clone(),
            start_index: 0,
            limit: 100,
            omit_series: false,
        })
        .await
        .expect("results")
        .into_inner()
        .results
}

#[tokio::test]
async fn keep_series_stores_the_series_of_the_most_critical_combinations_only() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), test_config(), None).await;
    let all = results_of_a_batch(&mut h, None).await;
    assert_eq!(all.len(), 16);
    assert!(
        all.iter().all(|r| r
            .metrics
            .as_ref()
            .is_some_and(|m| m.displacement_error.len() == 11)),
        "by default every combination keeps its series"
    );
    // fake_cost: 96 at 4, 9, 14 (the three most critical, ties to the lowest index), then 97
    // at 3, 8, 13.
    for (k, kept) in [(1, vec![4]), (3, vec![4, 9, 14]), (4, vec![3, 4, 9, 14])] {
        let some = results_of_a_batch(&mut h, Some(k)).await;
        assert_eq!(some.len(), all.len());
        for (a, s) in all.iter().zip(&some) {
            let keeps = kept.contains(&a.index);
            let mut expected = a.clone();
            if !keeps && let Some(m) = &mut expected.metrics {
                m.displacement_error.clear();
                m.distance_to_reference.clear();
                m.speed_difference.clear();
                m.ego_risk.clear();
            }
            assert_eq!(s, &expected, "k = {k}, combination {}", a.index);
        }
    }
    // Each shard's kept series are its row's `series_pb` (ShardColumns with only `series`).
    let rows: Vec<Option<Vec<u8>>> = sqlx::query_scalar("SELECT series_pb FROM shard_results")
        .fetch_all(h.coordinator.store.pool())
        .await
        .expect("series");
    let stored: usize = rows
        .iter()
        .flatten()
        .map(|b| {
            <pb::ShardColumns as prost::Message>::decode(b.as_slice())
                .expect("ShardColumns")
                .series
                .len()
        })
        .sum();
    assert_eq!(
        stored,
        16 + 1 + 3 + 4,
        "the dropped series are gone from the database"
    );
    h.stop().await;
}
