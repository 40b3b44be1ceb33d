//! Newtype identifiers of the coordinator's entities, so that a scene id can never be passed
//! where a shard id is expected, and so parsing an id from the wire happens in one place.
//!
//! Batches and workers get random UUIDs (unguessable, safe to show); scenes and shards are
//! integer row ids (compact keys for the million-row results table); policy versions are names.

use std::fmt;

use serde::{Deserialize, Serialize};

/// A submitted batch (UUID, hyphenated lower case).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct BatchId(pub String);

/// A registered worker process (UUID).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct WorkerId(pub String);

/// One scene of a batch (database row id).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct SceneId(pub i64);

/// A shard: a range of one scene's combinations (database row id).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ShardId(pub i64);

/// An augmentation job (UUID).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct JobId(pub String);

/// A training round: the augmentation jobs of one policy version leased as one unit (UUID).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct RoundId(pub String);

/// A policy version name: 1-64 characters of `[A-Za-z0-9._-]`.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct PolicyVersion(pub String);

/// A SearchService client, as the per-client limits and quotas know it: the first 16 bytes of a
/// domain-separated SHA-256 of its `authorization` header (a token's digest, never the token;
/// every client without a header shares one key). Stored with the batches it submits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ClientKey(pub [u8; 16]);

impl ClientKey {
    /// The key of a call whose `authorization` header is `header` (empty: none).
    pub fn of_authorization(header: &[u8]) -> Self {
        use sha2::{Digest, Sha256};
        let d = Sha256::new()
            .chain_update(b"drfsearch client key\0")
            .chain_update(header)
            .finalize();
        let mut k = [0u8; 16];
        k.copy_from_slice(&d[..16]);
        Self(k)
    }
}

/// Why a string is not a valid id.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{value}` is not a valid {kind} id")]
pub struct BadId {
    pub kind: &'static str,
    pub value: String,
}

impl BatchId {
    pub fn random() -> Self {
        Self(uuid::Uuid::new_v4().to_string())
    }
    pub fn parse(s: &str) -> Result<Self, BadId> {
        parse_uuid(s, "batch").map(Self)
    }
}

impl WorkerId {
    pub fn random() -> Self {
        Self(uuid::Uuid::new_v4().to_string())
    }
    pub fn parse(s: &str) -> Result<Self, BadId> {
        parse_uuid(s, "worker").map(Self)
    }
}

impl JobId {
    pub fn random() -> Self {
        Self(uuid::Uuid::new_v4().to_string())
    }
    pub fn parse(s: &str) -> Result<Self, BadId> {
        parse_uuid(s, "augmentation job").map(Self)
    }
}

impl RoundId {
    pub fn random() -> Self {
        Self(uuid::Uuid::new_v4().to_string())
    }
    pub fn parse(s: &str) -> Result<Self, BadId> {
        parse_uuid(s, "training round").map(Self)
    }
}

impl SceneId {
    pub fn parse(s: &str) -> Result<Self, BadId> {
        parse_int(s, "scene").map(Self)
    }
}

impl ShardId {
    pub fn parse(s: &str) -> Result<Self, BadId> {
        parse_int(s, "shard").map(Self)
    }
}

impl PolicyVersion {
    pub fn parse(s: &str) -> Result<Self, BadId> {
        let ok = !s.is_empty()
            && s.len() <= 64
            && s.bytes()
                .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
        if ok {
            Ok(Self(s.to_string()))
        } else {
            Err(BadId {
                kind: "policy version",
                value: s.chars().take(80).collect(),
            })
        }
    }
}

fn parse_uuid(s: &str, kind: &'static str) -> Result<String, BadId> {
    uuid::Uuid::parse_str(s)
        .map(|u| u.hyphenated().to_string())
        .map_err(|_| BadId {
            kind,
            value: s.chars().take(80).collect(),
        })
}

fn parse_int(s: &str, kind: &'static str) -> Result<i64, BadId> {
    s.parse::<i64>()
        .ok()
        .filter(|v| *v > 0)
        .ok_or_else(|| BadId {
            kind,
            value: s.chars().take(80).collect(),
        })
}

macro_rules! display {
    ($($t:ty),*) => {$(
        impl fmt::Display for $t {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                write!(f, "{}", self.0)
            }
        }
    )*};
}
display!(
    BatchId,
    WorkerId,
    SceneId,
    ShardId,
    JobId,
    RoundId,
    PolicyVersion
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_parse_and_reject() {
        let b = BatchId::random();
        assert_eq!(BatchId::parse(&b.0), Ok(b.clone()));
        assert_eq!(BatchId::parse("nope").map_err(|e| e.kind), Err("batch"));
        assert_eq!(ShardId::parse("17"), Ok(ShardId(17)));
        assert!(ShardId::parse("0").is_err());
        assert!(SceneId::parse("-3").is_err());
        assert!(PolicyVersion::parse("il-v1.2_a").is_ok());
        assert!(PolicyVersion::parse("").is_err());
        assert!(PolicyVersion::parse("a b").is_err());
        assert!(PolicyVersion::parse(&"x".repeat(65)).is_err());
    }
}
