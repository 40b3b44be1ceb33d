//! Batches, their scenes and shards: the atomic insert of a validated batch (with the
//! idempotency check), reads for GetBatch/ListBatches/WatchBatch, and cancellation.

use sqlx::{QueryBuilder, Row, Sqlite, SqliteConnection};

use super::{Store, corrupt};
use crate::error::{Error, Result};
use crate::ids::{BatchId, JobId, PolicyVersion, RoundId, SceneId};
use crate::settings::BatchSettings;
use drfsearch_sim::TrackId;

/// One validated scene, ready to store.
#[derive(Debug, Clone)]
pub struct NewScene {
    pub dataset_path: Option<String>,
    pub scene_index: u64,
    pub start_frame: u64,
    /// `drfsearch_sim::scenario::Scenario` as JSON.
    pub scenario_json: String,
    /// The DRF agents, nearest first (none for a log-replay scene).
    pub agents: Vec<TrackId>,
    /// The combinations to unroll, ascending and distinct, each below 2^agents; None: all.
    pub combinations: Option<Vec<u64>>,
    /// No DRF agents: the log alone, one unroll (combination 0).
    pub log_replay: bool,
    /// The augmentation job whose critical scenario this validation scene re-runs.
    pub validates_job: Option<JobId>,
}

impl NewScene {
    /// The combination indices this scene unrolls, as shard-sized ranges.
    pub fn shard_ranges(&self, shard_size: u64) -> Vec<(u64, u64)> {
        let all = [(
            0,
            if self.log_replay {
                1
            } else {
                1u64 << self.agents.len()
            },
        )];
        let runs: Vec<(u64, u64)> = match &self.combinations {
            None => all.to_vec(),
            // Consecutive indices make one run: a listed range is as cheap as a full one.
            Some(list) => list.iter().fold(Vec::new(), |mut runs, &c| {
                match runs.last_mut() {
                    Some((_, hi)) if *hi == c => *hi = c + 1,
                    _ => runs.push((c, c + 1)),
                }
                runs
            }),
        };
        runs.into_iter()
            .flat_map(|(lo, hi)| {
                (lo..hi)
                    .step_by(shard_size as usize)
                    .map(move |a| (a, (a + shard_size).min(hi)))
            })
            .collect()
    }

    /// How many combinations this scene unrolls.
    pub fn total_combinations(&self) -> u64 {
        match (&self.combinations, self.log_replay) {
            (_, true) => 1,
            (Some(list), false) => list.len() as u64,
            (None, false) => 1u64 << self.agents.len(),
        }
    }
}

/// Why the coordinator itself submitted a batch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BatchOrigin {
    pub round: RoundId,
    pub purpose: BatchPurpose,
}

/// What a round's batch is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BatchPurpose {
    /// Critical and log-replay scenes of the round's jobs.
    Validation,
    /// The child's fresh exhaustive search.
    Search,
}

impl BatchPurpose {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Validation => "validation",
            Self::Search => "search",
        }
    }
}

/// A validated batch, ready to store.
#[derive(Debug, Clone)]
pub struct NewBatch {
    pub id: BatchId,
    pub label: String,
    pub policy_version: PolicyVersion,
    pub idempotency_key: Option<String>,
    /// SHA-256 of the request body without its idempotency key.
    pub request_sha256: String,
    pub settings: BatchSettings,
    pub scenes: Vec<NewScene>,
    /// Combinations per shard.
    pub shard_size: u64,
    /// Set for the batches a training round submits.
    pub origin: Option<BatchOrigin>,
    /// Whether complete scenes queue an augmentation job for their critical pick.
    pub augment: bool,
}

/// What `insert_batch` did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InsertedBatch {
    pub batch_id: BatchId,
    pub scene_ids: Vec<SceneId>,
    pub total_combinations: u64,
    /// True when the idempotency key had already created this batch.
    pub deduplicated: bool,
}

