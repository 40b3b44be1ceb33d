//! The read models of batches and scenes: a batch with its progress counts (GetBatch,
//! ListBatches, WatchBatch), its scenes with their critical picks, and the settings it was
//! accepted with. Reads go to the pool, never through the writer gate.

use super::{BatchStatus, SceneStatus};
use crate::error::{Error, Result};
use crate::ids::{BatchId, SceneId};
use crate::store::{Columns, Store, corrupt, read_error};
use drfsearch_proto::v1 as pb;
use prost::Message;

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
    /// The work of the batch's done shards, as their workers reported it (shards done
    /// before workers reported it count 0).
    pub combination_steps: u64,
    pub worlds_stepped: u64,
    pub policy_calls: u64,
}

/// A scene with its critical pick, if any.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneRow {
    pub id: SceneId,
    pub batch_id: BatchId,
    pub position: u32,
    pub status: SceneStatus,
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
       (SELECT COALESCE(SUM(done_combinations), 0) FROM scenes WHERE batch_id = b.id)
           AS done_combinations,
       (SELECT COUNT(*) FROM scenes WHERE batch_id = b.id) AS n_scenes,
       (SELECT COUNT(*) FROM scenes WHERE batch_id = b.id AND status = 'complete') AS n_complete,
       (SELECT COUNT(*) FROM scenes WHERE batch_id = b.id AND status = 'failed') AS n_failed,
       (SELECT COUNT(*) FROM shards WHERE batch_id = b.id) AS n_shards,
       (SELECT COUNT(*) FROM shards WHERE batch_id = b.id AND status = 'pending') AS s_pending,
       (SELECT COUNT(*) FROM shards WHERE batch_id = b.id AND status = 'leased') AS s_leased,
       (SELECT COUNT(*) FROM shards WHERE batch_id = b.id AND status = 'done') AS s_done,
       (SELECT COUNT(*) FROM shards WHERE batch_id = b.id AND status = 'failed') AS s_failed,
       (SELECT COUNT(*) FROM shards WHERE batch_id = b.id AND status = 'cancelled') AS s_cancelled,
       (SELECT COALESCE(SUM(combination_steps), 0) FROM shards
           WHERE batch_id = b.id AND status = 'done') AS combination_steps,
       (SELECT COALESCE(SUM(worlds_stepped), 0) FROM shards
           WHERE batch_id = b.id AND status = 'done') AS worlds_stepped,
       (SELECT COALESCE(SUM(policy_calls), 0) FROM shards
           WHERE batch_id = b.id AND status = 'done') AS policy_calls
FROM batches b";

const SCENE_SELECT: &str = "
SELECT s.id, s.batch_id, s.position, s.status, s.dataset_path, s.scene_index, s.start_frame,
       s.agent_track_ids, s.total_combinations, s.done_combinations, s.error, s.updated_ms,
       s.combinations, s.log_replay, p.combination, p.cost, p.distance, p.accidents, j.id AS job_id
FROM scenes s
LEFT JOIN critical_picks p ON p.scene_id = s.id
LEFT JOIN augmentation_jobs j ON j.scene_id = s.id";

fn batch_row(r: &sqlx::sqlite::SqliteRow) -> Result<BatchRow> {
    let r = Columns::of("batches", r);
    // Counts of the batch's scenes and shards (the `batch_summary` columns).
    let n = |c: &'static str| r.from("batch_summary").int::<u32>(c);
    Ok(BatchRow {
        id: BatchId(r.get("id")?),
        status: r.get("status")?,
        label: r.get("label")?,
        policy_version: r.get("policy_version")?,
        agents: r.int("agents")?,
        steps: r.int("steps")?,
        total_combinations: r.int("total_combinations")?,
        done_combinations: r.from("scenes").int("done_combinations")?,
        error: r.get("error")?,
        created_ms: r.get("created_ms")?,
        updated_ms: r.get("updated_ms")?,
        scenes: n("n_scenes")?,
        scenes_complete: n("n_complete")?,
        scenes_failed: n("n_failed")?,
        shards: n("n_shards")?,
        shards_pending: n("s_pending")?,
        shards_leased: n("s_leased")?,
        shards_done: n("s_done")?,
        shards_failed: n("s_failed")?,
        shards_cancelled: n("s_cancelled")?,
        combination_steps: r.from("shards").int("combination_steps")?,
        worlds_stepped: r.from("shards").int("worlds_stepped")?,
        policy_calls: r.from("shards").int("policy_calls")?,
    })
}

