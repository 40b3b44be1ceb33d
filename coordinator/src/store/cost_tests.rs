//! What the writer's per-event statements cost, counted in SQLite virtual-machine instructions
//! (a progress handler called at every instruction): a scene's end runs inside the writer's
//! transaction once per scene, so anything in it that reads the whole batch makes a batch's
//! completions quadratic in its scenes, and every poll waiting for the writer waits for it.
//! Counting instructions, unlike timing, gives the same figure on every machine and run.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use super::corruption_tests::{replay_store, report, scene, whole_scene_lease};
use super::results::report_whole_scene;
use super::workers::Role;

const NOW: i64 = 1_000_000;

/// The VM instructions a report of a scene leased whole costs (its row, its shard done, and its
/// scene's end: critical pick, augmentation job, status and the question whether its batch has
/// scenes open) in a batch of `scenes` scenes, none ended yet.
async fn whole_scene_report_instructions(scenes: usize) -> u64 {
    let dir = tempfile::tempdir().expect("tempdir");
    let (store, version) = replay_store(&dir.path().join("c.db"), NOW).await;
    let scenes = (0..scenes)
        .map(|i| {
            let mut s = scene(1);
            s.scene_index = i as u64;
            s
        })
        .collect();
    let worker = store
        .register_worker(Role::Search, 1, "w", 1, "", NOW)
        .await
        .expect("worker");
    let (lease, span) = whole_scene_lease(&store, &version, &worker, scenes).await;
    let report = report(&worker, &lease, span, NOW);
    let mut c = store.pool().acquire().await.expect("connection");
    let counted = Arc::new(AtomicU64::new(0));
    {
        let counter = counted.clone();
        let mut handle = c.lock_handle().await.expect("handle");
        handle.set_progress_handler(1, move || {
            counter.fetch_add(1, Ordering::Relaxed);
            true
        });
    }
    let end = report_whole_scene(&mut c, &report)
        .await
        .expect("store the report");
    assert!(end.scene_completed.is_some(), "the scene ends: {end:?}");
    assert!(
        end.batch_finished.is_none(),
        "the batch's other scenes are open: {end:?}"
    );
    c.lock_handle()
        .await
        .expect("handle")
        .remove_progress_handler();
    counted.load(Ordering::Relaxed)
}

/// A scene's report and end cost the same in a batch of 2 000 scenes as in one of 20 (within a margin
/// for B-tree depth): no statement or trigger of it reads the batch's other scenes one by one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_whole_scene_report_costs_the_same_whatever_the_batch_size() {
    let small = whole_scene_report_instructions(20).await;
    let large = whole_scene_report_instructions(2_000).await;
    assert!(small > 0, "the progress handler counted nothing");
    assert!(
        large < small * 2,
        "a scene's report costs {large} VM instructions in a batch of 2 000 scenes against {small} \
         in one of 20"
    );
}
