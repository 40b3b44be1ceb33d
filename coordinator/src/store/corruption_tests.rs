//! Database content never panics the store. A populated database has each column of each
//! table overwritten in turn with a value of the wrong type (as a hand edit, a dashboard with
//! write access or another program could leave it); every read and write the services make
//! then either succeeds or fails, and a value that does not decode fails with an error naming
//! its table and column.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use drfsearch_proto::v1 as pb;
use drfsearch_sim::TrackId;
use drfsearch_sim::metrics::Metrics;
use drfsearch_sim::search::{CombinationResult, CostTerms};
use futures::future::BoxFuture;
use prost::Message;
use sqlx::Connection;
use sqlx::sqlite::{SqliteConnectOptions, SqliteConnection};

use crate::config::Config;
use crate::ids::{BatchId, PolicyVersion, RoundId, SceneId, ShardId, WorkerId};
use crate::settings::BatchSettings;
use crate::store::Store;
use crate::store::batches::{BatchOrigin, BatchPurpose, NewBatch, NewScene, ShardSizing};
use crate::store::encoding::StoredShard;
use crate::store::leases::{ActiveShard, Lease, LeaseClock};
use crate::store::policies::{RoundHolder, sha256_hex};
use crate::store::results::{ShardReport, ShardSpan};
use crate::store::rounds::{JobOutcome, RoundTrigger};
use crate::store::workers::Role;
use drfsearch_proto::convert::columns::SeriesKept;

/// Columns only SQL reads (filters, joins, ordering, dashboards' views), and keys that rows are
/// found by (a wrong value orphans the row: NotFound, or nothing to join): a wrong type there
/// changes which rows match, never what Rust decodes. `policies.weights_path` is read only
/// for weights stored outside the database, which this one has none of.
const SQL_ONLY: &[&str] = &[
    "augmentation_jobs.accepted",
    "augmentation_jobs.attempts",
    "augmentation_jobs.created_ms",
    "augmentation_jobs.last_error",
    "augmentation_jobs.lease_deadline_ms",
    "augmentation_jobs.lease_owner",
    "augmentation_jobs.policy_version",
    "augmentation_jobs.rejection",
    "augmentation_jobs.round_id",
    "augmentation_jobs.scene_id",
    "augmentation_jobs.status",
    "augmentation_jobs.updated_ms",
    "batches.augment",
    "batches.client_key",
    "batches.idempotency_key",
    "batches.round_id",
    "critical_picks.created_ms",
    "policies.arm",
    "policies.parent_version",
    "policies.weights_path",
    "round_requests.policy_version",
    "round_requests.requested_ms",
    "scenes.created_ms",
    "scenes.validates_job",
    "scenes.validates_scene",
    // Read when a scene's last shard lands (its critical pick); no operation here completes a
    // scene that already has a stored shard.
    "shard_results.best_accidents",
    "shard_results.best_combination",
    "shard_results.best_cost",
    "shard_results.best_distance",
    "shard_results.created_ms",
    "shard_results.scene_id",
    "shards.batch_id",
    // Written from a worker's report; only dashboards read it.
    "shards.compute_ms",
    "shards.last_error",
    "shards.lease_deadline_ms",
    // Read back only by the reaper, into the error of a lease that stalled.
    "shards.progress_ms",
    "shards.progress_steps",
    "shards.updated_ms",
    "training_rounds.finished_ms",
    "training_rounds.lease_deadline_ms",
    "training_rounds.lease_owner",
    "training_rounds.leased_ms",
    "workers.capacity",
    "workers.id",
    "workers.last_seen_ms",
    "workers.name",
    "workers.protocol_version",
    "workers.registered_ms",
];

/// Reads that name a value derived from a corrupted column under an alias. Reads of a view
/// (`cycle_table`) name the view's column, computed from several tables.
const DERIVED: &[(&str, &str)] = &[
    ("augmentation_jobs.id", "augmentation_jobs.job_id"),
    ("policies.weights_sha256", "policies.parent_sha256"),
];

