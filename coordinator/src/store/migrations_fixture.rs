//! The JSON -> protobuf migration on a real database written by the coordinator before it
//! (`coordinator/tests/fixtures/json_columns.db`, see the README beside it): one finished batch
//! (results, critical picks, augmentation jobs) and one batch still pending (shards to lease).
//! What the old code would have served is computed from the fixture's own JSON columns with the
//! same conversions the old code ran; the migrated store must serve exactly that.

use drfsearch_proto::convert::results::{Series, result_to_pb};
use drfsearch_proto::v1 as pb;
use drfsearch_sim::metrics::Metrics;
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::search::{CombinationResult, CostTerms};
use sqlx::Row;
use sqlx::sqlite::{SqlitePool, SqlitePoolOptions};

use crate::ids::{BatchId, SceneId};
use crate::service::lease::{LeaseTemplate, build_template};
use crate::settings::BatchSettings;
use crate::store::Store;
use crate::store::status::SceneStatus;
use crate::store::workers::Role;

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/json_columns.db"
);

/// Every row of a table or view as one JSON array per row, in a stable order.
async fn columns(pool: &SqlitePool, name: &str) -> Vec<String> {
    let columns: Vec<String> = sqlx::query_scalar("SELECT name FROM pragma_table_info(?)")
        .bind(name)
        .fetch_all(pool)
        .await
        .expect("columns");
    assert!(!columns.is_empty(), "{name} has columns");
    columns
}

/// The rows of `name`, restricted to `columns`: the columns the old code wrote (later
/// migrations may add columns, with defaults, which the old rows do not know).
async fn dump(pool: &SqlitePool, name: &str, columns: &[String]) -> Vec<String> {
    let list = columns
        .iter()
        .map(|c| format!("\"{c}\""))
        .collect::<Vec<_>>()
        .join(", ");
    let sql = format!("SELECT json_array({list}) FROM \"{name}\" ORDER BY 1");
    let mut rows: Vec<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
        .fetch_all(pool)
        .await
        .expect("rows");
    rows.sort();
    rows
}

