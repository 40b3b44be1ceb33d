//! Transitions of a whole batch: cancellation (its unfinished shards and scenes with it) and
//! finishing once its last scene has ended. `finish_batch_if_done` runs inside the write
//! transaction that ended a scene (a result, a failure, the reaper), so a batch finishes in the
//! same commit as its last scene.

use sqlx::SqliteConnection;

use super::BatchStatus;
use crate::error::{Error, Result};
use crate::ids::BatchId;
use crate::store::{Columns, Store, read_error};

impl Store {
    /// Cancels a batch's unfinished work; finished batches are left as they are. Whether there
    /// is anything to cancel is read first, without a writer turn: cancelling a finished batch
    /// again and again costs reads, never a write turn ahead of workers' reports.
    pub async fn cancel_batch(&self, id: &BatchId, now: i64) -> Result<()> {
        let status: Option<BatchStatus> =
            sqlx::query_scalar("SELECT status FROM batches WHERE id = ?")
                .bind(&id.0)
                .fetch_optional(&self.pool)
                .await
                .map_err(Error::db("reading a batch"))?;
        match status {
            None => {
                return Err(Error::NotFound {
                    kind: "batch",
                    id: id.0.clone(),
                });
            }
            Some(s) if s.is_terminal() => return Ok(()),
            Some(_) => {}
        }
        let mut tx = self.write_client().await?;
        let status: Option<BatchStatus> =
            sqlx::query_scalar("SELECT status FROM batches WHERE id = ?")
                .bind(&id.0)
                .fetch_optional(&mut *tx)
                .await
                .map_err(read_error("batches", "status", "reading a batch"))?;
        let status = status.ok_or_else(|| Error::NotFound {
            kind: "batch",
            id: id.0.clone(),
        })?;
        if status.is_terminal() {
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

/// Whether a batch (?1) has scenes still open: read from the `scenes_open` index alone, so the
/// question costs the same whatever the batch's size (it is asked at every scene's end).
const OPEN_SCENES: &str = "SELECT EXISTS (SELECT 1 FROM scenes
                 WHERE batch_id = ?1 AND status IN ('pending', 'running'))";

/// How a batch whose scenes have all ended went: its failed scenes and the first one's error
/// (read once per batch, when it finishes).
const ENDED_SCENES: &str = "SELECT SUM(status = 'failed') AS failed,
                (SELECT error FROM scenes WHERE batch_id = ?1 AND status = 'failed'
                 ORDER BY position LIMIT 1) AS error
         FROM scenes WHERE batch_id = ?1";

/// Finishes a batch whose scenes have all ended: `succeeded`, or `failed` with the first failed
/// scene's error. Called inside the write transaction that ended a scene.
pub(crate) async fn finish_batch_if_done(
    c: &mut SqliteConnection,
    batch: &str,
    now: i64,
) -> Result<bool> {
    let open: bool = sqlx::query_scalar(OPEN_SCENES)
        .bind(batch)
        .fetch_one(&mut *c)
        .await
        .map_err(Error::db("checking batch completion"))?;
    if open {
        return Ok(false);
    }
    finish_batch(c, batch, now).await?;
    Ok(true)
}

/// Finishes a batch none of whose scenes is open (asked in the same write transaction): `succeeded`, or `failed` with the first failed scene's error.
pub(crate) async fn finish_batch(c: &mut SqliteConnection, batch: &str, now: i64) -> Result<()> {
    let row = sqlx::query(ENDED_SCENES)
        .bind(batch)
        .fetch_one(&mut *c)
        .await
        .map_err(Error::db("checking batch completion"))?;
    let row = Columns::of("scenes", &row);
    let failed: i64 = row.get::<Option<i64>>("failed")?.unwrap_or(0);
    let error: Option<String> = row.get("error")?;
    let status = if failed > 0 {
        BatchStatus::Failed
    } else {
        BatchStatus::Succeeded
    };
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
    Ok(())
}