/// Lifecycle of a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BatchStatus {
    Pending,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl BatchStatus {
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "pending" => Self::Pending,
            "running" => Self::Running,
            "succeeded" => Self::Succeeded,
            "failed" => Self::Failed,
            "cancelled" => Self::Cancelled,
            _ => return None,
        })
    }
    pub fn is_terminal(&self) -> bool {
        matches!(self, Self::Succeeded | Self::Failed | Self::Cancelled)
    }
}

/// A batch with its progress counts.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchRow {
    pub id: BatchId,
    pub label: String,
    pub status: BatchStatus,
    pub policy_version: String,
    pub agents: u32,
    pub steps: u32,
    pub total_combinations: u64,
    pub done_combinations: u64,
    pub error: Option<String>,
    pub created_ms: i64,
    pub updated_ms: i64,
    pub scenes: u32,
    pub scenes_complete: u32,
    pub scenes_failed: u32,
    pub shards: u32,
    pub shards_pending: u32,
    pub shards_leased: u32,
    pub shards_done: u32,
    pub shards_failed: u32,
    pub shards_cancelled: u32,
}

/// A scene with its critical pick, if any.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneRow {
    pub id: SceneId,
    pub batch_id: BatchId,
    pub position: u32,
    pub status: String,
    pub dataset_path: Option<String>,
    pub scene_index: u64,
    pub start_frame: u64,
    pub agents: Vec<u64>,
    pub total_combinations: u64,
    pub done_combinations: u64,
    pub error: Option<String>,
    pub updated_ms: i64,
    pub critical: Option<CriticalRow>,
    /// The listed combinations (None: all 2^M).
    pub combinations: Option<Vec<u64>>,
    pub log_replay: bool,
}

/// A scene's critical pick and the augmentation job made from it.
#[derive(Debug, Clone, PartialEq)]
pub struct CriticalRow {
    pub combination: u64,
    pub cost: f64,
    pub distance: f64,
    pub accidents: u32,
    pub job_id: Option<String>,
}

const BATCH_SELECT: &str = "
SELECT b.id, b.label, b.status, b.policy_version, b.agents, b.steps, b.total_combinations,
       b.error, b.created_ms, b.updated_ms,
       (SELECT COALESCE(SUM(done_combinations), 0) FROM scenes WHERE batch_id = b.id) AS done_c,
       (SELECT COUNT(*) FROM scenes WHERE batch_id = b.id) AS n_scenes,
       (SELECT COUNT(*) FROM scenes WHERE batch_id = b.id AND status = 'complete') AS n_complete,
       (SELECT COUNT(*) FROM scenes WHERE batch_id = b.id AND status = 'failed') AS n_failed,
       (SELECT COUNT(*) FROM shards WHERE batch_id = b.id) AS n_shards,
       (SELECT COUNT(*) FROM shards WHERE batch_id = b.id AND status = 'pending') AS s_pending,
       (SELECT COUNT(*) FROM shards WHERE batch_id = b.id AND status = 'leased') AS s_leased,
       (SELECT COUNT(*) FROM shards WHERE batch_id = b.id AND status = 'done') AS s_done,
       (SELECT COUNT(*) FROM shards WHERE batch_id = b.id AND status = 'failed') AS s_failed,
       (SELECT COUNT(*) FROM shards WHERE batch_id = b.id AND status = 'cancelled') AS s_cancelled
FROM batches b";

const SCENE_SELECT: &str = "
SELECT s.id, s.batch_id, s.position, s.status, s.dataset_path, s.scene_index, s.start_frame,
       s.agent_track_ids, s.total_combinations, s.done_combinations, s.error, s.updated_ms,
       s.combinations AS listed, s.log_replay, p.combination, p.cost, p.distance, p.accidents, j.id AS job_id
FROM scenes s
LEFT JOIN critical_picks p ON p.scene_id = s.id
LEFT JOIN augmentation_jobs j ON j.scene_id = s.id";