const NOW: i64 = 1_000_000;
const LEASE_MS: i64 = 60_000;

/// What the populated database holds: ids the operations name.
#[derive(Debug, Clone)]
struct Ids {
    worker: WorkerId,
    trainer: WorkerId,
    version: PolicyVersion,
    done_batch: BatchId,
    open_batch: BatchId,
    scenes: Vec<SceneId>,
    shards: Vec<ShardId>,
    /// The open batch's shard still leased to `worker`.
    leased: Lease,
    done_round: RoundId,
    open_round: (RoundId, u32),
}

/// A new store at `path` with the scripted replay policy registered at `now`.
pub(crate) async fn replay_store(path: &Path, now: i64) -> (Store, PolicyVersion) {
    let store = Store::open(path).await.expect("open");
    let version = PolicyVersion("replay".into());
    store
        .register_policy(
            &version,
            r#"{"kind":"scripted","ego":"replay"}"#,
            b"r",
            &sha256_hex(b"r"),
            None,
            now,
        )
        .await
        .expect("policy");
    (store, version)
}

pub(crate) fn scene(agents: usize) -> NewScene {
    NewScene {
        dataset_path: Some("data/synth.zarr".into()),
        scene_index: 3,
        start_frame: 10,
        window: crate::store::batches::StoredWindow::Bytes(pb::Scenario::default().encode_to_vec()),
        agents: (0..agents as u64).map(|a| TrackId(a + 1)).collect(),
        combinations: None,
        log_replay: false,
        validates_job: None,
        holdout: false,
        validates_scene: None,
    }
}

pub(crate) fn batch(
    version: &PolicyVersion,
    key: &str,
    scenes: Vec<NewScene>,
    origin: Option<BatchOrigin>,
) -> NewBatch {
    let settings = pb::SearchSettings {
        agents: 1,
        ..Default::default()
    };
    NewBatch {
        id: BatchId::random(),
        label: "corruption".into(),
        policy_version: version.clone(),
        idempotency_key: Some(key.into()),
        request_sha256: format!("sha-{key}"),
        settings: BatchSettings::resolve(Some(&settings), &Config::default()).expect("settings"),
        scenes,
        shard_sizing: ShardSizing {
            max_combinations: Some(1),
            max_combination_steps: u64::MAX,
        },
        origin,
        augment: true,
        cycle: None,
    }
}

/// A batch of `scenes`, each leased whole, inserted into `store`, and its first scene leased to
/// `worker`: the lease and its span.
pub(crate) async fn whole_scene_lease(
    store: &Store,
    version: &PolicyVersion,
    worker: &WorkerId,
    scenes: Vec<NewScene>,
) -> (Lease, ShardSpan) {
    let mut b = batch(version, "whole", scenes, None);
    b.shard_sizing.max_combinations = None;
    store.insert_batch(&b, NOW).await.expect("batch");
    let lease = store
        .lease_shards(worker, 1, NOW, 60_000)
        .await
        .expect("lease")
        .pop()
        .expect("a lease");
    let span = store.shard_span(lease.shard).await.expect("span");
    assert!(span.whole_scene(), "{span:?}");
    (lease, span)
}

pub(super) fn results(lease: &Lease) -> Vec<CombinationResult> {
    (lease.start..lease.end)
        .map(|index| CombinationResult {
            index,
            terms: CostTerms {
                distance: 10.0 + index as f64,
                accidents: 0,
            },
            cost: 10.0 + index as f64,
            metrics: Metrics {
                steps: 1,
                collisions: vec![None, None],
                displacement_error: vec![0.0, 0.5],
                distance_to_reference: vec![0.0],
                speed_difference: vec![0.0, 0.1],
                failures: Vec::new(),
                intervention: None,
                driven_distance: 1.0,
                driven_distance_before_intervention: 1.0,
                ego_risk: Vec::new(),
                aggressive_driving: false,
                contacts: Vec::new(),
            },
        })
        .collect()
}

