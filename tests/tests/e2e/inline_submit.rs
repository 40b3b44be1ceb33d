//! `drfsearch submit --inline` end to end: the same windows of the real Lyft sample submitted
//! as dataset references (the coordinator reads the zarr dataset) and as inline scenarios cut
//! by the client (`drfsearch_proto::convert::inline::inline_dataset_refs`, what `--inline` calls)
//! give the same agents, every combination's result bit for bit and the same critical picks.
//! A real coordinator (gRPC on loopback, SQLite file) and real search workers, no mocks.
//!
//! Also: the builder's errors name the scene, the start frame and the dataset.

use std::time::Duration;

use drfsearch_proto::convert::inline::{InlineError, inline_dataset_refs};
use drfsearch_proto::v1 as pb;
use drfsearch_sim::rollout::ScriptedEgo;
use drfsearch_sim::source::WindowError;
use drfsearch_tests::sample_scenario;

use super::distributed::{
    RunningCoordinator, assert_matches_in_process, config, loopback, request, scene_results,
    start_worker, submit, wait_finished,
};

/// Start frames of the sample's scene 0 searched both ways.
const STARTS: [u32; 3] = [10, 60, 110];
/// M: 2^3 = 8 combinations per window keeps the debug build quick.
const AGENTS: u32 = 3;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn inline_windows_search_like_dataset_references() {
    let by_ref = request("replay", &STARTS, AGENTS, "by-reference");
    let mut inline = request("replay", &STARTS, AGENTS, "inline");
    let mut calls = Vec::new();
    inline_dataset_refs(&mut inline, |done, total| calls.push((done, total))).expect("cut");
    assert_eq!(calls, [(1, 3), (2, 3), (3, 3)]);
    // Each reference became the window the coordinator cuts for it (default history and
    // future, the batch's steps).
    for (s, start) in inline.scenes.iter().zip(STARTS) {
        let Some(pb::scene_input::Source::Inline(sc)) = &s.source else {
            panic!("start {start}: still a dataset reference");
        };
        assert_eq!(sc.steps, 20, "the request's steps");
        let expected = pb::Scenario::from(&sample_scenario(start as usize, 20));
        assert_eq!(sc, &expected, "start {start}: window");
    }

    let dir = tempfile::tempdir().expect("tempdir");
    let c = RunningCoordinator::start(&dir.path().join("inline.db"), config(4), loopback()).await;
    let workers: Vec<_> = (0..2)
        .map(|i| start_worker(c.addr, &format!("w{i}"), 2, dir.path()))
        .collect();
    let mut client = c.client().await;
    let a = submit(&mut client, by_ref).await;
    let b = submit(&mut client, inline).await;
    let a = wait_finished(&mut client, &a, Duration::from_secs(60)).await;
    let b = wait_finished(&mut client, &b, Duration::from_secs(60)).await;
    // Both equal the in-process search of the same windows...
    let agents = AGENTS as usize;
    assert_matches_in_process(&mut client, &a, &STARTS, agents, &ScriptedEgo::Replay).await;
    assert_matches_in_process(&mut client, &b, &STARTS, agents, &ScriptedEgo::Replay).await;
    // ... and each other, field by field and bit for bit (Debug prints every f64 exactly).
    assert_eq!(a.scenes.len(), b.scenes.len());
    for ((x, y), start) in a.scenes.iter().zip(&b.scenes).zip(STARTS) {
        assert!(!x.dataset_path.is_empty(), "start {start}: by reference");
        assert!(y.dataset_path.is_empty(), "start {start}: inline");
        assert_eq!(
            (x.scene_index, x.start_frame, x.position),
            (y.scene_index, y.start_frame, y.position)
        );
        assert_eq!(x.start_frame, u64::from(start));
        assert_eq!(
            x.agent_track_ids, y.agent_track_ids,
            "start {start}: agents"
        );
        assert_eq!(x.total_combinations, 1 << AGENTS);
        assert_eq!(x.total_combinations, y.total_combinations);
        let (cx, cy) = (x.critical.as_ref(), y.critical.as_ref());
        let (cx, cy) = (cx.expect("critical"), cy.expect("critical"));
        assert_eq!(cx.index, cy.index, "start {start}: critical pick");
        assert_eq!(cx.cost.to_bits(), cy.cost.to_bits(), "start {start}");
        let (rx, ry) = (
            scene_results(&mut client, &x.scene_id).await,
            scene_results(&mut client, &y.scene_id).await,
        );
        assert_eq!(rx.len(), 1 << AGENTS);
        assert_eq!(rx, ry, "start {start}: per-combination results");
        assert_eq!(format!("{rx:?}"), format!("{ry:?}"), "start {start}: bits");
    }
    for (t, h) in workers {
        t.cancel();
        let _ = tokio::time::timeout(Duration::from_secs(5), h).await;
    }
    c.stop().await;
}

#[test]
fn windows_that_do_not_fit_name_their_scene_and_start() {
    let mut req = request("replay", &[10, 240], AGENTS, "");
    let err = inline_dataset_refs(&mut req, |_, _| {}).expect_err("frame 240 + 20 steps");
    assert!(
        matches!(
            err,
            InlineError::Window {
                scene: 0,
                start: 240,
                error: WindowError::Cut(_),
                ..
            }
        ),
        "{err:?}"
    );
    let msg = err.to_string();
    assert!(msg.starts_with("scene 0, start frame 240 of "), "{msg}");
    assert!(msg.contains("needs frame 260"), "{msg}");

    let mut req = request("replay", &[10], AGENTS, "");
    if let Some(pb::scene_input::Source::Dataset(d)) = &mut req.scenes[0].source {
        d.scene_index = 5;
    }
    let err = inline_dataset_refs(&mut req, |_, _| {}).expect_err("one scene only");
    assert!(
        matches!(
            err,
            InlineError::Window {
                scene: 5,
                start: 10,
                error: WindowError::NoSuchScene { scene: 5, count: 1 },
                ..
            }
        ),
        "{err:?}"
    );

    let mut req = request("replay", &[10], AGENTS, "");
    if let Some(pb::scene_input::Source::Dataset(d)) = &mut req.scenes[0].source {
        d.dataset_path = "/nonexistent/dataset.zarr".into();
    }
    let err = inline_dataset_refs(&mut req, |_, _| {}).expect_err("no dataset");
    assert!(matches!(err, InlineError::Open { .. }), "{err:?}");
    assert!(
        err.to_string()
            .starts_with("cannot open the dataset /nonexistent/dataset.zarr: "),
        "{err}"
    );
}
