//! Storing a validated batch: the batch row (settings as the prost-encoded `SearchSettings`
//! that GetBatch returns), one row per scene with its scenario window (a prost-encoded
//! `Scenario`, exactly what leases carry; for a dataset reference only the hash of the window
//! it names, [`StoredWindow`]), and its shards, all in one transaction so a batch
//! is either entirely there or not at all. A repeated idempotency key with the same body
//! returns the batch it created; with another body it is refused.

use drfsearch_proto::v1 as pb;
use prost::Message;
use sqlx::{QueryBuilder, Sqlite, SqliteConnection};

use super::quota::ClientQuota;
use super::{BatchStatus, SceneStatus, ShardStatus};
use crate::error::{Error, Result};
use crate::ids::{BatchId, JobId, PolicyVersion, RoundId, SceneId};
use crate::settings::BatchSettings;
use crate::store::{Columns, Store, corrupt, read_error};
use drfsearch_sim::TrackId;

/// One validated scene, ready to store.
#[derive(Debug, Clone)]
pub struct NewScene {
    pub dataset_path: Option<String>,
    pub scene_index: u64,
    pub start_frame: u64,
    /// The scenario window, or for a dataset reference the hash of the one it names.
    pub window: StoredWindow,
    /// The DRF agents, nearest first (none for a log-replay scene).
    pub agents: Vec<TrackId>,
    /// The combinations to unroll, ascending and distinct, each below 2^agents; None: all.
    pub combinations: Option<Vec<u64>>,
    /// No DRF agents: the log alone, one unroll (combination 0).
    pub log_replay: bool,
    /// The augmentation job whose critical scenario this validation scene re-runs.
    pub validates_job: Option<JobId>,
    /// A held-out validation window: searched, never an augmentation job.
    pub holdout: bool,
    /// The held-out scene this scene of a round's batch re-runs.
    pub validates_scene: Option<SceneId>,
}

/// How a scene's window is stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StoredWindow {
    /// The window as the prost-encoded `drfsearch.v1.Scenario` sent in leases
    /// (`pb::Scenario::from(&scenario).encode_to_vec()`): windows sent inline, and copies of
    /// them.
    Bytes(Vec<u8>),
    /// A window cut from the scene's dataset reference (its `dataset_path`, `scene_index` and
    /// `start_frame`, with the batch's window settings), cut again whenever it is needed; only
    /// the SHA-256 (hex) of its prost encoding as cut at submit is stored, to check that the
    /// dataset still gives the same window.
    Dataset { sha256: String },
}

impl StoredWindow {
    /// The window of a row that joins `scene_scenarios` (its `scenario_pb` and
    /// `window_sha256`): exactly one of the two is set.
    pub(crate) fn read(row: &Columns<'_>, scene: SceneId) -> Result<Self> {
        let w = row.from("scene_scenarios");
        match (
            w.get::<Option<Vec<u8>>>("scenario_pb")?,
            w.get::<Option<String>>("window_sha256")?,
        ) {
            (Some(bytes), None) => Ok(StoredWindow::Bytes(bytes)),
            (None, Some(sha256)) => Ok(StoredWindow::Dataset { sha256 }),
            (Some(_), Some(_)) => Err(corrupt(
                "scene_scenarios",
                "window_sha256",
                scene,
                "set beside the window's bytes",
            )),
            (None, None) => Err(corrupt(
                "scene_scenarios",
                "scenario_pb",
                scene,
                "NULL without a window_sha256",
            )),
        }
    }
}

/// How a scene's combinations are cut into shards, the units of a lease. Combinations share
/// worlds only within one unroll (docs/DETERMINISM.md, "Exact state sharing"), so a scene is cut as little
/// as its expected work allows: one shard, unless 2^M x steps is above
/// `max_combination_steps` or 2^M above `max_combinations`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShardSizing {
    /// Most combinations per shard (`None`: only the work bounds it).
    pub max_combinations: Option<u64>,
    /// Most combination steps (combinations x the window's steps) per shard.
    pub max_combination_steps: u64,
}

impl ShardSizing {
    /// Combinations per shard for windows of `steps` steps: the largest power of two whose
    /// work is within `max_combination_steps` (so a scene's shards are aligned, equal halves,
    /// quarters, ... of its 2^M, as an in-process search's batches are), and at most
    /// `max_combinations`; at least 1.
    pub fn combinations(&self, steps: usize) -> u64 {
        let by_work = (self.max_combination_steps / steps.max(1) as u64).max(1);
        let by_work = 1u64 << (63 - by_work.leading_zeros());
        self.max_combinations
            .map_or(by_work, |m| m.clamp(1, by_work))
    }
}