/// [`results`] encoded for storage (every series kept).
pub(super) fn stored(lease: &Lease) -> StoredShard {
    StoredShard::from_results(&results(lease), lease.start, SeriesKept::All).expect("a shard")
}

/// `lease`'s report of its [`stored`] results by `worker` at `now`.
pub(super) fn report(worker: &WorkerId, lease: &Lease, span: ShardSpan, now: i64) -> ShardReport {
    ShardReport {
        worker: worker.clone(),
        shard: lease.shard,
        attempt: lease.attempt,
        span,
        stored: stored(lease),
        work: None,
        now,
    }
}

pub(super) async fn complete(store: &Store, worker: &WorkerId, lease: &Lease) {
    let span = store.shard_span(lease.shard).await.expect("span");
    let c = store
        .complete_shard(report(worker, lease, span, NOW))
        .await
        .expect("complete");
    assert!(c.inserted > 0, "{c:?}");
}

/// A database with a row in every table: a finished batch (results, critical picks, jobs), a
/// round done with its published child, a round leased, the child's search batch with a
/// shard leased.
async fn populate(path: &Path) -> Ids {
    let store = Store::open(path).await.expect("open");
    let manifest = r#"{"kind":"scripted","ego":"replay"}"#;
    let version = PolicyVersion("replay".into());
    store
        .register_policy(
            &version,
            manifest,
            b"replay",
            &sha256_hex(b"replay"),
            None,
            NOW,
        )
        .await
        .expect("policy");
    let worker = store
        .register_worker(Role::Search, 4, "w", 1, "", NOW)
        .await
        .expect("worker");
    let trainer = store
        .register_worker(Role::Trainer, 1, "t", 1, "", NOW)
        .await
        .expect("trainer");
    let done = store
        .insert_batch(
            &batch(&version, "done", vec![scene(1), scene(1)], None),
            NOW,
        )
        .await
        .expect("batch");
    let leases = store
        .lease_shards(&worker, 4, NOW, LEASE_MS)
        .await
        .expect("leases");
    assert_eq!(leases.len(), 4);
    for l in &leases {
        complete(&store, &worker, l).await;
    }
    let mut ids = Vec::new();
    for _ in 0..2 {
        let r = store
            .lease_round(&trainer, 1, RoundTrigger::Pending(1), NOW, LEASE_MS)
            .await
            .expect("round")
            .expect("a round forms");
        ids.push(r);
    }
    let (first, second) = (&ids[0], &ids[1]);
    let child = PolicyVersion("replay-child".into());
    let holder = RoundHolder {
        worker: &trainer.0,
        attempt: first.attempt,
    };
    store
        .register_round_policy(
            &child,
            manifest,
            b"child",
            &sha256_hex(b"child"),
            Some(&version),
            &first.id,
            crate::store::rounds::Arm::Child,
            &holder,
            NOW,
        )
        .await
        .expect("child");
    let outcomes: Vec<JobOutcome> = first
        .jobs
        .iter()
        .map(|j| JobOutcome {
            job: j.id.clone(),
            accepted: true,
            rejection: None,
        })
        .collect();
    store
        .complete_round(
            &trainer,
            &first.id,
            first.attempt,
            super::rounds::Published {
                child: &child,
                control: None,
            },
            &outcomes,
            NOW,
        )
        .await
        .expect("round done");
    // The child's search: a batch of the done round.
    let origin = BatchOrigin {
        round: first.id.clone(),
        purpose: BatchPurpose::Search,
    };
    let open = store
        .insert_batch(&batch(&child, "open", vec![scene(1)], Some(origin)), NOW)
        .await
        .expect("open batch");
    let leased = store
        .lease_shards(&worker, 1, NOW, LEASE_MS)
        .await
        .expect("lease")
        .pop()
        .expect("a shard");
    store.request_round(&version, NOW).await.ok();
    store.close().await;
    let mut scenes = done.scene_ids.clone();
    scenes.extend(open.scene_ids.iter().copied());
    let mut shards: Vec<ShardId> = leases.iter().map(|l| l.shard).collect();
    shards.push(leased.shard);
    Ids {
        worker,
        trainer,
        version,
        done_batch: done.batch_id,
        open_batch: open.batch_id,
        scenes,
        shards,
        leased,
        done_round: first.id.clone(),
        open_round: (second.id.clone(), second.attempt),
    }
}

