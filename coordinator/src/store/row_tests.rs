//! How a `shard_results` row is read ([`super::encoding`]): its per-combination columns come
//! from the `verdicts` JSON, and a row written while `columns_pb` held every column as well
//! (databases of earlier versions) reads from `columns_pb` alone.

use drfsearch_proto::convert::columns::{self, SeriesKept};
use drfsearch_proto::convert::results::{Series, result_to_pb};
use drfsearch_proto::v1 as pb;
use prost::Message;

use super::corruption_tests::{batch, complete, replay_store, results, scene};
use super::workers::Role;
use crate::ids::SceneId;

const NOW: i64 = 1_000_000;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rows_of_either_form_read_back_as_the_results_sent() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (store, version) = replay_store(&dir.path().join("c.db"), NOW).await;
    let worker = store
        .register_worker(Role::Search, 4, "w", 1, "", NOW)
        .await
        .expect("worker");
    store
        .insert_batch(&batch(&version, "k", vec![scene(1)], None), NOW)
        .await
        .expect("batch");
    let leases = store
        .lease_shards(&worker, 4, NOW, 60_000)
        .await
        .expect("leases");
    assert_eq!(leases.len(), 2, "M = 1 in shards of one combination");
    for l in &leases {
        complete(&store, &worker, l).await;
    }
    let scene = SceneId(leases[0].scene.0);
    let sent: Vec<pb::CombinationResult> = leases
        .iter()
        .flat_map(results)
        .map(|r| result_to_pb(&r, Series::Keep))
        .collect();
    let read = |omit| {
        let store = store.clone();
        async move {
            store
                .scene_results(scene, 0, 100, omit)
                .await
                .expect("results")
        }
    };
    assert_eq!(read(false).await, sent, "rows as this version writes them");

    // A JSON of another length than the shard's is a corrupt row, named as such.
    let first = leases[0].shard.0;
    let verdicts: String =
        sqlx::query_scalar("SELECT verdicts FROM shard_results WHERE shard_id = ?")
            .bind(first)
            .fetch_one(store.pool())
            .await
            .expect("verdicts");
    let set = |json: String| {
        let store = store.clone();
        async move {
            sqlx::query("UPDATE shard_results SET verdicts = ? WHERE shard_id = ?")
                .bind(json)
                .bind(first)
                .execute(store.pool())
                .await
                .expect("rewrite the JSON");
        }
    };
    set("[]".into()).await;
    let e = store
        .scene_results(scene, 0, 100, true)
        .await
        .expect_err("a JSON without the shard's combination");
    assert!(e.to_string().contains("shard_results.verdicts"), "{e}");
    set(verdicts).await;

    // The form of earlier versions: every column in `columns_pb`. Its JSON is not read (a
    // JSON of the wrong length shows it).
    for l in &leases {
        let mut full = columns::to_columns(&results(l), SeriesKept::All);
        full.series.clear();
        sqlx::query("UPDATE shard_results SET columns_pb = ?, verdicts = '[]' WHERE shard_id = ?")
            .bind(full.encode_to_vec())
            .bind(l.shard.0)
            .execute(store.pool())
            .await
            .expect("rewrite the row");
    }
    assert_eq!(
        read(false).await,
        sent,
        "rows as earlier versions wrote them"
    );
    let slim: Vec<pb::CombinationResult> = leases
        .iter()
        .flat_map(results)
        .map(|r| result_to_pb(&r, Series::Omit))
        .collect();
    assert_eq!(read(true).await, slim, "without series");
}

/// A report of a scene leased whole ends nothing when its scene is no longer open (it closed
/// while its shard was leased): its results are stored and its shard done, but the scene gets
/// no critical pick nor augmentation job and keeps its status and count.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scene_no_longer_open_gets_no_pick_nor_job() {
    use super::corruption_tests::{report, whole_scene_lease};

    let dir = tempfile::tempdir().expect("tempdir");
    let (store, version) = replay_store(&dir.path().join("c.db"), NOW).await;
    let worker = store
        .register_worker(Role::Search, 1, "w", 1, "", NOW)
        .await
        .expect("worker");
    let (lease, span) = whole_scene_lease(&store, &version, &worker, vec![scene(1)]).await;
    sqlx::query("UPDATE scenes SET status = 'failed' WHERE id = ?")
        .bind(span.scene.0)
        .execute(store.pool())
        .await
        .expect("the scene closes");
    let done = store
        .complete_shard(report(&worker, &lease, span, NOW + 1))
        .await
        .expect("the report is stored");
    assert!(done.completed && done.inserted == 2, "{done:?}");
    assert_eq!(
        done.scene_completed, None,
        "a closed scene does not end again"
    );
    let (picks, jobs, status, done): (i64, i64, String, i64) = sqlx::query_as(
        "SELECT (SELECT COUNT(*) FROM critical_picks), (SELECT COUNT(*) FROM augmentation_jobs),
             status, done_combinations FROM scenes WHERE id = ?",
    )
    .bind(span.scene.0)
    .fetch_one(store.pool())
    .await
    .expect("counts");
    assert_eq!((picks, jobs, status.as_str(), done), (0, 0, "failed", 0));
}

/// A report of a scene leased whole by a worker that does not hold the lease (its lease ran
/// out and went to another) stores nothing and ends nothing; the holder's report then ends
/// the scene once, and a second report of that lease is a duplicate.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stale_report_of_a_whole_scene_ends_nothing_and_the_holders_ends_it_once() {
    use super::corruption_tests::{report, whole_scene_lease};

    let dir = tempfile::tempdir().expect("tempdir");
    let (store, version) = replay_store(&dir.path().join("c.db"), NOW).await;
    let mut workers = Vec::new();
    for name in ["a", "b"] {
        let w = store
            .register_worker(Role::Search, 1, name, 1, "", NOW)
            .await
            .expect("worker");
        workers.push(w);
    }
    let scenes = vec![scene(1), scene(1)];
    let (lease, span) = whole_scene_lease(&store, &version, &workers[0], scenes).await;
    let counts = || async {
        let (rows, picks, jobs, status): (i64, i64, i64, String) = sqlx::query_as(
            "SELECT (SELECT COUNT(*) FROM shard_results), (SELECT COUNT(*) FROM critical_picks),
                 (SELECT COUNT(*) FROM augmentation_jobs), status FROM scenes WHERE id = ?",
        )
        .bind(span.scene.0)
        .fetch_one(store.pool())
        .await
        .expect("counts");
        (rows, picks, jobs, status)
    };
    let stale = store
        .complete_shard(report(&workers[1], &lease, span, NOW + 1))
        .await
        .expect("a stale report is answered");
    assert!(
        stale.stale && stale.discarded && !stale.completed,
        "{stale:?}"
    );
    assert_eq!(counts().await, (0, 0, 0, "running".to_string()));

    let done = store
        .complete_shard(report(&workers[0], &lease, span, NOW + 2))
        .await
        .expect("the holder's report");
    assert!(done.completed && done.inserted == 2, "{done:?}");
    assert_eq!(done.scene_completed, Some((span.scene, 0)));
    assert_eq!(done.batch_finished, None, "the other scene is open");
    assert_eq!(counts().await, (1, 1, 1, "complete".to_string()));

    let again = store
        .complete_shard(report(&workers[0], &lease, span, NOW + 3))
        .await
        .expect("a second report");
    assert!(again.duplicate && !again.completed, "{again:?}");
    assert_eq!(counts().await, (1, 1, 1, "complete".to_string()));
}