/// What the old code served, read from the fixture's JSON with the old code's conversions.
struct Old {
    /// GetBatch's settings per batch.
    settings: Vec<(BatchId, pb::SearchSettings)>,
    /// The lease template per scene.
    templates: Vec<(SceneId, LeaseTemplate)>,
    /// GetSceneResults per scene, with and without series.
    results: Vec<(
        SceneId,
        Vec<pb::CombinationResult>,
        Vec<pb::CombinationResult>,
    )>,
    /// Dashboard views and the tables that did not change.
    views: Vec<(&'static str, Vec<String>, Vec<String>)>,
}

const UNCHANGED: [&str; 7] = [
    "batch_summary",
    "scene_critical_results",
    "policy_metrics",
    "scenes",
    "shards",
    "critical_picks",
    "augmentation_jobs",
];

async fn old(pool: &SqlitePool) -> Old {
    let mut settings = Vec::new();
    let mut by_batch = std::collections::HashMap::new();
    for r in sqlx::query("SELECT id, settings_json FROM batches")
        .fetch_all(pool)
        .await
        .expect("batches")
    {
        let id: String = r.get("id");
        let s: BatchSettings =
            serde_json::from_str(r.get("settings_json")).expect("old settings parse");
        settings.push((BatchId(id.clone()), pb::SearchSettings::from(&s)));
        by_batch.insert(id, s);
    }
    let mut templates = Vec::new();
    for r in sqlx::query(
        "SELECT s.id, s.batch_id, s.agent_track_ids, w.scenario_json, b.policy_version,
                p.weights_sha256
         FROM scenes s JOIN scene_scenarios w ON w.scene_id = s.id
         JOIN batches b ON b.id = s.batch_id JOIN policies p ON p.version = b.policy_version
         ORDER BY s.id",
    )
    .fetch_all(pool)
    .await
    .expect("scenes")
    {
        let batch: String = r.get("batch_id");
        let s = &by_batch[&batch];
        let scenario: Scenario =
            serde_json::from_str(r.get("scenario_json")).expect("old scenario parses");
        templates.push((
            SceneId(r.get("id")),
            LeaseTemplate {
                batch_id: batch.clone(),
                scenario: prost::Message::encode_to_vec(&pb::Scenario::from(&scenario)).into(),
                steps: s.steps as u32,
                agents: serde_json::from_str(r.get("agent_track_ids")).expect("agents"),
                aggressive: pb::DrfParams::from(&s.aggressive),
                cautious: pb::DrfParams::from(&s.cautious),
                weights: pb::CostWeights::from(&s.cost_weights),
                metrics: pb::MetricsConfig::from(&s.metrics),
                policy_version: r.get("policy_version"),
                policy_sha256: r.get("weights_sha256"),
                keep_series: s.keep_series,
            },
        ));
    }
    let mut results = Vec::new();
    for (scene, _) in &templates {
        let rows = sqlx::query(
            "SELECT combination, distance, accidents, cost, metrics_json
             FROM combination_results WHERE scene_id = ? ORDER BY combination",
        )
        .bind(scene.0)
        .fetch_all(pool)
        .await
        .expect("results");
        let decoded: Vec<CombinationResult> = rows
            .iter()
            .map(|r| CombinationResult {
                index: r.get::<i64, _>("combination") as u64,
                terms: CostTerms {
                    distance: r.get("distance"),
                    accidents: r.get::<i64, _>("accidents") as u32,
                },
                cost: r.get("cost"),
                metrics: serde_json::from_str::<Metrics>(r.get("metrics_json"))
                    .expect("old metrics parse"),
            })
            .collect();
        let full = decoded
            .iter()
            .map(|x| result_to_pb(x, Series::Keep))
            .collect();
        let slim = decoded
            .iter()
            .map(|x| result_to_pb(x, Series::Omit))
            .collect();
        results.push((*scene, full, slim));
    }
    let mut views = Vec::new();
    for name in UNCHANGED {
        let cols = columns(pool, name).await;
        let rows = dump(pool, name, &cols).await;
        views.push((name, cols, rows));
    }
    Old {
        settings,
        templates,
        results,
        views,
    }
}

/// A copy of the fixture at `fixture` in `dir` (as `old.db`), opened unmigrated on one
/// connection: what the old code's database looked like.
async fn open_copy(fixture: &str, dir: &std::path::Path) -> (std::path::PathBuf, SqlitePool) {
    let path = dir.join("old.db");
    std::fs::copy(fixture, &path).expect("copying the fixture");
    let pool = SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(super::super::options(&path))
        .await
        .expect("opening the fixture");
    (path, pool)
}

#[tokio::test]
async fn a_database_written_with_json_columns_reads_back_the_same_after_migrating() {
    let dir = tempfile::tempdir().expect("temp folder");
    let (path, before) = open_copy(FIXTURE, dir.path()).await;
    let expected = old(&before).await;
    before.close().await;
    assert!(
        expected.results.iter().any(|(_, full, _)| !full.is_empty()),
        "the fixture has results"
    );
    assert!(
        expected.settings.len() >= 2,
        "a finished and a pending batch"
    );

    let store = Store::open(&path).await.expect("migrating the fixture");

    for (id, settings) in &expected.settings {
        assert_eq!(&store.batch_settings(id).await.expect("settings"), settings);
    }
    let mut completed = 0;
    for (scene, template) in &expected.templates {
        let payload = store.scene_payload(*scene).await.expect("payload");
        assert_eq!(
            &build_template(payload, *scene, &Default::default()).expect("template"),
            template
        );
        if store.scene(*scene).await.expect("scene").status == SceneStatus::Complete {
            completed += 1;
        }
    }
    assert!(completed > 0, "the fixture has complete scenes");
    for (scene, full, slim) in &expected.results {
        let got = store
            .scene_results(*scene, 0, 4096, false)
            .await
            .expect("results");
        assert_eq!(&got, full, "scene {scene} with series");
        let got = store
            .scene_results(*scene, 0, 4096, true)
            .await
            .expect("results");
        assert_eq!(&got, slim, "scene {scene} without series");
    }
    for (name, cols, rows) in &expected.views {
        assert_eq!(&dump(store.pool(), name, cols).await, rows, "{name}");
    }

    // The pending batch's shards lease as before, with the window the old code sent.
    let worker = store
        .register_worker(Role::Search, 4, "fixture", 1, "", 1)
        .await
        .expect("worker");
    let leases = store
        .lease_shards(&worker, 64, 2, 60_000)
        .await
        .expect("leases");
    assert!(!leases.is_empty(), "the fixture has pending shards");
    for l in &leases {
        let (_, t) = expected
            .templates
            .iter()
            .find(|(s, _)| *s == l.scene)
            .expect("a known scene");
        let payload = store.scene_payload(l.scene).await.expect("payload");
        assert_eq!(
            &build_template(payload, l.scene, &Default::default()).expect("template"),
            t
        );
    }

    // The JSON is gone; reopening (nothing left to convert) is a no-op.
    for (table, column) in [
        ("batches", "settings_json"),
        ("scene_scenarios", "scenario_json"),
        ("combination_results", "metrics_json"),
    ] {
        assert!(
            !super::has_column(store.pool(), table, column)
                .await
                .expect("schema"),
            "{table}.{column} dropped"
        );
    }
    store.close().await;
    let again = Store::open(&path).await.expect("reopening");
    let (scene, full, _) = &expected.results[0];
    assert_eq!(
        &again
            .scene_results(*scene, 0, 4096, false)
            .await
            .expect("results"),
        full
    );
}

const SHARD_ROWS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/shard_rows.db");

/// The dashboard views and the per-combination columns dashboards read, which the columnar
/// results keep as a view of the same name.
const READ_BY_DASHBOARDS: [&str; 6] = [
    "batch_summary",
    "scene_critical_results",
    "policy_metrics",
    "cycle_results",
    "critical_picks",
    "scenes",
];

/// A database written with one row per combination (`tests/fixtures/shard_rows.db`, see the
/// README beside it) reads back the same after its rows become shard rows: GetSceneResults
/// with and without series (what exports and the trainer's pull read), the dashboards' views,
/// and `combination_results` row for row (every column but the two blobs); its pending batch
/// still leases, and its results then land in the new form.
#[tokio::test]
async fn a_database_written_with_per_combination_rows_reads_back_the_same_after_migrating() {
    use super::super::encoding::decode_metrics;

    let dir = tempfile::tempdir().expect("temp folder");
    let (path, before) = open_copy(SHARD_ROWS, dir.path()).await;
    // What the old code served: each row's two blobs merged.
    let mut expected = Vec::new();
    let scenes: Vec<i64> = sqlx::query_scalar("SELECT id FROM scenes ORDER BY id")
        .fetch_all(&before)
        .await
        .expect("scenes");
    for &scene in &scenes {
        let rows = sqlx::query(
            "SELECT combination, distance, accidents, cost, metrics_pb, series_pb
             FROM combination_results WHERE scene_id = ? ORDER BY combination",
        )
        .bind(scene)
        .fetch_all(&before)
        .await
        .expect("rows");
        let result = |r: &sqlx::sqlite::SqliteRow, series: bool| pb::CombinationResult {
            index: r.get::<i64, _>("combination") as u64,
            terms: Some(pb::CostTerms {
                distance: r.get("distance"),
                accidents: r.get::<i64, _>("accidents") as u32,
            }),
            cost: r.get("cost"),
            metrics: Some(
                decode_metrics(
                    r.get("metrics_pb"),
                    if series { r.get("series_pb") } else { None },
                )
                .expect("old metrics decode"),
            ),
        };
        let full: Vec<_> = rows.iter().map(|r| result(r, true)).collect();
        let slim: Vec<_> = rows.iter().map(|r| result(r, false)).collect();
        expected.push((SceneId(scene), full, slim));
    }
    let per_combination: Vec<String> = columns(&before, "combination_results")
        .await
        .into_iter()
        .filter(|c| c != "metrics_pb" && c != "series_pb")
        .collect();
    let old_rows = dump(&before, "combination_results", &per_combination).await;
    let mut views = Vec::new();
    for name in READ_BY_DASHBOARDS {
        let cols = columns(&before, name).await;
        views.push((name, dump(&before, name, &cols).await, cols));
    }
    let kept_series: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM combination_results WHERE series_pb IS NOT NULL")
            .fetch_one(&before)
            .await
            .expect("kept series");
    before.close().await;
    assert!(old_rows.len() >= 16, "the fixture has results");
    assert!(
        expected.iter().any(|(_, full, _)| full.is_empty()),
        "the fixture has a pending scene"
    );

    let store = Store::open(&path).await.expect("migrating the fixture");
    for (scene, full, slim) in &expected {
        let got = store
            .scene_results(*scene, 0, 4096, false)
            .await
            .expect("results");
        assert_eq!(&got, full, "scene {scene} with series");
        let got = store
            .scene_results(*scene, 0, 4096, true)
            .await
            .expect("results");
        assert_eq!(&got, slim, "scene {scene} without series");
        // The view's numbers are the stored doubles, bit for bit.
        let costs: Vec<(f64, f64)> = sqlx::query_as(
            "SELECT cost, distance FROM combination_results WHERE scene_id = ?
             ORDER BY combination",
        )
        .bind(scene.0)
        .fetch_all(store.pool())
        .await
        .expect("costs");
        let want: Vec<(u64, u64)> = full
            .iter()
            .map(|r| {
                (
                    r.cost.to_bits(),
                    r.terms.unwrap_or_default().distance.to_bits(),
                )
            })
            .collect();
        let got: Vec<(u64, u64)> = costs
            .iter()
            .map(|(c, d)| (c.to_bits(), d.to_bits()))
            .collect();
        assert_eq!(got, want, "scene {scene}: costs through the view");
        if full.len() > 2 {
            let page = store
                .scene_results(*scene, 1, 2, false)
                .await
                .expect("a page");
            assert_eq!(page, full[1..3], "scene {scene} from combination 1, two");
        }
    }
    assert_eq!(
        dump(store.pool(), "combination_results", &per_combination).await,
        old_rows,
        "combination_results, row for row"
    );
    for (name, rows, cols) in &views {
        assert_eq!(&dump(store.pool(), name, cols).await, rows, "{name}");
    }
    let shard_rows: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM shard_results")
        .fetch_one(store.pool())
        .await
        .expect("shard rows");
    let done_shards: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM shards WHERE status = 'done'")
        .fetch_one(store.pool())
        .await
        .expect("done shards");
    assert_eq!(shard_rows, done_shards, "one row per done shard");
    let series: i64 =
        sqlx::query_scalar("SELECT COALESCE(SUM(length(series_pb) > 0), 0) FROM shard_results")
            .fetch_one(store.pool())
            .await
            .expect("series");
    assert!(series > 0 && kept_series > 0, "series kept where they were");

    // The pending batch leases and completes in the new form; its scenes complete.
    let worker = store
        .register_worker(Role::Search, 4, "fixture", 1, "", 1)
        .await
        .expect("worker");
    let leases = store
        .lease_shards(&worker, 64, 2, 60_000)
        .await
        .expect("leases");
    assert!(!leases.is_empty(), "the fixture has pending shards");
    for l in &leases {
        let span = store.shard_span(l.shard).await.expect("span");
        let results = super::super::corruption_tests::results(l);
        let stored = super::super::encoding::StoredShard::from_results(
            &results,
            l.start,
            drfsearch_proto::convert::columns::SeriesKept::from_keep(span.keep_series),
        )
        .expect("a shard");
        let done = store
            .complete_shard(crate::store::results::ShardReport {
                worker: worker.clone(),
                shard: l.shard,
                attempt: l.attempt,
                span,
                stored,
                work: None,
                now: 3,
            })
            .await
            .expect("complete");
        assert_eq!(done.inserted, l.end - l.start, "{done:?}");
        let (scene, critical) = done.scene_completed.expect("the scene completes");
        assert_eq!(scene, l.scene);
        assert_eq!(critical, l.start, "the lowest cost of the helper's results");
    }
    store.close().await;
    // Reopening converts nothing more.
    let again = Store::open(&path).await.expect("reopening");
    let (scene, full, _) = &expected[0];
    assert_eq!(
        &again
            .scene_results(*scene, 0, 4096, false)
            .await
            .expect("results"),
        full
    );
}