fn batch_row(r: &sqlx::sqlite::SqliteRow) -> Result<BatchRow> {
    let get = |e: sqlx::Error| Error::Database {
        operation: "reading a batch",
        source: e,
    };
    let id: String = r.try_get("id").map_err(get)?;
    let status: String = r.try_get("status").map_err(get)?;
    let n = |c: &str| -> Result<u32> { Ok(r.try_get::<i64, _>(c).map_err(get)? as u32) };
    Ok(BatchRow {
        status: BatchStatus::parse(&status).ok_or_else(|| corrupt("batch", &id, &status))?,
        label: r.try_get("label").map_err(get)?,
        policy_version: r.try_get("policy_version").map_err(get)?,
        agents: n("agents")?,
        steps: n("steps")?,
        total_combinations: r.try_get::<i64, _>("total_combinations").map_err(get)? as u64,
        done_combinations: r.try_get::<i64, _>("done_c").map_err(get)? as u64,
        error: r.try_get("error").map_err(get)?,
        created_ms: r.try_get("created_ms").map_err(get)?,
        updated_ms: r.try_get("updated_ms").map_err(get)?,
        scenes: n("n_scenes")?,
        scenes_complete: n("n_complete")?,
        scenes_failed: n("n_failed")?,
        shards: n("n_shards")?,
        shards_pending: n("s_pending")?,
        shards_leased: n("s_leased")?,
        shards_done: n("s_done")?,
        shards_failed: n("s_failed")?,
        shards_cancelled: n("s_cancelled")?,
        id: BatchId(id),
    })
}

fn scene_row(r: &sqlx::sqlite::SqliteRow) -> Result<SceneRow> {
    let get = |e: sqlx::Error| Error::Database {
        operation: "reading a scene",
        source: e,
    };
    let id: i64 = r.try_get("id").map_err(get)?;
    let agents_json: String = r.try_get("agent_track_ids").map_err(get)?;
    let agents: Vec<u64> =
        serde_json::from_str(&agents_json).map_err(|e| corrupt("scene", id, e))?;
    let combination: Option<i64> = r.try_get("combination").map_err(get)?;
    let critical = match combination {
        Some(c) => Some(CriticalRow {
            combination: c as u64,
            cost: r.try_get("cost").map_err(get)?,
            distance: r.try_get("distance").map_err(get)?,
            accidents: r.try_get::<i64, _>("accidents").map_err(get)? as u32,
            job_id: r.try_get("job_id").map_err(get)?,
        }),
        None => None,
    };
    let listed: Option<String> = r.try_get("listed").map_err(get)?;
    let combinations = match listed {
        Some(l) => Some(
            serde_json::from_str::<Vec<u64>>(&l)
                .map_err(|e| corrupt("scene combinations", id, e))?,
        ),
        None => None,
    };
    Ok(SceneRow {
        id: SceneId(id),
        batch_id: BatchId(r.try_get("batch_id").map_err(get)?),
        position: r.try_get::<i64, _>("position").map_err(get)? as u32,
        status: r.try_get("status").map_err(get)?,
        dataset_path: r.try_get("dataset_path").map_err(get)?,
        scene_index: r.try_get::<i64, _>("scene_index").map_err(get)? as u64,
        start_frame: r.try_get::<i64, _>("start_frame").map_err(get)? as u64,
        agents,
        total_combinations: r.try_get::<i64, _>("total_combinations").map_err(get)? as u64,
        done_combinations: r.try_get::<i64, _>("done_combinations").map_err(get)? as u64,
        error: r.try_get("error").map_err(get)?,
        combinations,
        log_replay: r.try_get::<bool, _>("log_replay").map_err(get)?,
        updated_ms: r.try_get("updated_ms").map_err(get)?,
        critical,
    })
}

/// The batch an idempotency key created and that request's hash.
async fn by_key(c: &mut SqliteConnection, key: &str) -> Result<Option<(BatchId, String)>> {
    let row = sqlx::query("SELECT id, request_sha256 FROM batches WHERE idempotency_key = ?")
        .bind(key)
        .fetch_optional(&mut *c)
        .await
        .map_err(Error::db("looking up an idempotency key"))?;
    Ok(row.map(|r| (BatchId(r.get("id")), r.get("request_sha256"))))
}

