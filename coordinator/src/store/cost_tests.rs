//! What the writer's per-event statements cost, counted in SQLite virtual-machine instructions
//! (a progress handler called at every instruction): a scene's end runs inside the writer's
//! transaction once per scene, so anything in it that reads the whole batch makes a batch's
//! completions quadratic in its scenes, and every poll waiting for the writer waits for it.
//! Counting instructions, unlike timing, gives the same figure on every machine and run.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use super::corruption_tests::{batch, replay_store, scene};
use super::encoding::Best;
use super::results::complete_scene;

const NOW: i64 = 1_000_000;

/// The VM instructions a scene's end costs (its critical pick, augmentation job and status,
/// and the question whether its batch has scenes open) in a batch of `scenes` scenes, none ended yet.
async fn scene_end_instructions(scenes: usize) -> u64 {
    let dir = tempfile::tempdir().expect("tempdir");
    let (store, version) = replay_store(&dir.path().join("c.db"), NOW).await;
    let scenes = (0..scenes)
        .map(|i| {
            let mut s = scene(1);
            s.scene_index = i as u64;
            s
        })
        .collect();
    let b = batch(&version, "k", scenes, None);
    let id = b.id.clone();
    store.insert_batch(&b, NOW).await.expect("batch");
    let first: i64 = sqlx::query_scalar("SELECT MIN(id) FROM scenes")
        .fetch_one(store.pool())
        .await
        .expect("scene");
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
    let pick = Best {
        combination: 1,
        cost: -3.0,
        distance: 2.0,
        accidents: 1,
    };
    let end = complete_scene(&mut c, first, &id.0, Some(&pick), None, NOW)
        .await
        .expect("complete the scene")
        .expect("a pick");
    assert!(end.batch_open, "the batch's other scenes are open: {end:?}");
    c.lock_handle()
        .await
        .expect("handle")
        .remove_progress_handler();
    counted.load(Ordering::Relaxed)
}

/// A scene's end costs the same in a batch of 2 000 scenes as in one of 20 (within a margin
/// for B-tree depth): no statement or trigger of it reads the batch's other scenes one by one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scene_end_costs_the_same_whatever_the_batch_size() {
    let small = scene_end_instructions(20).await;
    let large = scene_end_instructions(2_000).await;
    assert!(small > 0, "the progress handler counted nothing");
    assert!(
        large < small * 2,
        "a scene's end costs {large} VM instructions in a batch of 2 000 scenes against {small} \
         in one of 20"
    );
}