impl NewScene {
    /// The combination indices this scene unrolls, as ranges of at most `shard_size`.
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
    /// How scenes are cut into shards.
    pub shard_sizing: ShardSizing,
    /// Set for the batches a training round submits.
    pub origin: Option<BatchOrigin>,
    /// Whether complete scenes queue an augmentation job for their critical pick (never a
    /// held-out one's).
    pub augment: bool,
    /// The lineage's cycle settings (stored as `batches.cycle_pb`), for a user's batch that set
    /// them and the searches its rounds submit.
    pub cycle: Option<pb::CycleSettings>,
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
    let Some(row) = row else { return Ok(None) };
    let r = Columns::of("batches", &row);
    Ok(Some((BatchId(r.get("id")?), r.get("request_sha256")?)))
}

async fn scene_ids(c: &mut SqliteConnection, batch: &BatchId) -> Result<Vec<SceneId>> {
    let rows = sqlx::query("SELECT id FROM scenes WHERE batch_id = ? ORDER BY position")
        .bind(&batch.0)
        .fetch_all(&mut *c)
        .await
        .map_err(Error::db("listing a batch's scenes"))?;
    rows.iter()
        .map(|r| Ok(SceneId(Columns::of("scenes", r).get("id")?)))
        .collect()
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
        .map_err(read_error(
            "batches",
            "total_combinations",
            "reading a batch",
        ))?;
    let total = u64::try_from(total).map_err(|_| {
        corrupt(
            "batches",
            "total_combinations",
            &id.0,
            format!("{total} is negative"),
        )
    })?;
    let scene_ids = scene_ids(c, &id).await?;
    Ok(Some(InsertedBatch {
        batch_id: id,
        scene_ids,
        total_combinations: total,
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
        self.insert(b, now, None).await
    }

    /// [`Store::insert_batch`], for `quota`'s client when given (checked and recorded).
    pub(super) async fn insert(
        &self,
        b: &NewBatch,
        now: i64,
        quota: Option<&ClientQuota>,
    ) -> Result<InsertedBatch> {
        // The settings as GetBatch states them (every field explicit), encoded before the
        // write lock is taken.
        let settings = pb::SearchSettings::from(&b.settings).encode_to_vec();
        let cycle = b.cycle.as_ref().map(Message::encode_to_vec);
        let mut tx = self.write_client().await?;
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
        let total: u64 = b.scenes.iter().map(NewScene::total_combinations).sum();
        if let Some(q) = quota {
            super::quota::check(&mut tx, q, total).await?;
        }
        sqlx::query(
            "INSERT INTO batches (id, label, status, policy_version, idempotency_key,
                 request_sha256, settings_pb, keep_series, agents, steps, total_combinations,
                 created_ms, updated_ms, round_id, purpose, augment, cycle_pb, client_key)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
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
        .bind(b.origin.as_ref().map(|o| o.round.0.as_str()))
        .bind(b.origin.as_ref().map_or("search", |o| o.purpose.as_str()))
        .bind(b.augment)
        .bind(cycle)
        .bind(quota.map(|q| q.client.0.to_vec()))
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
                     combinations, log_replay, validates_job, holdout, validates_scene)
                 VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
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
            .bind(listed)
            .bind(s.log_replay)
            .bind(s.validates_job.as_ref().map(|j| j.0.as_str()))
            .bind(s.holdout)
            .bind(s.validates_scene.map(|id| id.0))
            .fetch_one(&mut *tx)
            .await
            .map_err(Error::db("inserting a scene"))?;
            let (bytes, sha256) = match &s.window {
                StoredWindow::Bytes(b) => (Some(b.as_slice()), None),
                StoredWindow::Dataset { sha256 } => (None, Some(sha256.as_str())),
            };
            sqlx::query(
                "INSERT INTO scene_scenarios (scene_id, scenario_pb, window_sha256) VALUES (?, ?, ?)",
            )
                .bind(id)
                .bind(bytes)
                .bind(sha256)
                .execute(&mut *tx)
                .await
                .map_err(Error::db("inserting a scene's scenario window"))?;
            let ranges = s.shard_ranges(b.shard_sizing.combinations(b.settings.steps));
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
