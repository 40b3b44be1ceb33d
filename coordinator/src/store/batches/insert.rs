//! Storing a validated batch: the batch row (settings as the prost-encoded `SearchSettings`
//! that GetBatch returns), one row per scene with its scenario window (a prost-encoded
//! `Scenario`, exactly what leases carry), and its shards, all in one transaction so a batch
//! is either entirely there or not at all. A repeated idempotency key with the same body
//! returns the batch it created; with another body it is refused.

use drfsearch_proto::v1 as pb;
use prost::Message;
use sqlx::{QueryBuilder, Row, Sqlite, SqliteConnection};

use super::{BatchStatus, SceneStatus, ShardStatus};
use crate::error::{Error, Result};
use crate::ids::{BatchId, PolicyVersion, SceneId};
use crate::settings::BatchSettings;
use crate::store::Store;
use drfsearch_sim::TrackId;

/// One validated scene, ready to store.
#[derive(Debug, Clone)]
pub struct NewScene {
    pub dataset_path: Option<String>,
    pub scene_index: u64,
    pub start_frame: u64,
    /// The scenario window as the prost-encoded `drfsearch.v1.Scenario` sent in leases
    /// (`pb::Scenario::from(&scenario).encode_to_vec()`).
    pub scenario_pb: Vec<u8>,
    /// The DRF agents, nearest first.
    pub agents: Vec<TrackId>,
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
        // The settings as GetBatch states them (every field explicit), encoded before the
        // write lock is taken.
        let settings = pb::SearchSettings::from(&b.settings).encode_to_vec();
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
        let total: u64 = b.scenes.iter().map(|s| 1u64 << s.agents.len()).sum();
        sqlx::query(
            "INSERT INTO batches (id, label, status, policy_version, idempotency_key,
                 request_sha256, settings_pb, keep_series, agents, steps, total_combinations,
                 created_ms, updated_ms)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&b.id.0)
        .bind(&b.label)
        .bind(BatchStatus::Pending)
        .bind(&b.policy_version.0)
        .bind(&b.idempotency_key)
        .bind(&b.request_sha256)
        .bind(settings)
        .bind(b.settings.keep_series.map(i64::from))
        .bind(b.settings.selection.agents as i64)
        .bind(b.settings.steps as i64)
        .bind(total as i64)
        .bind(now)
        .bind(now)
        .execute(&mut *tx)
        .await
        .map_err(Error::db("inserting a batch"))?;
        let mut ids = Vec::with_capacity(b.scenes.len());
        for (pos, s) in b.scenes.iter().enumerate() {
            let agents: Vec<u64> = s.agents.iter().map(|a| a.0).collect();
            let combos = 1u64 << agents.len();
            let id: i64 = sqlx::query_scalar(
                "INSERT INTO scenes (batch_id, position, status, dataset_path, scene_index,
                     start_frame, agent_track_ids, total_combinations, created_ms, updated_ms)
                 VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
            )
            .bind(&b.id.0)
            .bind(pos as i64)
            .bind(SceneStatus::Pending)
            .bind(&s.dataset_path)
            .bind(s.scene_index as i64)
            .bind(s.start_frame as i64)
            .bind(serde_json::to_string(&agents).map_err(|e| Error::Internal(e.to_string()))?)
            .bind(combos as i64)
            .bind(now)
            .bind(now)
            .fetch_one(&mut *tx)
            .await
            .map_err(Error::db("inserting a scene"))?;
            sqlx::query("INSERT INTO scene_scenarios (scene_id, scenario_pb) VALUES (?, ?)")
                .bind(id)
                .bind(s.scenario_pb.as_slice())
                .execute(&mut *tx)
                .await
                .map_err(Error::db("inserting a scene's scenario window"))?;
            let ranges: Vec<(u64, u64)> = (0..combos)
                .step_by(b.shard_size as usize)
                .map(|lo| (lo, (lo + b.shard_size).min(combos)))
                .collect();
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
                        .push_bind(ShardStatus::Pending)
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
}
