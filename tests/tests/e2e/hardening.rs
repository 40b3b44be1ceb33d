//! Hostile input over real gRPC on loopback against a real SQLite file: every request's cost is
//! bounded before work starts, and no request crashes the coordinator or destroys its data.
//!
//! - a frame of hundreds of thousands of empty agents (two bytes each on the wire) is refused
//!   with an error of a few kilobytes: its first violations and a count, not one per agent;
//! - the per-scene and per-batch limits (frames, agents per frame, combinations) are enforced
//!   before anything is decoded or written;
//! - a backup whose output is the live database, its WAL, a hard link to it or another live
//!   database is refused, and the database keeps serving with every row.

use drfsearch_coordinator::Config;
use drfsearch_coordinator::store::backup::backup;
use drfsearch_proto::v1 as pb;
use sha2::Digest;
use tonic::Code;
use tonic_types::StatusExt;

use super::coordinator_grpc::support::*;

/// A batch of one inline scene of `frames` frames whose first frame also holds `empty` agents
/// with every field unset (two bytes each on the wire: each has zero length and width, two
/// violations).
fn hostile_request(frames: usize, empty: usize) -> pb::SubmitBatchRequest {
    let mut req = request(1, 2, "");
    let Some(pb::scene_input::Source::Inline(sc)) = &mut req.scenes[0].source else {
        unreachable!("request() makes inline scenes");
    };
    sc.frames.truncate(frames);
    sc.frames[0]
        .agents
        .extend(std::iter::repeat_n(pb::AgentState::default(), empty));
    req
}

/// The error of a refused request, whole: code, message and details stay small.
fn assert_small_error(s: &tonic::Status, field: &str) {
    assert_eq!(s.code(), Code::InvalidArgument, "{}", s.message());
    assert!(
        s.message().len() <= 2048,
        "a {} byte message",
        s.message().len()
    );
    assert!(
        s.details().len() <= 9000,
        "{} bytes of details",
        s.details().len()
    );
    let fields: Vec<String> = s
        .get_details_bad_request()
        .expect("field violations")
        .field_violations
        .into_iter()
        .map(|f| f.field)
        .collect();
    assert!(
        fields.iter().any(|f| f.starts_with(field)),
        "{field} not in {fields:?}"
    );
}

#[tokio::test]
async fn a_frame_of_many_empty_agents_gets_a_small_error_and_the_coordinator_serves_on() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Per-frame limit raised out of the way: the violations themselves must stay bounded.
    let cfg = Config {
        max_agents_per_frame: 1_000_000,
        ..test_config()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, None).await;
    // 300 000 agents: 0.6 MB on the wire, 600 000 violations.
    let e = h
        .search
        .submit_batch(hostile_request(14, 300_000))
        .await
        .expect_err("refused");
    assert_small_error(&e, "scenes[0].inline.frames[0].agents[");
    assert!(
        e.message()
            .starts_with("invalid request: 600000 problems, the first 100: "),
        "{}",
        e.message()
    );
    assert_eq!(h.count("batches").await, 0);
    // Still serving: a good batch goes in.
    h.search
        .submit_batch(request(1, 2, ""))
        .await
        .expect("a good batch after the hostile one");
    h.stop().await;
}

#[tokio::test]
async fn frames_agents_and_combinations_are_limited_before_anything_is_written() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = Config {
        max_frames_per_scene: 20,
        max_agents_per_frame: 50,
        max_combinations_per_batch: 16,
        ..test_config()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, None).await;
    // The default limit: a frame of 100 000 agents is refused by its count alone.
    let e = h
        .search
        .submit_batch(hostile_request(14, 100_000))
        .await
        .expect_err("agents per frame");
    assert_small_error(&e, "scenes[0].inline.frames[0].agents");
    assert!(e.message().contains("per frame"), "{}", e.message());
    let mut long = request(1, 2, "");
    if let Some(pb::scene_input::Source::Inline(sc)) = &mut long.scenes[0].source {
        let extra = sc.frames[0].clone();
        sc.frames.extend(std::iter::repeat_n(extra, 30));
    }
    let e = h.search.submit_batch(long).await.expect_err("frames");
    assert_small_error(&e, "scenes[0].inline.frames");
    assert!(e.message().contains("per scene"), "{}", e.message());
    // 5 scenes of M = 2: 20 combinations, above the 16 of a batch.
    let e = h
        .search
        .submit_batch(request(5, 2, ""))
        .await
        .expect_err("combinations");
    assert_small_error(&e, "scenes[4]");
    assert!(e.message().contains("combinations"), "{}", e.message());
    assert_eq!(h.count("batches").await, 0);
    assert_eq!(h.count("shards").await, 0);
    h.search
        .submit_batch(request(4, 2, ""))
        .await
        .expect("16 combinations fit");
    h.stop().await;
}

