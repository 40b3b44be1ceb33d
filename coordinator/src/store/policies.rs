//! The policy registry: versions with a manifest and weights, verified by SHA-256 before the
//! row is written, so a visible version always has the weights its hash names.
//!
//! A manifest is at most [`MAX_MANIFEST_BYTES`], and a version named like a checkpoint's,
//! `il-<hex>`, must carry weights whose SHA-256 starts with that hex: the name is the weights'
//! (`drfsearch publish` and trainers name them so), and nobody can take the name of weights
//! that do not exist yet. Listings are paged and leave manifests out unless asked.

use std::borrow::Cow;

use sha2::{Digest, Sha256};
use sqlx::SqliteConnection;

use super::rounds::Arm;
use super::{Columns, Store};
use crate::error::{Error, Result};
use crate::ids::{PolicyVersion, RoundId};

/// A registered policy version (without its weights).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PolicyRow {
    pub version: PolicyVersion,
    pub manifest_json: String,
    pub weights_sha256: String,
    pub weights_bytes: u64,
    pub parent_version: Option<String>,
    /// The training round that published it, if any.
    pub round_id: Option<String>,
    pub created_ms: i64,
}

/// Most bytes of a version's manifest (a checkpoint's is about 2 KiB).
pub const MAX_MANIFEST_BYTES: usize = 64 << 10;

fn policy_row(r: &sqlx::sqlite::SqliteRow) -> Result<PolicyRow> {
    let r = Columns::of("policies", r);
    Ok(PolicyRow {
        version: PolicyVersion(r.get("version")?),
        manifest_json: r.get("manifest_json")?,
        weights_sha256: r.get("weights_sha256")?,
        weights_bytes: r.int("weights_bytes")?,
        parent_version: r.get("parent_version")?,
        round_id: r.get("round_id")?,
        created_ms: r.get("created_ms")?,
    })
}

/// Lower-case hex SHA-256.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Who publishes a round's policy: the worker and the attempt it was leased the round at.
#[derive(Debug, Clone, Copy)]
pub struct RoundHolder<'a> {
    pub worker: &'a str,
    pub attempt: u32,
}

/// What a round's publish did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RoundPublish {
    /// The version was registered as the round's child.
    Published(PolicyVersion),
    /// The round had published this version before; nothing was written.
    AlreadyPublished(PolicyVersion),
    /// The publisher does not hold the round's lease at this attempt; nothing was written.
    Stale,
}

impl Store {
    /// Registers a version. `sha256` must match the weights; the manifest must be a JSON object;
    /// an existing version is `AlreadyExists`.
    pub async fn register_policy(
        &self,
        version: &PolicyVersion,
        manifest_json: &str,
        weights: impl Into<Cow<'_, [u8]>>,
        sha256: &str,
        parent: Option<&PolicyVersion>,
        now: i64,
    ) -> Result<PolicyRow> {
        let (actual, weights) =
            check_package(version, manifest_json, weights.into().into_owned(), sha256).await?;
        let mut tx = self.write().await?;
        let row = insert_policy(
            &mut tx,
            version,
            manifest_json,
            &weights,
            actual,
            parent,
            None,
            now,
        )
        .await?;
        tx.commit()
            .await
            .map_err(Error::db("registering a policy"))?;
        Ok(row)
    }

    /// Registers the child version of training round `round`, idempotently: when the round
    /// already published a version, that version is returned with `true` and nothing is
    /// written (a trainer that died between publishing and completing retries safely). The
    /// round must exist and not have failed, and `parent` must be its parent version.
    #[allow(clippy::too_many_arguments)]
    pub async fn register_round_policy(
        &self,
        version: &PolicyVersion,
        manifest_json: &str,
        weights: impl Into<Cow<'_, [u8]>>,
        sha256: &str,
        parent: Option<&PolicyVersion>,
        round: &RoundId,
        arm: Arm,
        holder: &RoundHolder<'_>,
        now: i64,
    ) -> Result<RoundPublish> {
        const OP: &str = "registering a round's policy";
        let (actual, weights) =
            check_package(version, manifest_json, weights.into().into_owned(), sha256).await?;
        let mut tx = self.write().await?;
        let r = sqlx::query(
            "SELECT r.parent_version, r.status, r.lease_owner, r.attempts,
                    (SELECT version FROM policies p WHERE p.round_id = r.id AND p.arm = ?2)
                        AS published
             FROM training_rounds r WHERE r.id = ?1",
        )
        .bind(&round.0)
        .bind(arm.as_str())
        .fetch_optional(&mut *tx)
        .await
        .map_err(Error::db(OP))?
        .ok_or_else(|| Error::NotFound {
            kind: "training round",
            id: round.0.clone(),
        })?;
        let r = Columns::of("training_rounds", &r);
        if let Some(v) = r.from("policies").get::<Option<String>>("published")? {
            return Ok(RoundPublish::AlreadyPublished(PolicyVersion(v)));
        }
        let status: String = r.get("status")?;
        if status == "failed" {
            return Err(Error::FailedPrecondition(format!(
                "training round {round} has failed; it publishes nothing"
            )));
        }
        let holds = status == "leased"
            && r.get::<Option<String>>("lease_owner")?.as_deref() == Some(holder.worker)
            && r.get::<i64>("attempts")? == i64::from(holder.attempt);
        if !holds {
            return Ok(RoundPublish::Stale);
        }
        let round_parent = PolicyVersion(r.get("parent_version")?);
        if parent.is_some_and(|p| *p != round_parent) {
            return Err(Error::invalid(
                "parent_version",
                format!("round {round} retrains `{round_parent}`"),
            ));
        }
        insert_policy(
            &mut tx,
            version,
            manifest_json,
            &weights,
            actual,
            Some(&round_parent),
            Some((round, arm)),
            now,
        )
        .await?;
        tx.commit().await.map_err(Error::db(OP))?;
        Ok(RoundPublish::Published(version.clone()))
    }

