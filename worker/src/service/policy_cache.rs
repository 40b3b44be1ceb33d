//! Policies by version: the worker's only state. A version is fetched once over `FetchPolicy`,
//! its weights checked against the SHA-256 the lease names, written to the cache folder
//! (`<dir>/<version>-<first 16 hex of the hash>/`) and loaded; later shards of the same version
//! reuse the loaded policy, and a restarted worker reuses the files after re-hashing them.
//!
//! What a version is depends on its manifest (the JSON registered with the coordinator):
//! - `{"kind": "scripted", "ego": "replay" | "stop" | "advance:<m>"}`: a
//!   [`ScriptedEgo`] (baselines and tests; the weights are the ego string's bytes);
//! - `{"kind": "constant-speed"}`: the [`ConstantSpeed`] baseline;
//! - anything else is an IL checkpoint manifest (`manifest.json` of `drfsearch train`), the
//!   weights its `weights.safetensors`, loaded with the checkpoint loader (which verifies the
//!   manifest's own hashes and the architecture).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use drfsearch_proto::client::Channel;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use drfsearch_sim::rollout::{EgoPolicy, ScriptedEgo};
use tokio::sync::Mutex;
use tracing::info;

use super::error::ShardError;
use super::retry::unreachable;
use super::task::PolicyRef;
use crate::policy::checkpoint::{self, sha256_hex};
use crate::policy::{ConstantSpeed, IlPolicy, InferenceOptions};

/// A loaded policy shared by every shard that uses it.
pub type SharedPolicy = Arc<dyn EgoPolicy>;

/// Manifest `kind` of scripted egos.
pub const KIND_SCRIPTED: &str = "scripted";
/// Manifest `kind` of the constant-speed baseline.
pub const KIND_CONSTANT_SPEED: &str = "constant-speed";

/// What to register with the coordinator for a policy version: manifest JSON and weights.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PolicyPackage {
    pub manifest_json: String,
    pub weights: Vec<u8>,
}

impl PolicyPackage {
    /// A scripted ego (`replay`, `stop`, `advance:<m>`).
    pub fn scripted(ego: &str) -> Self {
        Self {
            manifest_json: serde_json::json!({ "kind": KIND_SCRIPTED, "ego": ego }).to_string(),
            weights: ego.as_bytes().to_vec(),
        }
    }

    /// The constant-speed baseline.
    pub fn constant_speed() -> Self {
        Self {
            manifest_json: serde_json::json!({ "kind": KIND_CONSTANT_SPEED }).to_string(),
            weights: KIND_CONSTANT_SPEED.as_bytes().to_vec(),
        }
    }

    /// A trained checkpoint folder (manifest and weights as written by `drfsearch train`).
    pub fn checkpoint(dir: &Path) -> Result<Self, crate::policy::Error> {
        let manifest = std::fs::read_to_string(dir.join(checkpoint::MANIFEST_FILE))
            .map_err(|e| crate::policy::Error::io(dir.join(checkpoint::MANIFEST_FILE), e))?;
        let weights = std::fs::read(dir.join(checkpoint::WEIGHTS_FILE))
            .map_err(|e| crate::policy::Error::io(dir.join(checkpoint::WEIGHTS_FILE), e))?;
        Ok(Self {
            manifest_json: manifest,
            weights,
        })
    }

    /// Lower-case hex SHA-256 of the weights.
    pub fn sha256(&self) -> String {
        sha256_hex(&self.weights)
    }
}

/// The built-in versions `drfsearch up` and `drfsearch coordinator` register when missing:
/// (version, package).
pub fn builtin_policies() -> Vec<(&'static str, PolicyPackage)> {
    vec![
        ("replay", PolicyPackage::scripted("replay")),
        ("stop", PolicyPackage::scripted("stop")),
        ("constant-speed", PolicyPackage::constant_speed()),
    ]
}

/// Policies by (version, hash), loaded on first use.
#[derive(Debug)]
pub struct PolicyCache {
    dir: PathBuf,
    threads: usize,
    loaded: Mutex<HashMap<PolicyRef, SharedPolicyEntry>>,
}

/// A cache entry (a newtype so the map can derive Debug).
#[derive(Clone)]
struct SharedPolicyEntry(SharedPolicy);

impl std::fmt::Debug for SharedPolicyEntry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.0.name())
    }
}

impl PolicyCache {
    pub fn new(dir: PathBuf, threads: usize) -> Self {
        Self {
            dir,
            threads,
            loaded: Mutex::new(HashMap::new()),
        }
    }

