//! Getting a trained checkpoint into a coordinator's policy registry: reading a checkpoint
//! folder and verifying that a search worker will load it ([`read_checkpoint`]), the version
//! name it is registered under ([`checkpoint_version`], `il-<manifest version>`), and the
//! PublishPolicy client ([`publish`]).
//!
//! A library, not part of the CLI, because three callers need exactly the same rules:
//! `drfsearch publish`, `drfsearch up --register-checkpoint` (which registers into its embedded
//! coordinator's store directly), and a trainer process publishing the child version of an
//! augmentation round. Verification happens before anything reaches the coordinator, where
//! versions are immutable: a corrupt checkpoint must never become one.
//!
//! PublishPolicy is one unary message carrying the whole weights file (an Urban Driver
//! checkpoint is ~9 MB); both ends accept messages up to [`MAX_MESSAGE_BYTES`] (64 MiB, the
//! coordinator's default `max_message_bytes`), so anything larger is refused here with that
//! reason rather than by the transport.

use std::path::{Path, PathBuf};

use drfsearch_proto::MAX_MESSAGE_BYTES;
use drfsearch_proto::client::Channel;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use tonic::Code;

use super::checkpoint::Manifest;
use super::{IlPolicy, InferenceOptions};
use crate::service::PolicyPackage;

/// Room left in a PublishPolicy message for everything but the weights and the manifest
/// (version names, the hash).
const ENVELOPE_BYTES: usize = 4 << 10;

/// Why a checkpoint cannot be read, verified or published.
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    #[error(
        "checkpoint folder {} does not exist (expected the output of `drfsearch train`)",
        dir.display()
    )]
    NoFolder { dir: PathBuf },
    #[error("reading checkpoint {}", dir.display())]
    Read {
        dir: PathBuf,
        #[source]
        source: super::Error,
    },
    #[error("checkpoint {} does not load", dir.display())]
    DoesNotLoad {
        dir: PathBuf,
        #[source]
        source: super::Error,
    },
    #[error("checkpoint {} loaded without a manifest", dir.display())]
    NoManifest { dir: PathBuf },
    #[error("parsing the manifest of {}", dir.display())]
    Manifest {
        dir: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("checkpoint {} changed while it was read", dir.display())]
    Changed { dir: PathBuf },
    #[error(
        "the checkpoint's weights and manifest take {size} bytes, above the {limit}-byte gRPC \
         message limit of PublishPolicy"
    )]
    TooLarge { size: usize, limit: usize },
    #[error("version {version} is already registered with other weights: {message}")]
    Taken { version: String, message: String },
    /// The coordinator refused or failed the call; its message is shown as is.
    #[error("{what}: {} ({:?})", status.message(), status.code())]
    Rpc { what: String, status: tonic::Status },
    /// The round's lease is no longer this trainer's at this attempt (it expired and was
    /// granted again): the coordinator ignored the publish.
    #[error(
        "round {round} is no longer leased to this trainer at attempt {attempt}: publish ignored"
    )]
    Stale { round: String, attempt: u32 },
}

/// A trained checkpoint folder, read and verified, ready to register with a coordinator.
#[derive(Debug)]
pub struct CheckpointPolicy {
    /// The coordinator version it is registered under: `il-<manifest version>`.
    pub version: String,
    /// The parsed manifest (`manifest.json`).
    pub manifest: Manifest,
    /// The manifest text and weight bytes, exactly as the workers will download them.
    pub package: PolicyPackage,
}

/// The coordinator version name of a checkpoint whose manifest version is `manifest_version`
/// (the first 16 hex digits of its weights' SHA-256): `il-<manifest_version>`.
pub fn checkpoint_version(manifest_version: &str) -> String {
    format!("il-{manifest_version}")
}

/// Reads the checkpoint folder `dir` and checks that a worker will be able to load it: the
/// manifest parses, the weights hash to the manifest's SHA-256, the architecture and the
/// normalisation constants match this build, and the tensors build the network
/// (`IlPolicy::load`, the loader the workers use). The bytes checked are the bytes returned,
/// so a file rewritten meanwhile cannot slip through. Blocking: reads the files.
pub fn read_checkpoint(dir: &Path) -> Result<CheckpointPolicy, PublishError> {
    let dir_buf = || dir.to_path_buf();
    if !dir.is_dir() {
        return Err(PublishError::NoFolder { dir: dir_buf() });
    }
    let package = PolicyPackage::checkpoint(dir).map_err(|source| PublishError::Read {
        dir: dir_buf(),
        source,
    })?;
    let opts = InferenceOptions {
        threads: 1,
        ..InferenceOptions::default()
    };
    let policy = IlPolicy::load(dir, &opts).map_err(|source| PublishError::DoesNotLoad {
        dir: dir_buf(),
        source,
    })?;
    let manifest = policy
        .manifest()
        .cloned()
        .ok_or_else(|| PublishError::NoManifest { dir: dir_buf() })?;
    let as_read: Manifest =
        serde_json::from_str(&package.manifest_json).map_err(|source| PublishError::Manifest {
            dir: dir_buf(),
            source,
        })?;
    if as_read != manifest || package.sha256() != manifest.weights_sha256 {
        return Err(PublishError::Changed { dir: dir_buf() });
    }
    Ok(CheckpointPolicy {
        version: checkpoint_version(&manifest.version),
        manifest,
        package,
    })
}

/// What [`publish`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Published {
    /// The version is new and now registered.
    Registered {
        version: String,
        parent: Option<String>,
    },
    /// The coordinator already had this version with these exact weights; nothing was sent.
    AlreadyRegistered { version: String },
}