    /// Every version, oldest first.
    pub async fn policies(&self) -> Result<Vec<PolicyRow>> {
        let rows = sqlx::query(
            "SELECT version, manifest_json, weights_sha256, weights_bytes, parent_version,
                    round_id, created_ms FROM policies ORDER BY created_ms, version",
        )
        .fetch_all(&self.pool)
        .await
        .map_err(Error::db("listing policies"))?;
        rows.iter().map(policy_row).collect()
    }

    /// A page of versions oldest first, after `after` (the last one of the previous page), at
    /// most `limit`; manifests only when `manifests` (and only those within the limit).
    pub async fn policies_page(
        &self,
        after: Option<(i64, String)>,
        limit: u32,
        manifests: bool,
    ) -> Result<Vec<PolicyRow>> {
        let (after_ms, after_version) = after.unwrap_or((i64::MIN, String::new()));
        let rows = sqlx::query(
            "SELECT version,
                    CASE WHEN ?4 AND length(manifest_json) <= ?5 THEN manifest_json ELSE '' END
                        AS manifest_json,
                    weights_sha256, weights_bytes, parent_version, round_id, created_ms
             FROM policies WHERE (created_ms, version) > (?1, ?2)
             ORDER BY created_ms, version LIMIT ?3",
        )
        .bind(after_ms)
        .bind(after_version)
        .bind(i64::from(limit))
        .bind(manifests)
        .bind(MAX_MANIFEST_BYTES as i64)
        .fetch_all(&self.pool)
        .await
        .map_err(Error::db("listing policies"))?;
        rows.iter().map(policy_row).collect()
    }

    /// A version's manifest, hash and weights (read from the path when stored by path).
    pub async fn policy_weights(&self, version: &PolicyVersion) -> Result<(PolicyRow, Vec<u8>)> {
        let r = sqlx::query(
            "SELECT version, manifest_json, weights_sha256, weights_bytes, parent_version,
                    round_id, created_ms, weights, weights_path FROM policies WHERE version = ?",
        )
        .bind(&version.0)
        .fetch_optional(&self.pool)
        .await
        .map_err(Error::db("reading a policy"))?
        .ok_or_else(|| Error::NotFound {
            kind: "policy version",
            id: version.0.clone(),
        })?;
        let row = policy_row(&r)?;
        let r = Columns::of("policies", &r);
        let inline: Option<Vec<u8>> = r.get("weights")?;
        let (column, weights) = match inline {
            Some(w) => ("weights", w),
            None => {
                let path: Option<String> = r.get("weights_path")?;
                let path = path.unwrap_or_default();
                let weights = tokio::fs::read(&path).await.map_err(|e| {
                    super::corrupt("policies", "weights_path", version, format!("{path}: {e}"))
                })?;
                ("weights_path", weights)
            }
        };
        let (actual, weights) = sha256_off_runtime(weights).await?;
        if actual != row.weights_sha256 {
            return Err(super::corrupt(
                "policies",
                column,
                version,
                "the stored weights no longer match their SHA-256",
            ));
        }
        Ok((row, weights))
    }
}

/// Whether `version` is registered.
async fn policy_exists(c: &mut SqliteConnection, version: &PolicyVersion) -> Result<bool> {
    Ok(sqlx::query("SELECT 1 FROM policies WHERE version = ?")
        .bind(&version.0)
        .fetch_optional(&mut *c)
        .await
        .map_err(Error::db("checking a policy version"))?
        .is_some())
}