    /// The policy of `r`, fetched and loaded when not cached yet. Holding the lock while
    /// fetching means concurrent shards of a new version download it once.
    pub async fn get(
        &self,
        r: &PolicyRef,
        client: &mut WorkServiceClient<Channel>,
    ) -> Result<SharedPolicy, ShardError> {
        let mut loaded = self.loaded.lock().await;
        if let Some(p) = loaded.get(r) {
            return Ok(p.0.clone());
        }
        let folder = self.folder(r);
        let (manifest, weights) = match read_cached(&folder, &r.sha256).await {
            Some(x) => x,
            None => {
                let (manifest, weights) = fetch(r, client).await?;
                write_cached(&folder, &manifest, &weights).await?;
                (manifest, weights)
            }
        };
        let threads = self.threads;
        let version = r.version.clone();
        let dir = folder.clone();
        let policy = tokio::task::spawn_blocking(move || {
            build_policy(version.as_str(), &manifest, &weights, &dir, threads)
        })
        .await
        .map_err(|e| ShardError::Crashed(e.to_string()))??;
        info!(version = %r.version, sha256 = %r.sha256, policy = %policy.name(), "policy loaded");
        loaded.insert(r.clone(), SharedPolicyEntry(policy.clone()));
        Ok(policy)
    }

    /// Fetches `r` into its cache folder unless already there (hash checked either way) and
    /// returns the folder: a checkpoint folder (manifest and weights) a trainer fine-tunes.
    pub async fn fetch_folder(
        &self,
        r: &PolicyRef,
        client: &mut WorkServiceClient<Channel>,
    ) -> Result<PathBuf, ShardError> {
        let _guard = self.loaded.lock().await;
        let folder = self.folder(r);
        if read_cached(&folder, &r.sha256).await.is_none() {
            let (manifest, weights) = fetch(r, client).await?;
            write_cached(&folder, &manifest, &weights).await?;
        }
        Ok(folder)
    }

    fn folder(&self, r: &PolicyRef) -> PathBuf {
        let short: String = r.sha256.chars().take(16).collect();
        self.dir.join(format!("{}-{short}", r.version))
    }
}

/// The cached manifest and weights, if present and still hashing to `sha256`. The hash (up to
/// 64 MiB of weights) is computed on the blocking pool, off the runtime that sends heartbeats.
async fn read_cached(folder: &Path, sha256: &str) -> Option<(String, Vec<u8>)> {
    let manifest = tokio::fs::read_to_string(folder.join(checkpoint::MANIFEST_FILE))
        .await
        .ok()?;
    let weights = tokio::fs::read(folder.join(checkpoint::WEIGHTS_FILE))
        .await
        .ok()?;
    let (hash, weights) = tokio::task::spawn_blocking(move || (sha256_hex(&weights), weights))
        .await
        .ok()?;
    (hash == sha256).then_some((manifest, weights))
}

/// Writes weights then manifest, each atomically under a temporary name of its own (two
/// worker processes sharing a cache folder never write the same temporary file), so a folder
/// with a manifest is complete. On the blocking pool: the weights are up to 64 MiB.
async fn write_cached(folder: &Path, manifest: &str, weights: &[u8]) -> Result<(), ShardError> {
    let folder = folder.to_path_buf();
    let (manifest, weights) = (manifest.to_string(), weights.to_vec());
    tokio::task::spawn_blocking(move || {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| ShardError::CacheIo {
                path,
                cause: source,
            }
        };
        std::fs::create_dir_all(&folder).map_err(io(&folder))?;
        for (name, bytes) in [
            (checkpoint::WEIGHTS_FILE, weights.as_slice()),
            (checkpoint::MANIFEST_FILE, manifest.as_bytes()),
        ] {
            let path = folder.join(name);
            drfsearch_sim::files::write_atomic(&path, bytes).map_err(io(&path))?;
        }
        Ok(())
    })
    .await
    .map_err(|e| ShardError::Crashed(format!("writing the policy cache: {e}")))?
}