type Op = (String, BoxFuture<'static, crate::Result<()>>);

/// The operations of [`operations`], each given its own handle and ids.
struct Ops<'a> {
    store: &'a Store,
    ids: &'a Ids,
    ops: Vec<Op>,
}

impl Ops<'_> {
    fn add<F, Fut, T>(&mut self, name: impl ToString, f: F)
    where
        F: FnOnce(Store, Ids) -> Fut,
        Fut: std::future::Future<Output = crate::Result<T>> + Send + 'static,
    {
        let fut = f(self.store.clone(), self.ids.clone());
        self.ops.push((
            name.to_string(),
            Box::pin(async move { fut.await.map(|_| ()) }),
        ));
    }
}

/// Every read the services make, then the writes that read rows first (last: they change
/// the database).
fn operations(store: &Store, ids: &Ids) -> Vec<Op> {
    let mut o = Ops {
        store,
        ids,
        ops: Vec::new(),
    };
    for b in [ids.done_batch.clone(), ids.open_batch.clone()] {
        let b2 = b.clone();
        o.add(
            format!("batch {b}"),
            |s, _| async move { s.batch(&b2).await },
        );
        let b2 = b.clone();
        o.add(format!("batch_settings {b}"), |s, _| async move {
            s.batch_settings(&b2).await
        });
        let b2 = b.clone();
        o.add(
            format!("scenes {b}"),
            |s, _| async move { s.scenes(&b2).await },
        );
        let b2 = b.clone();
        o.add(format!("ended_scenes {b}"), |s, _| async move {
            s.ended_scenes_except(&b2, &[]).await
        });
    }
    o.add("list_batches", |s, _| async move {
        s.list_batches(10, None).await
    });
    o.add("batch_counts", |s, _| async move { s.batch_counts().await });
    o.add("find_idempotent", |s, _| async move {
        s.find_idempotent("done", "sha-done").await
    });
    for &scene in &ids.scenes {
        o.add(format!("scene {scene}"), |s, _| async move {
            s.scene(scene).await
        });
        o.add(format!("scene_results {scene}"), |s, _| async move {
            s.scene_results(scene, 0, 100, false).await
        });
        o.add(format!("lease template {scene}"), |s, _| async move {
            let p = s.scene_payload(scene).await?;
            crate::service::lease::build_template(p, scene, &Default::default())
        });
    }
    for &shard in &ids.shards {
        o.add(format!("shard_span {shard}"), |s, _| async move {
            s.shard_span(shard).await
        });
    }
    o.add("policies", |s, _| async move { s.policies().await });
    o.add("policy_weights", |s, i| async move {
        s.policy_weights(&i.version).await
    });
    o.add("worker_role", |s, i| async move {
        s.worker_role(&i.worker).await
    });
    o.add("trainer role", |s, i| async move {
        s.worker_role(&i.trainer).await
    });
    o.add("worker credentials", |s, i| async move {
        s.worker_secret_sha256(&i.worker).await
    });
    o.add(
        "live_workers",
        |s, _| async move { s.live_workers(0).await },
    );
    o.add("queue_depth", |s, _| async move { s.queue_depth().await });
    o.add(
        "list_rounds",
        |s, _| async move { s.list_rounds(None).await },
    );
    o.add("job_counts", |s, _| async move { s.job_counts().await });
    for round in [ids.done_round.clone(), ids.open_round.0.clone()] {
        let r = round.clone();
        o.add(
            format!("round {round}"),
            |s, _| async move { s.round(&r).await },
        );
        let r = round.clone();
        o.add(format!("round_jobs {round}"), |s, _| async move {
            s.round_jobs(&r).await
        });
        let r = round.clone();
        o.add(format!("cycle_table {round}"), |s, _| async move {
            s.cycle_table(&r).await
        });
        let r = round.clone();
        o.add(format!("round_child {round}"), |s, _| async move {
            s.round_child(&r).await
        });
    }
    o.add("round_of_child", |s, _| async move {
        s.round_of_child(&PolicyVersion("replay-child".into()))
            .await
    });
    // Writes that read what they change.
    o.add("poll", |s, i| async move {
        let clock = LeaseClock {
            now: NOW + 1,
            lease_ms: LEASE_MS,
            stall_ms: 5 * LEASE_MS,
        };
        s.poll(
            &i.worker,
            &[ActiveShard::waiting(i.leased.shard)],
            0,
            0,
            clock,
        )
        .await
    });
    o.add("complete_shard", |s, i| async move {
        let l = &i.leased;
        let span = s.shard_span(l.shard).await?;
        s.complete_shard(report(&i.worker, l, span, NOW + 2)).await
    });
    o.add("fail_shard", |s, i| async move {
        let l = &i.leased;
        s.fail_shard(&i.worker, l.shard, l.attempt, true, "test", 3, NOW + 3)
            .await
    });
    o.add("extend_round", |s, i| async move {
        let (r, a) = &i.open_round;
        s.extend_round(&i.trainer, r, *a, NOW + 4, LEASE_MS).await
    });
    o.add("fail_round", |s, i| async move {
        let (r, a) = &i.open_round;
        s.fail_round(&i.trainer, r, *a, true, "test", 3, NOW + 5)
            .await
    });
    o.add("lease_round", |s, i| async move {
        s.lease_round(&i.trainer, 4, RoundTrigger::Pending(1), NOW + 6, LEASE_MS)
            .await
    });
    o.add("reap_expired", |s, _| async move {
        s.reap_expired(NOW + 10 * LEASE_MS, 3, 5 * LEASE_MS).await
    });
    o.add("reap_rounds", |s, _| async move {
        s.reap_rounds(NOW + 10 * LEASE_MS, 3).await
    });
    o.add("cancel_batch", |s, i| async move {
        s.cancel_batch(&i.open_batch, NOW + 7).await
    });
    o.ops
}

