//! A scene submitted by dataset reference is stored as that reference (the scene's row and the
//! SHA-256 of its window, no copy of the window) and leased with the same window, bit for bit,
//! as the same window sent inline; a dataset that changes or disappears after the submission
//! fails the scene with a message that says so instead of searching another window. Real gRPC
//! on loopback, a real SQLite file, a synthetic dataset under a dataset root.

use std::path::Path;

use drfsearch_coordinator::store::policies::sha256_hex;
use drfsearch_proto::convert::inline::inline_dataset_refs;
use drfsearch_proto::v1 as pb;
use drfsearch_sim::synth::{SynthConfig, generate};
use drfsearch_sim::zarr::{WriteOptions, write_dataset};
use tonic::Code;

use super::coordinator_grpc::support::*;

fn synth(path: &Path, seed: u64) {
    let contents = generate(&SynthConfig {
        num_scenes: 1,
        seed,
        frames_per_scene: 60,
        ..SynthConfig::default()
    })
    .expect("synthesise");
    let opts = WriteOptions {
        overwrite: true,
        ..WriteOptions::default()
    };
    write_dataset(path, &contents, &opts).expect("write dataset");
}

fn by_reference(path: &Path, label: &str) -> pb::SubmitBatchRequest {
    pb::SubmitBatchRequest {
        scenes: vec![pb::SceneInput {
            source: Some(pb::scene_input::Source::Dataset(pb::DatasetSceneRef {
                dataset_path: path.display().to_string(),
                scene_index: 0,
                start_frame: 5,
            })),
            ..Default::default()
        }],
        settings: Some(pb::SearchSettings {
            agents: 2,
            steps: 10,
            allow_fewer: true,
            ..Default::default()
        }),
        policy_version: POLICY.into(),
        label: label.into(),
        ..Default::default()
    }
}

async fn harness(dir: &Path) -> (Harness, std::path::PathBuf) {
    let root = dir.join("data");
    std::fs::create_dir_all(&root).expect("root");
    let dataset = root.join("synth.zarr");
    synth(&dataset, 7);
    let cfg = drfsearch_coordinator::Config {
        dataset_roots: vec![root],
        // One shard per scene.
        shard_size: Some(64),
        ..test_config()
    };
    (start(&dir.join("r.db"), cfg, None).await, dataset)
}

async fn submit(h: &Harness, req: pb::SubmitBatchRequest) -> String {
    h.search
        .clone()
        .submit_batch(req)
        .await
        .expect("submit")
        .into_inner()
        .batch_id
}

/// A poll for one lease that the coordinator must refuse.
async fn refused_poll(h: &mut Harness, w: &Worker) -> tonic::Status {
    h.work
        .poll_work(pb::PollWorkRequest {
            worker_id: w.id.clone(),
            worker_secret: w.secret.clone(),
            free_slots: 1,
            ..Default::default()
        })
        .await
        .expect_err("no lease can be built")
}

#[tokio::test]
async fn a_dataset_window_is_stored_as_its_reference_and_leased_as_if_sent_inline() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (mut h, dataset) = harness(dir.path()).await;
    let by_ref = by_reference(&dataset, "by reference");
    let mut inline = by_ref.clone();
    inline.label = "inline".into();
    inline_dataset_refs(&mut inline, |_, _| {}).expect("cut the window as a client does");
    let a = submit(&h, by_ref).await;
    let b = submit(&h, inline).await;
    let w = h.register().await;
    let leases = poll(&mut h.work, &w, 4).await;
    assert_eq!(leases.len(), 2, "one shard per batch");
    let window = |batch: &str| {
        leases
            .iter()
            .find(|l| l.batch_id == batch)
            .and_then(|l| l.scenario.as_ref())
            .expect("the lease carries its window")
            .to_vec()
    };
    let (from_reference, sent_inline) = (window(&a), window(&b));
    assert_eq!(from_reference, sent_inline, "the same window, bit for bit");
    let stored: Vec<(String, Option<i64>, Option<String>)> = sqlx::query_as(
        "SELECT s.batch_id, length(w.scenario_pb), w.window_sha256
         FROM scenes s JOIN scene_scenarios w ON w.scene_id = s.id",
    )
    .fetch_all(h.coordinator.store.pool())
    .await
    .expect("stored windows");
    let row = |batch: &str| {
        stored
            .iter()
            .find(|r| r.0 == batch)
            .map(|r| (r.1, r.2.clone()))
            .expect("the batch's scene")
    };
    assert_eq!(row(&a), (None, Some(sha256_hex(&from_reference))));
    assert_eq!(row(&b), (Some(sent_inline.len() as i64), None));
    h.stop().await;
}

#[tokio::test]
async fn a_dataset_changed_or_removed_after_submit_fails_its_scene_and_says_why() {
    for (case, change, expected) in [
        (
            "changed",
            (|p: &Path| synth(p, 8)) as fn(&Path),
            "SHA-256 differs",
        ),
        (
            "removed",
            |p: &Path| std::fs::remove_dir_all(p).expect("remove"),
            "no longer exists",
        ),
    ] {
        let dir = tempfile::tempdir().expect("tempdir");
        let (mut h, dataset) = harness(dir.path()).await;
        let batch = submit(&h, by_reference(&dataset, case)).await;
        change(&dataset);
        let w = h.register().await;
        let err = refused_poll(&mut h, &w).await;
        assert_eq!(err.code(), Code::FailedPrecondition, "{case}: {err:?}");
        assert!(
            err.message().contains(expected),
            "{case}: {}",
            err.message()
        );
        let got = h
            .search
            .get_batch(pb::GetBatchRequest { batch_id: batch })
            .await
            .expect("get")
            .into_inner();
        let summary = got.batch.expect("summary");
        assert_eq!(summary.status, pb::BatchStatus::Failed as i32, "{case}");
        assert!(
            summary.error.contains(expected),
            "{case}: {}",
            summary.error
        );
        // Nothing is left to lease.
        assert!(poll(&mut h.work, &w, 1).await.is_empty(), "{case}");
        h.stop().await;
    }
}

/// A dataset that cannot be read for a while fails the scenes leased meanwhile, and only them:
/// once it is readable again, a scene submitted after it is leased with its window (the
/// coordinator does not remember the failed open).
#[tokio::test]
async fn a_dataset_unreadable_for_a_while_fails_only_the_scenes_leased_meanwhile() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (mut h, dataset) = harness(dir.path()).await;
    submit(&h, by_reference(&dataset, "while unreadable")).await;
    let meta = dataset.join("scenes").join(".zarray");
    let good = std::fs::read(&meta).expect("array metadata");
    std::fs::write(&meta, b"not json").expect("break the metadata");
    let w = h.register().await;
    let err = refused_poll(&mut h, &w).await;
    assert!(
        err.message().contains("cannot be read"),
        "{}",
        err.message()
    );
    std::fs::write(&meta, good).expect("restore the metadata");
    let later = submit(&h, by_reference(&dataset, "readable again")).await;
    let leases = poll(&mut h.work, &w, 1).await;
    assert_eq!(leases.len(), 1, "the later scene is leased");
    assert_eq!(leases[0].batch_id, later);
    assert!(leases[0].scenario.is_some(), "with its window");
    h.stop().await;
}