#[tokio::test]
async fn a_backup_never_replaces_the_live_database_or_its_files() {
    let dir = tempfile::tempdir().expect("tempdir");
    let db = dir.path().join("r.db");
    let mut h = start(&db, test_config(), None).await;
    h.search
        .submit_batch(request(2, 2, "backup-target"))
        .await
        .expect("submit");
    let w = h.register().await;
    for l in poll(&mut h.work, &w, 2).await {
        complete(&mut h.work, &w, &l).await;
    }
    let results = h.count("combination_results").await;
    assert!(results > 0);
    let wal = dir.path().join("r.db-wal");
    assert!(wal.exists(), "the coordinator writes through its WAL");
    let link = dir.path().join("hard-link.db");
    std::fs::hard_link(&db, &link).expect("hard link");
    // Another live database: a WAL beside it.
    let other = dir.path().join("other.db");
    std::fs::write(&other, b"").expect("other");
    std::fs::write(dir.path().join("other.db-wal"), b"").expect("other wal");
    let same_via_dots = dir.path().join("sub/../r.db");
    std::fs::create_dir(dir.path().join("sub")).expect("sub");
    for out in [
        &db,
        &wal,
        &dir.path().join("r.db-shm"),
        &link,
        &other,
        &same_via_dots,
    ] {
        let e = backup(&db, out).await.expect_err("refused");
        assert!(e.to_string().contains("refusing"), "{}: {e}", out.display());
    }
    // Nothing temporary was left, and the database serves on with every row.
    let left: Vec<String> = std::fs::read_dir(dir.path())
        .expect("list")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("partial"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    for l in poll(&mut h.work, &w, 8).await {
        complete(&mut h.work, &w, &l).await;
    }
    let after = h.count("combination_results").await;
    assert!(after > results, "{after} results after {results}");
    h.stop().await;
    // After a restart on the same file every row is there.
    let h = start(&db, test_config(), None).await;
    assert_eq!(h.count("combination_results").await, after);
    h.stop().await;
}

/// A window of about `bytes` bytes: 14 frames of as many cars as it takes.
fn big_scene(bytes: usize) -> pb::SceneInput {
    inline_scene(bytes / (14 * 60), 14, 10)
}

#[tokio::test]
async fn a_poll_response_stays_within_the_message_limit_and_sends_each_window_once() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = Config {
        max_message_bytes: 1 << 20,
        max_scene_bytes: 256 << 10,
        policy_chunk_bytes: 256 << 10,
        max_agents_per_frame: 10_000,
        shard_size: Some(1),
        max_agents: 3,
        ..test_config()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, None).await;
    // Two batches: one of 8 shards of one 250 kB scene, one of 4 scenes of 250 kB (2 shards
    // each at M = 1). On their own, 16 leases carrying their windows make 4 MB; each window
    // once, the five windows still make 1.25 MB, over the 1 MiB limit: only the byte budget
    // keeps a poll of 16 free slots inside it.
    let window = big_scene(290_000);
    let Some(pb::scene_input::Source::Inline(sc)) = &window.source else {
        unreachable!("inline");
    };
    let bytes = prost::Message::encoded_len(sc);
    assert!(
        (240_000..=256 << 10).contains(&bytes),
        "a {bytes} byte window"
    );
    let mut one = request(1, 3, "");
    one.scenes[0] = window.clone();
    h.search.submit_batch(one).await.expect("one big scene");
    let mut four = request(4, 1, "");
    for s in &mut four.scenes {
        *s = window.clone();
    }
    h.search.submit_batch(four).await.expect("four big scenes");
    let w = h.register().await;
    let mut seen = Vec::new();
    for _ in 0..20 {
        let r = h
            .work
            .poll_work(pb::PollWorkRequest {
                worker_id: w.id.clone(),
                worker_secret: w.secret.clone(),
                free_slots: 16,
                windows_once: true,
                ..Default::default()
            })
            .await
            .expect("a poll always fits its response")
            .into_inner();
        if r.leases.is_empty() {
            break;
        }
        let mut windows = std::collections::HashSet::new();
        for l in &r.leases {
            assert_eq!(l.attempt, 1, "a lease handed back is not an attempt");
            if l.scenario.is_some() {
                assert!(
                    windows.insert(l.scene_id.clone()),
                    "a window twice in one response"
                );
            }
        }
        for l in &r.leases {
            complete(&mut h.work, &w, l).await;
        }
        seen.extend(r.leases.into_iter().map(|l| l.shard_id));
    }
    seen.sort();
    seen.dedup();
    assert_eq!(seen.len(), 16, "every shard leased once");
    assert_eq!(
        h.count("batches WHERE status = 'succeeded'").await,
        2,
        "both batches finish"
    );
    h.stop().await;
}

