//! Augmentation jobs for trainers: lease the oldest pending one, report its outcome.
//! Expired job leases return to `pending` in the reaper pass.

use sqlx::Row;

use super::Store;
use crate::error::{Error, Result};
use crate::ids::{JobId, SceneId, WorkerId};

/// A leased augmentation job.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JobLease {
    pub id: JobId,
    pub scene: SceneId,
    pub combination: u64,
    pub policy_version: String,
    pub deadline_ms: i64,
}

impl Store {
    pub async fn lease_job(
        &self,
        worker: &WorkerId,
        now: i64,
        lease_ms: i64,
    ) -> Result<Option<JobLease>> {
        let mut tx = self.write().await?;
        let row = sqlx::query(
            "UPDATE augmentation_jobs SET status = 'leased', lease_owner = ?1,
                 lease_deadline_ms = ?2, attempts = attempts + 1, updated_ms = ?3
             WHERE id = (SELECT id FROM augmentation_jobs WHERE status = 'pending'
                         ORDER BY created_ms, id LIMIT 1)
             RETURNING id, scene_id, combination, policy_version",
        )
        .bind(&worker.0)
        .bind(now + lease_ms)
        .bind(now)
        .fetch_optional(&mut *tx)
        .await
        .map_err(Error::db("leasing an augmentation job"))?;
        tx.commit()
            .await
            .map_err(Error::db("leasing an augmentation job"))?;
        Ok(row.map(|r| JobLease {
            id: JobId(r.get("id")),
            scene: SceneId(r.get("scene_id")),
            combination: r.get::<i64, _>("combination") as u64,
            policy_version: r.get("policy_version"),
            deadline_ms: now + lease_ms,
        }))
    }

    /// Marks a leased job done (no error) or failed.
    pub async fn complete_job(&self, id: &JobId, error: Option<&str>, now: i64) -> Result<()> {
        let status = if error.is_some() { "failed" } else { "done" };
        let mut tx = self.write().await?;
        let done = sqlx::query(
            "UPDATE augmentation_jobs SET status = ?2, last_error = ?3, lease_owner = NULL,
                 lease_deadline_ms = NULL, updated_ms = ?4 WHERE id = ?1 AND status = 'leased'",
        )
        .bind(&id.0)
        .bind(status)
        .bind(error)
        .bind(now)
        .execute(&mut *tx)
        .await
        .map_err(Error::db("completing an augmentation job"))?;
        tx.commit()
            .await
            .map_err(Error::db("completing an augmentation job"))?;
        if done.rows_affected() == 0 {
            return Err(Error::FailedPrecondition(format!(
                "augmentation job {id} is not leased"
            )));
        }
        Ok(())
    }

    /// Returns expired job leases to `pending`.
    pub async fn reap_jobs(&self, now: i64) -> Result<u64> {
        let mut tx = self.write().await?;
        let done = sqlx::query(
            "UPDATE augmentation_jobs SET status = 'pending', lease_owner = NULL,
                 lease_deadline_ms = NULL, last_error = 'lease expired', updated_ms = ?1
             WHERE status = 'leased' AND lease_deadline_ms < ?1",
        )
        .bind(now)
        .execute(&mut *tx)
        .await
        .map_err(Error::db("reaping augmentation jobs"))?;
        tx.commit()
            .await
            .map_err(Error::db("reaping augmentation jobs"))?;
        Ok(done.rows_affected())
    }
}
