//! Dataset references resolve only under the coordinator's dataset roots, over real gRPC with
//! a real SQLite file: an absolute path outside, a path through `..` and a symlink out of the
//! root are refused with PermissionDenied naming the field, with the same message whether the
//! target exists or not, and nothing is written; references inside (relative or absolute)
//! still search, and the canonical path is stored.

use std::path::{Path, PathBuf};

use drfsearch_proto::v1 as pb;
use drfsearch_sim::synth::{SynthConfig, generate};
use drfsearch_sim::zarr::{WriteOptions, write_dataset};
use tonic::Code;

use super::coordinator_grpc::support::*;

fn synth(path: &Path) {
    let contents = generate(&SynthConfig {
        num_scenes: 1,
        seed: 7,
        frames_per_scene: 60,
        ..SynthConfig::default()
    })
    .expect("synthesise");
    write_dataset(path, &contents, &WriteOptions::default()).expect("write dataset");
}

fn by_reference(path: &str) -> pb::SubmitBatchRequest {
    pb::SubmitBatchRequest {
        scenes: vec![pb::SceneInput {
            source: Some(pb::scene_input::Source::Dataset(pb::DatasetSceneRef {
                dataset_path: path.into(),
                scene_index: 0,
                start_frame: 0,
            })),
            ..Default::default()
        }],
        settings: Some(pb::SearchSettings {
            agents: 1,
            steps: 10,
            allow_fewer: true,
            ..Default::default()
        }),
        policy_version: POLICY.into(),
        idempotency_key: String::new(),
        label: "roots".into(),
        cycle: None,
    }
}

struct Layout {
    _dir: tempfile::TempDir,
    root: PathBuf,
    private: PathBuf,
}

fn layout() -> Layout {
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path().join("data");
    let private = dir.path().join("private");
    std::fs::create_dir_all(&root).expect("root");
    std::fs::create_dir_all(&private).expect("private");
    synth(&root.join("synth.zarr"));
    synth(&private.join("secret.zarr"));
    #[cfg(unix)]
    std::os::unix::fs::symlink(private.join("secret.zarr"), root.join("link.zarr"))
        .expect("symlink");
    Layout {
        _dir: dir,
        root,
        private,
    }
}

#[tokio::test]
async fn references_outside_the_roots_are_refused_and_write_nothing() {
    let l = layout();
    let db = l.private.join("r.db");
    let cfg = drfsearch_coordinator::Config {
        dataset_roots: vec![l.root.clone()],
        ..test_config()
    };
    let mut h = start(&db, cfg, None).await;
    let outside = |p: &Path| p.to_string_lossy().into_owned();
    let mut refused = vec![
        // Absolute, outside: existing and missing.
        outside(&l.private.join("secret.zarr")),
        outside(&l.private.join("missing.zarr")),
        // Through `..`, relative and absolute, existing and missing.
        "../private/secret.zarr".to_string(),
        "../private/missing.zarr".to_string(),
        format!("{}/../private/secret.zarr", l.root.display()),
        format!("{}/../private/missing.zarr", l.root.display()),
        "/etc/passwd".to_string(),
    ];
    if cfg!(unix) {
        // A symlink inside the root that leads out of it.
        refused.push("link.zarr".into());
        refused.push(outside(&l.root.join("link.zarr")));
    }
    let mut messages = std::collections::HashSet::new();
    for r in &refused {
        let e = h.search.submit_batch(by_reference(r)).await.expect_err(r);
        assert_eq!(e.code(), Code::PermissionDenied, "{r}: {e:?}");
        assert!(
            e.message().starts_with("scenes[0].dataset.dataset_path: "),
            "{r}: {}",
            e.message()
        );
        assert!(!e.message().contains("private"), "{r}: {}", e.message());
        messages.insert(e.message().to_string());
    }
    assert_eq!(
        messages.len(),
        1,
        "one message whatever the path, so it never says whether it exists: {messages:?}"
    );
    for table in ["batches", "scenes", "shards"] {
        assert_eq!(h.count(table).await, 0, "{table}: nothing is written");
    }
    // One bad scene refuses the whole batch, the good ones with it.
    let mut mixed = by_reference("synth.zarr");
    mixed
        .scenes
        .extend(by_reference("../private/secret.zarr").scenes);
    let e = h.search.submit_batch(mixed).await.expect_err("mixed");
    assert_eq!(e.code(), Code::PermissionDenied);
    assert!(
        e.message().starts_with("scenes[1].dataset.dataset_path: "),
        "{}",
        e.message()
    );
    assert_eq!(h.count("batches").await, 0);

    // Inside the root: relative and absolute references search, and the canonical path is
    // what the batch keeps (the trainer reads it there).
    let canonical = l.root.join("synth.zarr").canonicalize().expect("canonical");
    for (i, r) in [
        "synth.zarr".to_string(),
        outside(&l.root.join("synth.zarr")),
    ]
    .iter()
    .enumerate()
    {
        let b = h
            .search
            .submit_batch(by_reference(r))
            .await
            .unwrap_or_else(|e| panic!("{r}: {e:?}"))
            .into_inner();
        assert_eq!(h.count("batches").await, i as i64 + 1);
        let stored: String =
            sqlx::query_scalar("SELECT dataset_path FROM scenes WHERE batch_id = ?")
                .bind(&b.batch_id)
                .fetch_one(h.coordinator.store.pool())
                .await
                .expect("scene");
        assert_eq!(stored, canonical.to_string_lossy());
    }
    // Missing inside the root: an ordinary InvalidArgument (existence inside is no secret).
    let e = h
        .search
        .submit_batch(by_reference("nope.zarr"))
        .await
        .expect_err("missing inside");
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    h.stop().await;
}

