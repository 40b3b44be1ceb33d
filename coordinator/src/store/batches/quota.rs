//! The per-client quota on unfinished work: the combinations of one client's batches that are
//! still pending or running are capped, so that one client token cannot queue more work than
//! the fleet does in a day, each batch within its own limit. The check runs inside the batch's
//! insert transaction (under the write turn), so concurrent submissions of one client cannot
//! both pass it; a batch that finishes, fails or is cancelled frees its share at once, since
//! the sum reads only `pending` and `running` batches.
//!
//! A client is its [`ClientKey`] (the same key the per-client rate limits use); the batches the
//! coordinator submits itself (training rounds) belong to no client and count for none.

use sqlx::SqliteConnection;

use super::InsertedBatch;
use super::insert::NewBatch;
use crate::error::{Error, Result};
use crate::ids::ClientKey;
use crate::store::Store;

/// Whose batch is stored, and how many unfinished combinations that client may hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClientQuota {
    pub client: ClientKey,
    /// Most combinations of this client's pending and running batches, the new one included.
    pub max_pending_combinations: u64,
}

/// The combinations of `client`'s batches still pending or running (the statuses written out,
/// as in the partial index `batches_client_unfinished`, so that SQLite uses it).
async fn pending_combinations(c: &mut SqliteConnection, client: &ClientKey) -> Result<u64> {
    let n: i64 = sqlx::query_scalar(
        "SELECT COALESCE(SUM(total_combinations), 0) FROM batches
         WHERE client_key = ? AND status IN ('pending', 'running')",
    )
    .bind(client.0.as_slice())
    .fetch_one(&mut *c)
    .await
    .map_err(Error::db("summing a client's unfinished combinations"))?;
    Ok(u64::try_from(n).unwrap_or(0))
}

/// Refuses `adding` more combinations when they would take `q`'s client over its quota
/// (`ResourceExhausted`, naming the limit, what the client holds and the flag that sets it).
pub(super) async fn check(c: &mut SqliteConnection, q: &ClientQuota, adding: u64) -> Result<()> {
    let pending = pending_combinations(c, &q.client).await?;
    let after = pending.saturating_add(adding);
    if after <= q.max_pending_combinations {
        return Ok(());
    }
    metrics::counter!("drfsearch_batches_over_client_quota_total").increment(1);
    Err(Error::ResourceExhausted(format!(
        "this batch's {adding} combinations would bring this client's unfinished batches \
         (pending or running: {pending} combinations now) to {after}, above the limit of {} \
         per client (--max-client-pending-combinations, \
         DRFSEARCH_MAX_CLIENT_PENDING_COMBINATIONS): wait for a batch to finish or cancel one",
        q.max_pending_combinations
    )))
}

impl Store {
    /// As [`Store::insert_batch`], for a batch `quota`'s client submitted: refused with
    /// `ResourceExhausted` when its combinations would take the client over the quota (a
    /// repeated idempotency key still answers with the batch it created).
    pub async fn insert_client_batch(
        &self,
        b: &NewBatch,
        now: i64,
        quota: &ClientQuota,
    ) -> Result<InsertedBatch> {
        self.insert(b, now, Some(quota)).await
    }

    /// The combinations of `client`'s pending and running batches (what its quota counts).
    pub async fn client_pending_combinations(&self, client: &ClientKey) -> Result<u64> {
        let mut c = self
            .pool
            .acquire()
            .await
            .map_err(Error::db("acquiring a connection"))?;
        pending_combinations(&mut c, client).await
    }
}