/// The SHA-256 of `weights` (up to 64 MiB: tens of milliseconds of CPU) computed on the
/// blocking pool, so the runtime serving every worker's polls and reports never waits for it;
/// the weights come back with it.
async fn sha256_off_runtime(weights: Vec<u8>) -> Result<(String, Vec<u8>)> {
    tokio::task::spawn_blocking(move || (sha256_hex(&weights), weights))
        .await
        .map_err(|e| Error::Internal(format!("hashing policy weights: {e}")))
}

/// Checks a package before anything is written; returns the weights' SHA-256 with the
/// weights (hashed on the blocking pool).
async fn check_package(
    version: &PolicyVersion,
    manifest_json: &str,
    weights: Vec<u8>,
    sha256: &str,
) -> Result<(String, Vec<u8>)> {
    if manifest_json.len() > MAX_MANIFEST_BYTES {
        return Err(Error::invalid(
            "manifest_json",
            format!(
                "{} bytes is above the limit of {MAX_MANIFEST_BYTES}",
                manifest_json.len()
            ),
        ));
    }
    let (actual, weights) = sha256_off_runtime(weights).await?;
    if !actual.eq_ignore_ascii_case(sha256) {
        return Err(Error::invalid(
            "weights_sha256",
            format!("the weights hash to {actual}, not {sha256}"),
        ));
    }
    if let Some(hex) = version.0.strip_prefix("il-")
        && !hex.is_empty()
        && hex.bytes().all(|b| b.is_ascii_hexdigit())
        && !actual.starts_with(&hex.to_ascii_lowercase())
    {
        return Err(Error::invalid(
            "version",
            format!(
                "`il-<hex>` names the weights by their SHA-256: these weights are il-{}",
                &actual[..16]
            ),
        ));
    }
    match serde_json::from_str::<serde_json::Value>(manifest_json) {
        Ok(serde_json::Value::Object(_)) => Ok((actual, weights)),
        _ => Err(Error::invalid("manifest_json", "must be a JSON object")),
    }
}

/// Inserts a checked version inside `c`'s transaction.
#[allow(clippy::too_many_arguments)]
async fn insert_policy(
    c: &mut SqliteConnection,
    version: &PolicyVersion,
    manifest_json: &str,
    weights: &[u8],
    sha256: String,
    parent: Option<&PolicyVersion>,
    round: Option<(&RoundId, Arm)>,
    now: i64,
) -> Result<PolicyRow> {
    if policy_exists(c, version).await? {
        return Err(Error::AlreadyExists {
            kind: "policy version",
            id: version.0.clone(),
            reason: "versions are immutable; publish a new one".into(),
        });
    }
    if let Some(p) = parent
        && !policy_exists(c, p).await?
    {
        return Err(Error::NotFound {
            kind: "parent policy version",
            id: p.0.clone(),
        });
    }
    sqlx::query(
        "INSERT INTO policies (version, manifest_json, weights_sha256, weights, weights_bytes,
             parent_version, round_id, arm, created_ms) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(&version.0)
    .bind(manifest_json)
    .bind(&sha256)
    .bind(weights)
    .bind(weights.len() as i64)
    .bind(parent.map(|p| p.0.as_str()))
    .bind(round.map(|(r, _)| r.0.as_str()))
    .bind(round.map_or(Arm::Child, |(_, a)| a).as_str())
    .bind(now)
    .execute(&mut *c)
    .await
    .map_err(Error::db("registering a policy"))?;
    Ok(PolicyRow {
        version: version.clone(),
        manifest_json: manifest_json.to_string(),
        weights_sha256: sha256,
        weights_bytes: weights.len() as u64,
        parent_version: parent.map(|p| p.0.clone()),
        round_id: round.map(|(r, _)| r.0.clone()),
        created_ms: now,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hashing a package's weights leaves the runtime thread free: on a one-thread runtime the
    /// hash of 64 MiB is still running when the task that started it has been polled once, so
    /// polls and reports of every other worker go on meanwhile. (Hashed inline, the first poll
    /// of that task would return only with the hash done.)
    #[test]
    fn weights_are_hashed_off_the_runtime_thread() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .expect("runtime");
        rt.block_on(async {
            let weights = vec![7u8; 64 << 20];
            let expected = sha256_hex(&weights);
            let hashing = tokio::spawn(sha256_off_runtime(weights));
            // The spawned task gets its first poll here.
            tokio::task::yield_now().await;
            assert!(
                !hashing.is_finished(),
                "the hash ran on the runtime thread, during the task's first poll"
            );
            let (hash, weights) = hashing.await.expect("join").expect("hash");
            assert_eq!((hash, weights.len()), (expected, 64 << 20));
        });
    }
}