async fn scene_ids(c: &mut SqliteConnection, batch: &BatchId) -> Result<Vec<SceneId>> {
    let rows = sqlx::query("SELECT id FROM scenes WHERE batch_id = ? ORDER BY position")
        .bind(&batch.0)
        .fetch_all(&mut *c)
        .await
        .map_err(Error::db("listing a batch's scenes"))?;
    Ok(rows.iter().map(|r| SceneId(r.get("id"))).collect())
}

impl Store {
    /// The earlier batch of an idempotency key when the body matches; `AlreadyExists` when the
    /// key was used with a different body; `None` for a new key.
    pub async fn find_idempotent(&self, key: &str, sha: &str) -> Result<Option<InsertedBatch>> {
        let mut c = self
            .pool
            .acquire()
            .await
            .map_err(Error::db("acquiring a connection"))?;
        existing(&mut c, key, sha).await
    }

    /// Stores a validated batch, its scenes and its shards in one transaction. Returns the
    /// existing batch for a repeated idempotency key with the same body.
    pub async fn insert_batch(&self, b: &NewBatch, now: i64) -> Result<InsertedBatch> {
        let mut tx = self.write().await?;
        if let Some(key) = &b.idempotency_key
            && let Some(found) = existing(&mut tx, key, &b.request_sha256).await?
        {
            return Ok(found);
        }
        let policy = sqlx::query("SELECT 1 FROM policies WHERE version = ?")
            .bind(&b.policy_version.0)
            .fetch_optional(&mut *tx)
            .await
            .map_err(Error::db("checking the policy version"))?;
        if policy.is_none() {
            return Err(Error::NotFound {
                kind: "policy version",
                id: b.policy_version.0.clone(),
            });
        }
        let settings =
            serde_json::to_string(&b.settings).map_err(|e| Error::Internal(e.to_string()))?;
        let total: u64 = b.scenes.iter().map(NewScene::total_combinations).sum();
        sqlx::query(
            "INSERT INTO batches (id, label, status, policy_version, idempotency_key,
                 request_sha256, settings_json, agents, steps, total_combinations, created_ms,
                 updated_ms, round_id, purpose, augment)
             VALUES (?, ?, 'pending', ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&b.id.0)
        .bind(&b.label)
        .bind(&b.policy_version.0)
        .bind(&b.idempotency_key)
        .bind(&b.request_sha256)
        .bind(settings)
        .bind(b.settings.selection.agents as i64)
        .bind(b.settings.steps as i64)
        .bind(total as i64)
        .bind(now)
        .bind(now)
        .bind(b.origin.as_ref().map(|o| o.round.0.as_str()))
        .bind(b.origin.as_ref().map_or("search", |o| o.purpose.as_str()))
        .bind(b.augment)
        .execute(&mut *tx)
        .await
        .map_err(Error::db("inserting a batch"))?;
        let mut ids = Vec::with_capacity(b.scenes.len());
        for (pos, s) in b.scenes.iter().enumerate() {
            let agents: Vec<u64> = s.agents.iter().map(|a| a.0).collect();
            let combos = s.total_combinations();
            let listed = match &s.combinations {
                Some(l) => {
                    Some(serde_json::to_string(l).map_err(|e| Error::Internal(e.to_string()))?)
                }
                None => None,
            };
            let id: i64 = sqlx::query_scalar(
                "INSERT INTO scenes (batch_id, position, status, dataset_path, scene_index,
                     start_frame, agent_track_ids, total_combinations, created_ms, updated_ms,
                     combinations, log_replay, validates_job)
                 VALUES (?, ?, 'pending', ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
            )
            .bind(&b.id.0)
            .bind(pos as i64)
            .bind(&s.dataset_path)
            .bind(s.scene_index as i64)
            .bind(s.start_frame as i64)
            .bind(serde_json::to_string(&agents).map_err(|e| Error::Internal(e.to_string()))?)
            .bind(combos as i64)
            .bind(now)
            .bind(now)
            .bind(listed)
            .bind(s.log_replay)
            .bind(s.validates_job.as_ref().map(|j| j.0.as_str()))
            .fetch_one(&mut *tx)
            .await
            .map_err(Error::db("inserting a scene"))?;
            sqlx::query("INSERT INTO scene_scenarios (scene_id, scenario_json) VALUES (?, ?)")
                .bind(id)
                .bind(&s.scenario_json)
                .execute(&mut *tx)
                .await
                .map_err(Error::db("inserting a scene's scenario window"))?;
            let ranges = s.shard_ranges(b.shard_size);
            for chunk in ranges.chunks(500) {
                let mut q: QueryBuilder<Sqlite> = QueryBuilder::new(
                    "INSERT INTO shards (scene_id, batch_id, combination_start, combination_end,
                         status, updated_ms) ",
                );
                q.push_values(chunk, |mut row, (lo, hi)| {
                    row.push_bind(id)
                        .push_bind(&b.id.0)
                        .push_bind(*lo as i64)
                        .push_bind(*hi as i64)
                        .push_bind("pending")
                        .push_bind(now);
                });
                q.build()
                    .execute(&mut *tx)
                    .await
                    .map_err(Error::db("inserting shards"))?;
            }
            ids.push(SceneId(id));
        }
        tx.commit().await.map_err(Error::db("committing a batch"))?;
        Ok(InsertedBatch {
            batch_id: b.id.clone(),
            scene_ids: ids,
            total_combinations: total,
            deduplicated: false,
        })
    }

    /// One batch with its progress.
    pub async fn batch(&self, id: &BatchId) -> Result<BatchRow> {
        let sql = format!("{BATCH_SELECT} WHERE b.id = ?");
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(&id.0)
            .fetch_optional(&self.pool)
            .await
            .map_err(Error::db("reading a batch"))?;
        match row {
            Some(r) => batch_row(&r),
            None => Err(Error::NotFound {
                kind: "batch",
                id: id.0.clone(),
            }),
        }
    }

    /// Batches newest first; `after` is the (created_ms, id) of the last one of the previous
    /// page.
    pub async fn list_batches(
        &self,
        limit: u32,
        after: Option<(i64, String)>,
    ) -> Result<Vec<BatchRow>> {
        let (ms, id) = after.unwrap_or((i64::MAX, String::new()));
        let sql = format!(
            "{BATCH_SELECT} WHERE (b.created_ms < ?1 OR (b.created_ms = ?1 AND b.id < ?2) OR ?2 = '')
             ORDER BY b.created_ms DESC, b.id DESC LIMIT ?3"
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(ms)
            .bind(id)
            .bind(limit as i64)
            .fetch_all(&self.pool)
            .await
            .map_err(Error::db("listing batches"))?;
        rows.iter().map(batch_row).collect()
    }

    /// The resolved settings a batch was accepted with.
    pub async fn batch_settings(&self, id: &BatchId) -> Result<BatchSettings> {
        let json: Option<String> =
            sqlx::query_scalar("SELECT settings_json FROM batches WHERE id = ?")
                .bind(&id.0)
                .fetch_optional(&self.pool)
                .await
                .map_err(Error::db("reading batch settings"))?;
        let json = json.ok_or_else(|| Error::NotFound {
            kind: "batch",
            id: id.0.clone(),
        })?;
        serde_json::from_str(&json).map_err(|e| corrupt("batch settings", &id.0, e))
    }

    /// A batch's scenes in submission order.
    pub async fn scenes(&self, batch: &BatchId) -> Result<Vec<SceneRow>> {
        let sql = format!("{SCENE_SELECT} WHERE s.batch_id = ? ORDER BY s.position");
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(&batch.0)
            .fetch_all(&self.pool)
            .await
            .map_err(Error::db("reading scenes"))?;
        rows.iter().map(scene_row).collect()
    }

    /// One scene.
    pub async fn scene(&self, id: SceneId) -> Result<SceneRow> {
        let sql = format!("{SCENE_SELECT} WHERE s.id = ?");
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(id.0)
            .fetch_optional(&self.pool)
            .await
            .map_err(Error::db("reading a scene"))?;
        match row {
            Some(r) => scene_row(&r),
            None => Err(Error::NotFound {
                kind: "scene",
                id: id.to_string(),
            }),
        }
    }

    /// Cancels a batch's unfinished work; finished batches are left as they are.
    pub async fn cancel_batch(&self, id: &BatchId, now: i64) -> Result<()> {
        let mut tx = self.write().await?;
        let status: Option<String> = sqlx::query_scalar("SELECT status FROM batches WHERE id = ?")
            .bind(&id.0)
            .fetch_optional(&mut *tx)
            .await
            .map_err(Error::db("reading a batch"))?;
        let status = status.ok_or_else(|| Error::NotFound {
            kind: "batch",
            id: id.0.clone(),
        })?;
        if BatchStatus::parse(&status).is_some_and(|s| s.is_terminal()) {
            return Ok(());
        }
        for sql in [
            "UPDATE shards SET status = 'cancelled', lease_owner = NULL, lease_deadline_ms = NULL,
                 updated_ms = ?2 WHERE batch_id = ?1 AND status IN ('pending', 'leased')",
            "UPDATE scenes SET status = 'cancelled', updated_ms = ?2
                 WHERE batch_id = ?1 AND status IN ('pending', 'running')",
            "UPDATE batches SET status = 'cancelled', updated_ms = ?2 WHERE id = ?1",
        ] {
            sqlx::query(sql)
                .bind(&id.0)
                .bind(now)
                .execute(&mut *tx)
                .await
                .map_err(Error::db("cancelling a batch"))?;
        }
        tx.commit().await.map_err(Error::db("cancelling a batch"))?;
        Ok(())
    }
}