#[tokio::test]
async fn a_worker_id_without_its_secret_changes_nothing_and_results_are_checked() {
    let dir = tempfile::tempdir().expect("tempdir");
    let clock = drfsearch_coordinator::clock::ManualClock::new(1_000_000);
    let cfg = Config {
        lease_duration: std::time::Duration::from_secs(10),
        ..test_config()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, Some(clock.clone())).await;
    let b = h
        .search
        .submit_batch(request(1, 1, ""))
        .await
        .expect("submit")
        .into_inner();
    let owner = h.register().await;
    let other = h.register().await;
    let lease = poll(&mut h.work, &owner, 1).await.remove(0);
    // Another worker's token and secret with the owner's id: refused, nothing changes.
    for secret in [other.secret.clone(), String::new()] {
        let forged = Worker {
            id: owner.id.clone(),
            secret,
        };
        let e = h
            .work
            .complete_shard(pb::CompleteShardRequest {
                worker_id: forged.id.clone(),
                worker_secret: forged.secret.clone(),
                shard_id: lease.shard_id.clone(),
                attempt: lease.attempt,
                outcome: Some(pb::complete_shard_request::Outcome::Failure(
                    pb::ShardFailure {
                        retryable: false,
                        reason: "forged".into(),
                    },
                )),
            })
            .await
            .expect_err("forged");
        assert_eq!(e.code(), Code::Unauthenticated, "{}", e.message());
        let e = h
            .work
            .poll_work(pb::PollWorkRequest {
                worker_id: forged.id.clone(),
                worker_secret: forged.secret.clone(),
                active_shard_ids: vec![lease.shard_id.clone()],
                ..Default::default()
            })
            .await
            .expect_err("forged poll");
        assert_eq!(e.code(), Code::Unauthenticated);
    }
    assert_eq!(h.count("shards WHERE status = 'leased'").await, 1);
    // Results that do not add up are refused, naming the field.
    let mut bad = fake_results(&lease);
    bad.results[0].cost = -1e300;
    let mut wrong_steps = fake_results(&lease);
    if let Some(m) = &mut wrong_steps.results[1].metrics {
        m.steps += 1;
        m.displacement_error.push(0.5);
    }
    // Work beyond the shard's combinations x steps would inflate the batch's progress.
    let mut inflated = fake_results(&lease);
    inflated.stats = Some(pb::UnrollStats {
        combination_steps: u64::MAX,
        ..Default::default()
    });
    for (results, field) in [
        (bad, "results.results[0].cost"),
        (wrong_steps, "results.results[1].metrics.steps"),
        (inflated, "results.stats.combination_steps"),
    ] {
        let e = h
            .work
            .complete_shard(pb::CompleteShardRequest {
                worker_id: owner.id.clone(),
                worker_secret: owner.secret.clone(),
                shard_id: lease.shard_id.clone(),
                attempt: lease.attempt,
                outcome: Some(pb::complete_shard_request::Outcome::Results(results)),
            })
            .await
            .expect_err("refused");
        assert_small_error(&e, field);
    }
    assert_eq!(h.count("combination_results").await, 0);
    // The lease expires: what the client reads names no worker.
    clock.advance(std::time::Duration::from_secs(11));
    drfsearch_coordinator::reaper::reap_once(&h.coordinator)
        .await
        .expect("reap");
    let errors: Vec<Option<String>> = sqlx::query_scalar("SELECT last_error FROM shards")
        .fetch_all(h.coordinator.store.pool())
        .await
        .expect("errors");
    assert!(
        errors.iter().flatten().any(|e| e.contains("expired")),
        "{errors:?}"
    );
    let batch = format!(
        "{:?}",
        h.search
            .get_batch(pb::GetBatchRequest {
                batch_id: b.batch_id,
            })
            .await
            .expect("get")
            .into_inner()
    );
    for e in errors.iter().flatten() {
        assert!(!e.contains(&owner.id), "{e}");
    }
    assert!(!batch.contains(&owner.id), "{batch}");
    h.stop().await;
}