/// Every (table, column, declared type) of the schema.
async fn schema(c: &mut SqliteConnection) -> Vec<(String, String, String)> {
    let tables: Vec<String> = sqlx::query_scalar(
        "SELECT name FROM sqlite_master WHERE type = 'table'
           AND name NOT LIKE 'sqlite_%' AND name NOT LIKE '_sqlx%' ORDER BY name",
    )
    .fetch_all(&mut *c)
    .await
    .expect("tables");
    let mut out = Vec::new();
    for t in tables {
        let cols: Vec<(String, String)> =
            sqlx::query_as("SELECT name, type FROM pragma_table_info(?) ORDER BY cid")
                .bind(&t)
                .fetch_all(&mut *c)
                .await
                .expect("columns");
        out.extend(cols.into_iter().map(|(n, ty)| (t.clone(), n, ty)));
    }
    out
}

/// Overwrites `table.column` in every row with a value of another storage class. False when
/// SQLite refuses it (an INTEGER PRIMARY KEY holds integers only).
async fn corrupt(path: &Path, table: &str, column: &str, ty: &str) -> bool {
    let opts = SqliteConnectOptions::new()
        .filename(path)
        .foreign_keys(false);
    let mut c = SqliteConnection::connect_with(&opts)
        .await
        .expect("connect");
    sqlx::query("PRAGMA ignore_check_constraints = ON")
        .execute(&mut c)
        .await
        .expect("pragma");
    // Text that is no number stays TEXT in an INTEGER or REAL column; a BLOB is no TEXT; an
    // integer is no BLOB. Each row's value differs (unique keys).
    let value = match ty.to_ascii_uppercase().as_str() {
        "INTEGER" | "REAL" => "'not a number ' || rowid",
        "BLOB" => "rowid + 1000",
        _ => "CAST(rowid AS BLOB)",
    };
    let sql = format!("UPDATE \"{table}\" SET \"{column}\" = {value}");
    let ok = sqlx::query(sqlx::AssertSqlSafe(sql))
        .execute(&mut c)
        .await
        .is_ok();
    c.close().await.expect("close");
    ok
}