/// Publishes a verified checkpoint as the child of the training round `lease` holds (the child
/// of its parent version). Idempotent by round: when the round already published a version, the coordinator
/// answers with that version ([`Published::AlreadyRegistered`]) and writes nothing, so a
/// trainer retrying a round after a crash never makes a second child. Only the round's lease
/// holder (`worker`, with its registration's secret, at the lease's attempt) publishes; otherwise
/// [`PublishError::Stale`].
#[tracing::instrument(skip_all, fields(version = %ck.version, round = %lease.round_id, attempt = lease.attempt))]
pub async fn publish_round(
    work: &mut WorkServiceClient<Channel>,
    ck: &CheckpointPolicy,
    lease: &pb::TrainingRound,
    worker: &str,
    worker_secret: &str,
    control: bool,
) -> Result<Published, PublishError> {
    let (round, attempt, parent) = (&lease.round_id, lease.attempt, &lease.parent_version);
    let size = ck.package.weights.len() + ck.package.manifest_json.len() + ENVELOPE_BYTES;
    if size > MAX_MESSAGE_BYTES {
        return Err(PublishError::TooLarge {
            size,
            limit: MAX_MESSAGE_BYTES,
        });
    }
    let r = work
        .publish_policy(pb::PublishPolicyRequest {
            version: ck.version.clone(),
            manifest_json: ck.package.manifest_json.clone(),
            weights_sha256: ck.package.sha256(),
            weights: ck.package.weights.clone(),
            parent_version: parent.to_string(),
            round_id: round.clone(),
            worker_id: worker.to_string(),
            worker_secret: worker_secret.to_string(),
            attempt,
            control,
        })
        .await
        .map_err(|status| PublishError::Rpc {
            what: format!("publishing {} for round {round}", ck.version),
            status,
        })?
        .into_inner();
    if r.stale {
        return Err(PublishError::Stale {
            round: round.to_string(),
            attempt,
        });
    }
    if r.already_published {
        tracing::info!(published = %r.version, "the round had already published a version");
        Ok(Published::AlreadyRegistered { version: r.version })
    } else {
        tracing::info!("round's policy published");
        Ok(Published::Registered {
            version: r.version,
            parent: Some(parent.to_string()),
        })
    }
}

/// Every registered policy version with its manifest, oldest first (ListPolicies, page by
/// page).
pub async fn list_policies(
    c: &mut SearchServiceClient<Channel>,
) -> Result<Vec<pb::PolicyInfo>, PublishError> {
    let mut all = Vec::new();
    let mut page_token = String::new();
    loop {
        let r = c
            .list_policies(pb::ListPoliciesRequest {
                page_size: 0,
                page_token,
                with_manifests: true,
            })
            .await
            .map_err(|status| PublishError::Rpc {
                what: "listing policies".into(),
                status,
            })?
            .into_inner();
        all.extend(r.policies);
        if r.next_page_token.is_empty() {
            return Ok(all);
        }
        page_token = r.next_page_token;
    }
}

/// Publishes a verified checkpoint (see [`read_checkpoint`]) as `ck.version`. `parent`
/// overrides the parent taken from the manifest (`il-<manifest parent>`, when the coordinator
/// has it). Publishing a version the coordinator already holds with the same weights is a
/// no-op; with other weights it is [`PublishError::Taken`] carrying the coordinator's message
/// (versions are immutable).
#[tracing::instrument(skip_all, fields(version = %ck.version))]
pub async fn publish(
    search: &mut SearchServiceClient<Channel>,
    work: &mut WorkServiceClient<Channel>,
    ck: &CheckpointPolicy,
    parent: Option<&str>,
) -> Result<Published, PublishError> {
    let size = ck.package.weights.len() + ck.package.manifest_json.len() + ENVELOPE_BYTES;
    if size > MAX_MESSAGE_BYTES {
        return Err(PublishError::TooLarge {
            size,
            limit: MAX_MESSAGE_BYTES,
        });
    }
    let known = list_policies(search).await?;
    let sha256 = ck.package.sha256();
    // The same name with other weights is sent anyway: the coordinator refuses it, and the
    // operator sees its reason.
    if known
        .iter()
        .any(|p| p.version == ck.version && p.weights_sha256.eq_ignore_ascii_case(&sha256))
    {
        return Ok(Published::AlreadyRegistered {
            version: ck.version.clone(),
        });
    }
    let parent = match parent {
        Some(p) => Some(p.to_string()),
        None => ck.manifest.parent.as_deref().and_then(|p| {
            let v = checkpoint_version(p);
            if known.iter().any(|k| k.version == v) {
                Some(v)
            } else {
                tracing::warn!(
                    parent = %v,
                    "the manifest's parent is not registered; publishing without a parent"
                );
                None
            }
        }),
    };
    let r = work
        .publish_policy(pb::PublishPolicyRequest {
            version: ck.version.clone(),
            manifest_json: ck.package.manifest_json.clone(),
            weights_sha256: sha256,
            weights: ck.package.weights.clone(),
            parent_version: parent.clone().unwrap_or_default(),
            ..Default::default()
        })
        .await;
    match r {
        Ok(r) => {
            let version = r.into_inner().version;
            tracing::info!(parent = ?parent, "policy published");
            Ok(Published::Registered { version, parent })
        }
        Err(s) if s.code() == Code::AlreadyExists => Err(PublishError::Taken {
            version: ck.version.clone(),
            message: s.message().to_string(),
        }),
        Err(status) => Err(PublishError::Rpc {
            what: format!("publishing {}", ck.version),
            status,
        }),
    }
}