#[tokio::test]
async fn policy_names_lineage_and_listings_are_bounded() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), test_config(), None).await;
    let weights = b"some other weights".to_vec();
    let sha = hex::encode(sha2::Sha256::digest(&weights));
    let publish = |version: &str, manifest: String, parent: &str| pb::PublishPolicyRequest {
        version: version.into(),
        manifest_json: manifest,
        weights_sha256: sha.clone(),
        weights: weights.clone(),
        parent_version: parent.into(),
        ..Default::default()
    };
    // A manifest over 64 KiB.
    let big = format!(r#"{{"pad":"{}"}}"#, "x".repeat(100 << 10));
    let e = h
        .work
        .publish_policy(publish(&format!("il-{}", &sha[..16]), big, ""))
        .await
        .expect_err("big manifest");
    assert_small_error(&e, "manifest_json");
    // A checkpoint's name for other weights: squatting.
    let e = h
        .work
        .publish_policy(publish("il-0123456789abcdef", "{}".into(), ""))
        .await
        .expect_err("squatting");
    assert_small_error(&e, "version");
    assert!(e.message().contains(&sha[..16]), "{}", e.message());
    // The name of these weights is fine.
    h.work
        .publish_policy(publish(&format!("il-{}", &sha[..16]), "{}".into(), ""))
        .await
        .expect("published");
    // Listing pages leave manifests out unless asked, and page.
    let first = h
        .search
        .list_policies(pb::ListPoliciesRequest {
            page_size: 1,
            ..Default::default()
        })
        .await
        .expect("list")
        .into_inner();
    assert_eq!(first.policies.len(), 1);
    assert!(first.policies[0].manifest_json.is_empty());
    assert!(!first.next_page_token.is_empty());
    let second = h
        .search
        .list_policies(pb::ListPoliciesRequest {
            page_size: 1,
            page_token: first.next_page_token,
            with_manifests: true,
        })
        .await
        .expect("page 2")
        .into_inner();
    assert_eq!(second.policies.len(), 1);
    assert_ne!(second.policies[0].version, first.policies[0].version);
    assert_eq!(second.policies[0].manifest_json, "{}");
    h.stop().await;
}

#[tokio::test]
async fn a_reachable_coordinator_without_tokens_refuses_to_start_and_garbage_is_invalid() {
    let dir = tempfile::tempdir().expect("tempdir");
    let c = open(&dir.path().join("r.db"), test_config(), None).await;
    // Any address that is not loopback: 0.0.0.0 on an ephemeral port.
    let listener = tokio::net::TcpListener::bind("0.0.0.0:0")
        .await
        .expect("bind");
    let e = drfsearch_coordinator::serve_with(
        listener,
        c.clone(),
        drfsearch_coordinator::ServeOptions::default(),
        tokio_util::sync::CancellationToken::new(),
    )
    .await
    .expect_err("refused");
    assert!(e.to_string().contains("--insecure"), "{e}");
    c.store.close().await;
    // Bytes that are not a SubmitBatchRequest: InvalidArgument, not Internal.
    let h = start(&dir.path().join("g.db"), test_config(), None).await;
    let mut grpc = tonic::client::Grpc::new(h.channel.clone());
    grpc.ready().await.expect("ready");
    let e = grpc
        .unary::<Vec<u8>, Vec<u8>, _>(
            tonic::Request::new(vec![0x0a, 0x7f, 0x01]),
            "/drfsearch.v1.SearchService/SubmitBatch"
                .parse()
                .expect("path"),
            RawCodec,
        )
        .await
        .expect_err("garbage");
    assert_eq!(e.code(), Code::InvalidArgument, "{}", e.message());
    h.stop().await;
}

/// Sends and receives raw bytes (a client sending what no generated stub would).
#[derive(Debug, Clone, Copy, Default)]
struct RawCodec;

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawCodec;
    type Decoder = RawCodec;
    fn encoder(&mut self) -> Self::Encoder {
        RawCodec
    }
    fn decoder(&mut self) -> Self::Decoder {
        RawCodec
    }
}