fn copy_db(from: &Path, to: &Path) {
    std::fs::copy(from, to).expect("copy");
    for ext in ["-wal", "-shm"] {
        let (f, t) = (
            PathBuf::from(format!("{}{ext}", from.display())),
            PathBuf::from(format!("{}{ext}", to.display())),
        );
        if f.exists() {
            std::fs::copy(f, t).expect("copy");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_type_in_any_column_is_an_error_naming_it_never_a_panic() {
    let dir = tempfile::tempdir().expect("tempdir");
    let template = dir.path().join("template.db");
    let ids = populate(&template).await;
    let columns = {
        let opts = SqliteConnectOptions::new().filename(&template);
        let mut c = SqliteConnection::connect_with(&opts)
            .await
            .expect("connect");
        schema(&mut c).await
    };
    assert!(columns.len() > 100, "{} columns", columns.len());
    let mut panics = Vec::new();
    let mut misnamed = Vec::new();
    let mut unreported = Vec::new();
    let mut refused = BTreeSet::new();
    for (i, (table, column, ty)) in columns.iter().enumerate() {
        let name = format!("{table}.{column}");
        let path = dir.path().join(format!("c{i}.db"));
        copy_db(&template, &path);
        if !corrupt(&path, table, column, ty).await {
            refused.insert(name);
            continue;
        }
        let store = Store::open(&path).await.expect("open a corrupted database");
        let mut named = false;
        for (op, fut) in operations(&store, &ids) {
            match tokio::spawn(fut).await {
                Err(e) if e.is_panic() => panics.push(format!("{name}: {op} panicked")),
                Err(e) => panic!("{op}: {e}"),
                Ok(Ok(())) => {}
                Ok(Err(e)) => {
                    let msg = e.to_string();
                    if msg.contains("is unreadable") {
                        let derived = msg.contains("stored cycle_table.")
                            || DERIVED
                                .iter()
                                .any(|(c, d)| *c == name && msg.contains(&format!("stored {d} ")));
                        if msg.contains(&format!("stored {name} ")) || derived {
                            named = true;
                        } else {
                            misnamed.push(format!("{name}: {op}: {msg}"));
                        }
                    }
                }
            }
        }
        if !named && !SQL_ONLY.contains(&name.as_str()) {
            unreported.push(name);
        }
        store.close().await;
        std::fs::remove_file(&path).ok();
    }
    assert!(panics.is_empty(), "panics:\n{}", panics.join("\n"));
    assert!(misnamed.is_empty(), "misnamed:\n{}", misnamed.join("\n"));
    assert!(
        unreported.is_empty(),
        "columns no read reported:\n{}",
        unreported.join("\n")
    );
    // Only the rowid aliases (INTEGER PRIMARY KEY) refuse another type, and the held-out flag,
    // which a trigger keeps from ever changing.
    let rowids = [
        "critical_picks.scene_id",
        "scene_scenarios.scene_id",
        "scenes.holdout",
        "scenes.id",
        "shard_results.shard_id",
        "shards.id",
    ];
    assert_eq!(refused, rowids.iter().map(|c| c.to_string()).collect());
}