/// Downloads a version and checks its hash against the lease's.
async fn fetch(
    r: &PolicyRef,
    client: &mut WorkServiceClient<Channel>,
) -> Result<(String, Vec<u8>), ShardError> {
    let failed = |reason: String| ShardError::PolicyFetch {
        version: r.version.clone(),
        reason,
    };
    // A coordinator that cannot be reached (down, restarting, gone mid-stream) says nothing
    // against the policy: the shard is handed back. Any other answer is the policy's.
    let refused = |s: tonic::Status| {
        if unreachable(s.code()) {
            ShardError::PolicyUnreachable {
                version: r.version.clone(),
                reason: format!("{:?}: {}", s.code(), s.message()),
            }
        } else {
            failed(format!("{:?}: {}", s.code(), s.message()))
        }
    };
    let mut stream = client
        .fetch_policy(pb::FetchPolicyRequest {
            version: r.version.clone().into(),
        })
        .await
        .map_err(refused)?
        .into_inner();
    let mut manifest = String::new();
    let mut announced = String::new();
    let mut weights: Vec<u8> = Vec::new();
    let mut first = true;
    while let Some(chunk) = stream.message().await.map_err(refused)? {
        if first {
            manifest = chunk.manifest_json;
            announced = chunk.weights_sha256;
            weights.reserve(chunk.total_bytes.min(1 << 30) as usize);
            first = false;
        }
        if chunk.offset != weights.len() as u64 {
            return Err(failed(format!(
                "chunk at offset {} after {} bytes",
                chunk.offset,
                weights.len()
            )));
        }
        weights.extend_from_slice(&chunk.data);
    }
    if first {
        return Err(failed("the stream was empty".into()));
    }
    // Off the runtime: up to 64 MiB of weights.
    let (actual, weights) = tokio::task::spawn_blocking(move || (sha256_hex(&weights), weights))
        .await
        .map_err(|e| ShardError::Crashed(format!("hashing the policy: {e}")))?;
    if actual != r.sha256 || !announced.eq_ignore_ascii_case(&r.sha256) {
        return Err(ShardError::PolicyHash {
            version: r.version.clone(),
            expected: r.sha256.clone(),
            actual,
        });
    }
    Ok((manifest, weights))
}

/// Turns a verified manifest and weights (already written to `dir`) into a policy.
fn build_policy(
    version: &str,
    manifest: &str,
    weights: &[u8],
    dir: &Path,
    threads: usize,
) -> Result<SharedPolicy, ShardError> {
    let load_err = |reason: String| ShardError::PolicyLoad {
        version: version.into(),
        reason,
    };
    let json: serde_json::Value =
        serde_json::from_str(manifest).map_err(|e| load_err(format!("manifest: {e}")))?;
    match json.get("kind").and_then(|k| k.as_str()) {
        Some(KIND_SCRIPTED) => {
            let ego = json
                .get("ego")
                .and_then(|e| e.as_str())
                .ok_or_else(|| load_err("manifest `ego`: a string is required".into()))?;
            let ego: ScriptedEgo = ego
                .parse()
                .map_err(|e| load_err(format!("manifest `ego`: {e}")))?;
            if weights != json["ego"].as_str().unwrap_or_default().as_bytes() {
                return Err(load_err(
                    "a scripted version's weights must be its `ego` string".into(),
                ));
            }
            Ok(Arc::new(ego))
        }
        Some(KIND_CONSTANT_SPEED) => Ok(Arc::new(ConstantSpeed)),
        Some(other) => Err(load_err(format!("unknown manifest kind `{other}`"))),
        None => {
            let opts = InferenceOptions {
                threads,
                ..InferenceOptions::default()
            };
            let p = IlPolicy::load(dir, &opts).map_err(|e| load_err(e.to_string()))?;
            Ok(Arc::new(p))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_packages_build_the_policies_they_name() {
        let dir = tempfile::tempdir().expect("tempdir");
        for (version, pkg) in builtin_policies() {
            let p = build_policy(version, &pkg.manifest_json, &pkg.weights, dir.path(), 1)
                .expect("builds");
            assert!(!p.name().is_empty());
        }
        let p = PolicyPackage::scripted("advance:1.5");
        let built =
            build_policy("a", &p.manifest_json, &p.weights, dir.path(), 1).expect("advance");
        assert!(built.name().contains("1.5"), "{}", built.name());
    }

    #[test]
    fn bad_manifests_are_load_errors() {
        let dir = tempfile::tempdir().expect("tempdir");
        let e = build_policy(
            "v",
            r#"{"kind":"scripted","ego":"fly"}"#,
            b"fly",
            dir.path(),
            1,
        )
        .err()
        .expect("unknown ego");
        assert!(matches!(e, ShardError::PolicyLoad { .. }), "{e}");
        assert!(!e.retryable());
        let e = build_policy("v", r#"{"kind":"magic"}"#, b"", dir.path(), 1)
            .err()
            .expect("unknown kind");
        assert!(e.to_string().contains("magic"), "{e}");
        // No kind: a checkpoint manifest, and this folder holds none.
        let e = build_policy("v", r#"{"format_version":1}"#, b"", dir.path(), 1)
            .err()
            .expect("not a checkpoint");
        assert!(matches!(e, ShardError::PolicyLoad { .. }), "{e}");
    }
}