#[tokio::test]
async fn without_roots_only_inline_scenes_are_accepted() {
    let l = layout();
    let mut h = start(&l.private.join("r.db"), test_config(), None).await;
    let e = h
        .search
        .submit_batch(by_reference(&l.root.join("synth.zarr").to_string_lossy()))
        .await
        .expect_err("no roots");
    assert_eq!(e.code(), Code::PermissionDenied);
    assert!(e.message().contains("inline"), "{}", e.message());
    h.search
        .submit_batch(request(1, 1, ""))
        .await
        .expect("inline scenes need no root");
    h.stop().await;
}

/// Whether a directory outside the roots exists is never told by the answer: `..` is refused
/// as written, before the filesystem is asked. A dataset whose array directory is a symlink out
/// of the root (a directory swapped for one while the dataset is read) is read below the root
/// only: refused, never followed. Errors name the client's reference, not the server's paths.
#[tokio::test]
async fn roots_cannot_be_probed_or_left_through_a_swapped_directory() {
    let l = layout();
    let cfg = drfsearch_coordinator::Config {
        dataset_roots: vec![l.root.clone()],
        ..test_config()
    };
    let mut h = start(&l.private.join("r.db"), cfg, None).await;
    let root = l.root.canonicalize().expect("canonical");
    let mut answers = Vec::new();
    for probe in [
        format!("/etc/../{}/synth.zarr", root.display()),
        format!("/no-such-dir/../{}/synth.zarr", root.display()),
    ] {
        let e = h
            .search
            .submit_batch(by_reference(&probe))
            .await
            .expect_err("refused");
        assert_eq!(e.code(), Code::PermissionDenied, "{probe}: {e:?}");
        answers.push(e.message().to_string());
    }
    assert_eq!(
        answers[0], answers[1],
        "the answer tells which directory exists"
    );
    // A copy of the dataset whose `agents` array is a symlink to the private dataset's.
    let swapped = l.root.join("swapped.zarr");
    synth(&swapped);
    std::fs::remove_dir_all(swapped.join("agents")).expect("rm agents");
    std::os::unix::fs::symlink(l.private.join("secret.zarr/agents"), swapped.join("agents"))
        .expect("swap");
    let e = h
        .search
        .submit_batch(by_reference("swapped.zarr"))
        .await
        .expect_err("read outside the root");
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("swapped.zarr"), "{}", e.message());
    for server_path in [root.display().to_string(), l.private.display().to_string()] {
        assert!(
            !e.message().contains(&server_path),
            "a server path in {}",
            e.message()
        );
    }
    assert_eq!(h.count("batches").await, 0);
    h.stop().await;
}