async fn existing(c: &mut SqliteConnection, key: &str, sha: &str) -> Result<Option<InsertedBatch>> {
    let Some((id, stored)) = by_key(c, key).await? else {
        return Ok(None);
    };
    if stored != sha {
        return Err(Error::AlreadyExists {
            kind: "idempotency key",
            id: key.to_string(),
            reason: format!("it created batch {id} with a different request body"),
        });
    }
    let total: i64 = sqlx::query_scalar("SELECT total_combinations FROM batches WHERE id = ?")
        .bind(&id.0)
        .fetch_one(&mut *c)
        .await
        .map_err(Error::db("reading a batch"))?;
    let scene_ids = scene_ids(c, &id).await?;
    Ok(Some(InsertedBatch {
        batch_id: id,
        scene_ids,
        total_combinations: total as u64,
        deduplicated: true,
    }))
}

/// Finishes a batch whose scenes have all ended: `succeeded`, or `failed` with the first failed
/// scene's error. Called inside the write transaction that ended a scene.
pub(crate) async fn finish_batch_if_done(
    c: &mut SqliteConnection,
    batch: &str,
    now: i64,
) -> Result<bool> {
    let row = sqlx::query(
        "SELECT SUM(status IN ('pending', 'running')) AS open,
                SUM(status = 'failed') AS failed,
                (SELECT error FROM scenes WHERE batch_id = ?1 AND status = 'failed'
                 ORDER BY position LIMIT 1) AS error
         FROM scenes WHERE batch_id = ?1",
    )
    .bind(batch)
    .fetch_one(&mut *c)
    .await
    .map_err(Error::db("checking batch completion"))?;
    let open: i64 = row
        .try_get::<Option<i64>, _>("open")
        .ok()
        .flatten()
        .unwrap_or(0);
    if open > 0 {
        return Ok(false);
    }
    let failed: i64 = row
        .try_get::<Option<i64>, _>("failed")
        .ok()
        .flatten()
        .unwrap_or(0);
    let error: Option<String> = row.try_get("error").ok().flatten();
    let status = if failed > 0 { "failed" } else { "succeeded" };
    sqlx::query(
        "UPDATE batches SET status = ?, error = ?, updated_ms = ?
         WHERE id = ? AND status IN ('pending', 'running')",
    )
    .bind(status)
    .bind(error)
    .bind(now)
    .bind(batch)
    .execute(&mut *c)
    .await
    .map_err(Error::db("finishing a batch"))?;
    Ok(true)
}