fn scene_row(r: &sqlx::sqlite::SqliteRow) -> Result<SceneRow> {
    let r = Columns::of("scenes", r);
    let id: i64 = r.get("id")?;
    let agents_json: String = r.get("agent_track_ids")?;
    let agents: Vec<u64> = serde_json::from_str(&agents_json)
        .map_err(|e| corrupt("scenes", "agent_track_ids", id, e))?;
    let listed: Option<String> = r.get("combinations")?;
    let combinations = match listed {
        Some(l) => Some(
            serde_json::from_str::<Vec<u64>>(&l)
                .map_err(|e| corrupt("scenes", "combinations", id, e))?,
        ),
        None => None,
    };
    let pick = r.from("critical_picks");
    let critical = match pick.opt_int::<u64>("combination")? {
        None => None,
        Some(combination) => Some(CriticalRow {
            combination,
            cost: pick.get("cost")?,
            distance: pick.get("distance")?,
            accidents: pick.int("accidents")?,
            job_id: r.from("augmentation_jobs").get("job_id")?,
        }),
    };
    Ok(SceneRow {
        id: SceneId(id),
        batch_id: BatchId(r.get("batch_id")?),
        position: r.int("position")?,
        status: r.get("status")?,
        dataset_path: r.get("dataset_path")?,
        scene_index: r.int("scene_index")?,
        start_frame: r.int("start_frame")?,
        agents,
        total_combinations: r.int("total_combinations")?,
        done_combinations: r.int("done_combinations")?,
        error: r.get("error")?,
        updated_ms: r.get("updated_ms")?,
        critical,
        combinations,
        log_replay: r.get::<bool>("log_replay")?,
    })
}

impl Store {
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
        // No `after`: from the newest. Otherwise strictly after (created_ms, id) in the
        // page order, whatever the id (an empty one included).
        let (ms, id) = after.map_or((None, String::new()), |(ms, id)| (Some(ms), id));
        let sql = format!(
            "{BATCH_SELECT} WHERE (?1 IS NULL OR b.created_ms < ?1 OR (b.created_ms = ?1 AND b.id < ?2))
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

    /// How many batches are in each status, every status listed in lifecycle order (0 when
    /// none is): the `drfsearch_batches{status}` gauge.
    pub async fn batch_counts(&self) -> Result<Vec<(BatchStatus, u64)>> {
        let rows: Vec<(BatchStatus, i64)> =
            sqlx::query_as("SELECT status, COUNT(*) FROM batches GROUP BY status")
                .fetch_all(&self.pool)
                .await
                .map_err(read_error(
                    "batches",
                    "status",
                    "counting batches by status",
                ))?;
        Ok(BatchStatus::ALL
            .iter()
            .map(|s| {
                let n = rows.iter().find(|(r, _)| r == s).map_or(0, |(_, n)| *n);
                (*s, n as u64)
            })
            .collect())
    }

    /// The resolved settings a batch was accepted with, every field explicit: the stored
    /// message itself, decoded by prost only (GetBatch returns it as it is).
    pub async fn batch_settings(&self, id: &BatchId) -> Result<pb::SearchSettings> {
        let bytes: Option<Option<Vec<u8>>> =
            sqlx::query_scalar("SELECT settings_pb FROM batches WHERE id = ?")
                .bind(&id.0)
                .fetch_optional(&self.pool)
                .await
                .map_err(read_error(
                    "batches",
                    "settings_pb",
                    "reading batch settings",
                ))?;
        let bytes = bytes.ok_or_else(|| Error::NotFound {
            kind: "batch",
            id: id.0.clone(),
        })?;
        let bytes = bytes.ok_or_else(|| corrupt("batches", "settings_pb", &id.0, "NULL"))?;
        pb::SearchSettings::decode(bytes.as_slice())
            .map_err(|e| corrupt("batches", "settings_pb", &id.0, e))
    }

    /// The lineage's cycle settings stored with a batch (None: in-sample validation only).
    pub async fn batch_cycle(&self, id: &BatchId) -> Result<Option<pb::CycleSettings>> {
        let bytes: Option<Vec<u8>> =
            sqlx::query_scalar("SELECT cycle_pb FROM batches WHERE id = ?")
                .bind(&id.0)
                .fetch_optional(&self.pool)
                .await
                .map_err(read_error("batches", "cycle_pb", "reading cycle settings"))?
                .flatten();
        bytes
            .map(|b| {
                pb::CycleSettings::decode(b.as_slice())
                    .map_err(|e| corrupt("batches", "cycle_pb", &id.0, e))
            })
            .transpose()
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

    /// A batch's ended scenes (complete, failed or cancelled) other than `except`, in
    /// submission order: what a WatchBatch feed has not reported yet. Only these rows are
    /// read and decoded, so following a batch reads each scene once however long it runs.
    pub async fn ended_scenes_except(
        &self,
        batch: &BatchId,
        except: &[SceneId],
    ) -> Result<Vec<SceneRow>> {
        let ids: Vec<String> = except.iter().map(|s| s.0.to_string()).collect();
        let except = format!("[{}]", ids.join(","));
        let sql = format!(
            "{SCENE_SELECT} WHERE s.batch_id = ?1
               AND s.status IN ('complete', 'failed', 'cancelled')
               AND s.id NOT IN (SELECT value FROM json_each(?2))
             ORDER BY s.position"
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(&batch.0)
            .bind(except)
            .fetch_all(&self.pool)
            .await
            .map_err(Error::db("reading ended scenes"))?;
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
}