impl tonic::codec::Encoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(
        &mut self,
        item: Vec<u8>,
        buf: &mut tonic::codec::EncodeBuf<'_>,
    ) -> Result<(), Self::Error> {
        bytes::BufMut::put_slice(buf, &item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(
        &mut self,
        buf: &mut tonic::codec::DecodeBuf<'_>,
    ) -> Result<Option<Vec<u8>>, Self::Error> {
        let n = bytes::Buf::remaining(buf);
        Ok(Some(bytes::Buf::copy_to_bytes(buf, n).to_vec()))
    }
}

/// The load check: 20 clients, each on a connection of its own, sending the hostile requests
/// above (a frame of 300 000 empty agents, over-limit batches, cancelling finished batches,
/// garbage bytes) while 8 workers, each on its own connection, complete a batch of
/// `DRFSEARCH_LOAD_SCENES` scenes (default 2 048) at M = 5 in shards of 2 combinations (16
/// shards a scene: 32 768 leases and reports by default, 76-84 s in release on a 2-core AMD
/// EPYC, about 2 000 hostile requests landing meanwhile): the batch finishes, no hostile request creates a batch, every result is stored
/// once, and PollWork's 99th percentile stays under 50 ms. Ignored in the normal suite (a load
/// test); run it on an otherwise idle machine with
/// `cargo test --release -p drfsearch-tests --test e2e hostile_clients -- --ignored --nocapture`
/// (`DRFSEARCH_LOAD_SCENES=64` for a quick run).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "load check: run by hand (see the doc comment)"]
async fn hostile_clients_do_not_hold_back_workers() {
    use std::sync::Arc;
    use std::time::{Duration, Instant};
    let dir = tempfile::tempdir().expect("tempdir");
    let scenes: usize = std::env::var("DRFSEARCH_LOAD_SCENES").map_or(2048, |v| {
        v.parse()
            .expect("DRFSEARCH_LOAD_SCENES: a number of scenes")
    });
    let combinations = scenes as i64 * 32;
    // The hostile over-limit batch (2 000 scenes at M = 6) stays over the limit.
    assert!(combinations < 2_000 * 64, "at most 3 999 scenes");
    let cfg = Config {
        max_agents: 6,
        shard_size: Some(2),
        max_agents_per_frame: 1_000_000,
        max_combinations_per_batch: combinations as u64,
        ..test_config()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, None).await;
    let done_batch = h
        .search
        .submit_batch(request(1, 1, "finished"))
        .await
        .expect("small")
        .into_inner();
    h.search
        .cancel_batch(pb::CancelBatchRequest {
            batch_id: done_batch.batch_id.clone(),
        })
        .await
        .expect("cancel");
    let b = h
        .search
        .submit_batch(request(scenes, 5, "real"))
        .await
        .expect("batch")
        .into_inner();
    // Each hostile client encodes its requests once and sends the bytes again and again over a
    // connection of its own (as separate client processes would): what is measured is the
    // coordinator's work, not this process building messages on the runtime it shares.
    use prost::Message;
    let hostile: Arc<[(&str, Vec<u8>)]> = Arc::from(vec![
        ("SubmitBatch", hostile_request(14, 300_000).encode_to_vec()),
        ("SubmitBatch", request(2_000, 6, "").encode_to_vec()),
        (
            "CancelBatch",
            pb::CancelBatchRequest {
                batch_id: done_batch.batch_id.clone(),
            }
            .encode_to_vec(),
        ),
        ("SubmitBatch", vec![0x0a, 0x7f, 0x01]),
    ]);
    let stop = tokio_util::sync::CancellationToken::new();
    let mut clients = Vec::new();
    for i in 0..20 {
        let channel = connect(h.addr).await;
        let stop = stop.clone();
        let hostile = hostile.clone();
        clients.push(tokio::spawn(async move {
            let mut grpc = tonic::client::Grpc::new(channel).max_decoding_message_size(64 << 20);
            let mut sent = 0u64;
            while !stop.is_cancelled() {
                let (method, body) = &hostile[(i + sent as usize) % hostile.len()];
                if grpc.ready().await.is_ok() {
                    let _ = grpc
                        .unary::<Vec<u8>, Vec<u8>, _>(
                            tonic::Request::new(body.clone()),
                            format!("/drfsearch.v1.SearchService/{method}")
                                .parse()
                                .expect("path"),
                            RawCodec,
                        )
                        .await;
                }
                sent += 1;
            }
            sent
        }));
    }
    let mut workers = Vec::new();
    for _ in 0..8 {
        let w = h.register().await;
        let mut work = pb::work_service_client::WorkServiceClient::new(connect(h.addr).await)
            .max_decoding_message_size(64 << 20);
        let stop = stop.clone();
        workers.push(tokio::spawn(async move {
            let mut latencies = Vec::new();
            while !stop.is_cancelled() {
                let t = Instant::now();
                let leases = poll(&mut work, &w, 2).await;
                latencies.push(t.elapsed());
                if leases.is_empty() {
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
                for l in &leases {
                    complete(&mut work, &w, l).await;
                }
            }
            latencies
        }));
    }
    let started = Instant::now();
    loop {
        let s = h
            .search
            .get_batch(pb::GetBatchRequest {
                batch_id: b.batch_id.clone(),
            })
            .await
            .expect("get")
            .into_inner();
        if s.batch
            .as_ref()
            .is_some_and(|x| x.status == pb::BatchStatus::Succeeded as i32)
        {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(1800),
            "the batch did not finish"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let wall = started.elapsed();
    stop.cancel();
    let mut sent = 0;
    for c in clients {
        sent += c.await.expect("client");
    }
    let mut latencies: Vec<Duration> = Vec::new();
    for w in workers {
        latencies.extend(w.await.expect("worker"));
    }
    latencies.sort();
    let p = |q: f64| latencies[((latencies.len() as f64 - 1.0) * q) as usize];
    let results = h.count("combination_results").await;
    let picks = h.count("critical_picks").await;
    println!(
        "batch of {combinations} combinations ({scenes} scenes, {} shards) in {wall:.2?} with \
         {sent} hostile requests; PollWork p50 {:.1?} p99 {:.1?} max {:.1?} over {} polls; \
         {results} results, {picks} critical picks",
        combinations / 2,
        p(0.5),
        p(0.99),
        latencies.last().copied().unwrap_or_default(),
        latencies.len()
    );
    assert_eq!(results, combinations, "every result stored once");
    assert_eq!(picks, scenes as i64, "every scene complete");
    assert_eq!(
        h.count("batches").await,
        2,
        "no hostile request created a batch"
    );
    assert!(
        p(0.99) < Duration::from_millis(50),
        "PollWork p99 {:?}",
        p(0.99)
    );
    h.stop().await;
}

/// The bytes of a SubmitBatchRequest of about `bytes` bytes whose one inline scene has a frame
/// of empty agents (two bytes each), encoded by hand so that the client never holds the
/// decoded message (it would take some seventy bytes per agent).
fn hostile_bytes(bytes: usize) -> Vec<u8> {
    use prost::Message;
    use prost::encoding::{WireType, encode_key, encode_varint};
    let mut base = request(1, 2, "");
    let Some(pb::scene_input::Source::Inline(mut scenario)) = base.scenes.remove(0).source else {
        unreachable!("inline");
    };
    let mut frame = scenario.frames.pop().expect("a frame").encode_to_vec();
    let agents = bytes.saturating_sub(4096) / 2;
    frame.reserve(agents * 2);
    for _ in 0..agents {
        frame.extend_from_slice(&[0x2a, 0x00]);
    }
    let delimited = |field: u32, body: &[u8], out: &mut Vec<u8>| {
        encode_key(field, WireType::LengthDelimited, out);
        encode_varint(body.len() as u64, out);
        out.extend_from_slice(body);
    };
    let mut sc = scenario.encode_to_vec();
    delimited(4, &frame, &mut sc);
    drop(frame);
    let mut scene = Vec::with_capacity(sc.len() + 16);
    delimited(2, &sc, &mut scene);
    drop(sc);
    let mut out = base.encode_to_vec();
    delimited(1, &scene, &mut out);
    out
}

/// Sends `body` as a SubmitBatchRequest's bytes, whatever its size, and returns the refusal.
async fn submit_bytes(channel: &drfsearch_proto::client::Channel, body: Vec<u8>) -> tonic::Status {
    let mut grpc = tonic::client::Grpc::new(channel.clone())
        .max_encoding_message_size(usize::MAX)
        .max_decoding_message_size(usize::MAX);
    grpc.ready().await.expect("ready");
    grpc.unary::<Vec<u8>, Vec<u8>, _>(
        tonic::Request::new(body),
        "/drfsearch.v1.SearchService/SubmitBatch"
            .parse()
            .expect("path"),
        RawCodec,
    )
    .await
    .expect_err("refused")
}

/// This process's resident set now and at its peak since the last reset (bytes).
fn rss() -> (u64, u64) {
    let status = std::fs::read_to_string("/proc/self/status").expect("status");
    let kb = |key: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(key))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
            .expect(key)
            * 1024
    };
    (kb("VmRSS:"), kb("VmHWM:"))
}

/// The memory probes: the coordinator's peak resident memory while it refuses a 1, 8 and
/// 64 MiB hostile SubmitBatch (a frame of empty agents), measured in this process (the
/// coordinator is served in process; the client's copies of the request, about twice its size,
/// count too). Ignored in the normal suite; run with
/// `cargo test --release -p drfsearch-tests --test e2e memory_probe -- --ignored --nocapture`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "memory probe: run by hand (see the doc comment)"]
async fn memory_probe_of_hostile_requests() {
    let dir = tempfile::tempdir().expect("tempdir");
    let h = start(&dir.path().join("r.db"), test_config(), None).await;
    for mib in [1usize, 8, 64] {
        let body = hostile_bytes((mib << 20) - (64 << 10));
        let len = body.len();
        // Resets VmHWM to the current resident set (Linux).
        std::fs::write("/proc/self/clear_refs", "5").expect("clear_refs");
        let (before, _) = rss();
        let e = submit_bytes(&h.channel, body).await;
        let (_, peak) = rss();
        println!(
            "{mib:>2} MiB request ({len} bytes, {} agents): {:?} in {} bytes; peak RSS growth {:.1} MiB",
            len / 2,
            e.code(),
            e.message().len(),
            (peak.saturating_sub(before)) as f64 / (1 << 20) as f64
        );
        assert_eq!(e.code(), Code::InvalidArgument, "{}", e.message());
        assert!(e.message().len() <= 2048);
    }
    h.stop().await;
}

#[tokio::test]
async fn a_client_over_its_call_budget_is_told_to_slow_down_and_workers_are_not() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = start_server(
        &dir.path().join("r.db"),
        test_config(),
        None,
        drfsearch_coordinator::ServeOptions {
            client_limits: drfsearch_coordinator::limits::ClientLimits {
                concurrent: 4,
                per_second: 0.0,
                burst: 3.0,
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .await;
    let channel = drfsearch_proto::client::without_token(
        tonic::transport::Channel::from_shared(format!("http://{}", s.addr))
            .expect("uri")
            .connect()
            .await
            .expect("connect"),
    );
    let mut search =
        drfsearch_proto::v1::search_service_client::SearchServiceClient::new(channel.clone());
    let mut work = drfsearch_proto::v1::work_service_client::WorkServiceClient::new(channel);
    let b = search
        .submit_batch(request(1, 1, ""))
        .await
        .expect("1st")
        .into_inner();
    for _ in 0..2 {
        search
            .get_batch(pb::GetBatchRequest {
                batch_id: b.batch_id.clone(),
            })
            .await
            .expect("within the burst");
    }
    let e = search
        .get_batch(pb::GetBatchRequest {
            batch_id: b.batch_id.clone(),
        })
        .await
        .expect_err("over the budget");
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    // Workers are not limited by clients' budgets: the batch still completes.
    let w = Worker::of(
        work.register_worker(pb::RegisterWorkerRequest {
            protocol_version: drfsearch_proto::PROTOCOL_VERSION,
            role: pb::WorkerRole::Search as i32,
            capacity: 1,
            name: "w".into(),
        })
        .await
        .expect("register")
        .into_inner(),
    );
    for l in poll(&mut work, &w, 4).await {
        complete(&mut work, &w, &l).await;
    }
    let done: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM batches WHERE status = 'succeeded'")
        .fetch_one(s.coordinator.store.pool())
        .await
        .expect("count");
    assert_eq!(done, 1);
    s.stop().await;
}

/// `hostile_bytes(bytes)` followed by an unknown field of group wire type (field 1000, start
/// and end group): prost skips it, so the message decodes exactly as without it.
fn hostile_bytes_with_a_group(bytes: usize) -> Vec<u8> {
    use prost::encoding::{WireType, encode_key};
    let mut out = hostile_bytes(bytes);
    encode_key(1000, WireType::StartGroup, &mut out);
    encode_key(1000, WireType::EndGroup, &mut out);
    out
}

/// A SubmitBatch of 4.5 million empty agents (9 MB, inside the 64 MiB message limit) is
/// refused by counting them on the wire, before prost decodes them into some 300 MB; decoded,
/// they would be refused later by the per-frame limit, which says so in other words. An unknown
/// field of group wire type, which prost skips, does not get the request past the count.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn agents_beyond_the_request_limit_are_refused_before_decoding() {
    let dir = tempfile::tempdir().expect("tempdir");
    let h = start(&dir.path().join("r.db"), test_config(), None).await;
    let agents = drfsearch_proto::codec::MAX_REQUEST_AGENTS as usize + 500_000;
    for (what, body) in [
        ("plain", hostile_bytes(agents * 2 + 4096)),
        (
            "with a group",
            hostile_bytes_with_a_group(agents * 2 + 4096),
        ),
    ] {
        let e = submit_bytes(&h.channel, body).await;
        assert_eq!(e.code(), Code::InvalidArgument, "{what}: {}", e.message());
        let counted: usize = e
            .message()
            .strip_prefix("scenes[].inline.frames[].agents: ")
            .and_then(|m| m.split(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("{what}: {}", e.message()));
        assert!(counted >= agents, "{what}: {counted} counted");
        assert!(
            e.message().ends_with("(checked before decoding)"),
            "{what}: {}",
            e.message()
        );
    }
    assert_eq!(h.count("batches").await, 0);
    h.stop().await;
}

/// A CompleteShard of a million empty results (2 MB on the wire, hundreds of MB decoded) is
/// refused by counting them on the wire before prost decodes them, whoever sends it; decoded,
/// it would be refused later for naming no lease of its sender.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_report_of_a_million_empty_results_is_refused_before_decoding() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), test_config(), None).await;
    let w = h.register().await;
    let mut work = pb::work_service_client::WorkServiceClient::new(connect(h.addr).await)
        .max_encoding_message_size(64 << 20);
    let n = drfsearch_proto::codec::MAX_REPORT_MESSAGES as usize + 1;
    let e = work
        .complete_shard(pb::CompleteShardRequest {
            worker_id: w.id.clone(),
            worker_secret: w.secret.clone(),
            shard_id: "1".into(),
            attempt: 1,
            outcome: Some(pb::complete_shard_request::Outcome::Results(
                pb::ShardResults {
                    results: vec![pb::CombinationResult::default(); n],
                    ..Default::default()
                },
            )),
        })
        .await
        .expect_err("over the limit");
    assert_eq!(e.code(), Code::InvalidArgument, "{}", e.message());
    assert!(
        e.message().starts_with(&format!("results: {n} results"))
            && e.message().ends_with("(checked before decoding)"),
        "{}",
        e.message()
    );
    h.stop().await;
}

/// Requests whose refusal would name hundreds of thousands of fields or quote megabytes of
/// the request: every status the client gets, message and details, stays within the caps
/// (what one HTTP/2 trailer of 16 KiB holds once base64-encoded).
#[tokio::test]
async fn refusals_of_hostile_requests_stay_within_the_status_caps() {
    use drfsearch_coordinator::error::{MAX_STATUS_DETAILS_BYTES, MAX_STATUS_MESSAGE_BYTES};
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = Config {
        max_agents_per_frame: 1_000_000,
        ..test_config()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, None).await;
    let huge = "x".repeat(1 << 20);
    let mut quoted = request(3, 2, "");
    quoted.policy_version = format!("il-{huge}");
    quoted.label = huge.clone();
    quoted.idempotency_key = huge.clone();
    quoted.scenes.push(pb::SceneInput {
        source: Some(pb::scene_input::Source::Dataset(pb::DatasetSceneRef {
            dataset_path: format!("/{huge}/a.zarr"),
            ..Default::default()
        })),
        ..Default::default()
    });
    let refusals = [
        (
            "600 000 violations",
            h.search
                .submit_batch(hostile_request(14, 300_000))
                .await
                .expect_err("refused"),
        ),
        (
            "megabyte values",
            h.search.submit_batch(quoted).await.expect_err("refused"),
        ),
        (
            "a megabyte batch id",
            h.search
                .get_batch(pb::GetBatchRequest {
                    batch_id: huge.clone(),
                })
                .await
                .expect_err("refused"),
        ),
        (
            "a megabyte batch id to cancel",
            h.search
                .cancel_batch(pb::CancelBatchRequest {
                    batch_id: format!("b-{huge}"),
                })
                .await
                .expect_err("refused"),
        ),
    ];
    for (what, s) in refusals {
        // A status over what the transport carries would reach the client as another error
        // (a broken stream), not as the refusal.
        assert_eq!(s.code(), Code::InvalidArgument, "{what}: {s:?}");
        println!(
            "{what}: {:?}, message {} bytes, details {} bytes",
            s.code(),
            s.message().len(),
            s.details().len()
        );
        assert!(
            s.message().len() <= MAX_STATUS_MESSAGE_BYTES,
            "{what}: a {} byte message",
            s.message().len()
        );
        // The details repeat the message beside the field violations.
        assert!(
            s.details().len() <= MAX_STATUS_DETAILS_BYTES + MAX_STATUS_MESSAGE_BYTES + 128,
            "{what}: {} bytes of details",
            s.details().len()
        );
    }
    h.search
        .submit_batch(request(1, 2, ""))
        .await
        .expect("a good batch after the hostile ones");
    h.stop().await;
}
