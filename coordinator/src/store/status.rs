//! The lifecycles of batches, scenes and shards as enums, with their SQL spelling.
//!
//! The database keeps statuses as the lower-case words its `CHECK` constraints list (dashboards
//! filter on them: `WHERE status = 'complete'`), so that is the one textual form. Rust code
//! never compares status strings: rows decode into these enums (sqlx `Decode`, an unknown word
//! is an error naming it) and binds encode from them, so a misspelt status cannot compile.

use std::fmt;

use sqlx::encode::IsNull;
use sqlx::error::BoxDynError;
use sqlx::sqlite::{SqliteTypeInfo, SqliteValueRef};
use sqlx::{Database, Decode, Encode, Sqlite, Type};

/// A status word in the database that none of the enums knows (edited by hand, or written by
/// a newer coordinator).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {kind} status `{word}`")]
pub struct UnknownStatus {
    pub kind: &'static str,
    pub word: String,
}

macro_rules! status_enum {
    ($(#[$doc:meta])* $name:ident, $kind:literal { $($(#[$vdoc:meta])* $variant:ident = $word:literal),+ $(,)? }) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum $name {
            $($(#[$vdoc])* $variant),+
        }

        impl $name {
            /// Every status, in lifecycle order.
            pub const ALL: &'static [$name] = &[$($name::$variant),+];

            /// The word stored in the database.
            pub fn as_str(&self) -> &'static str {
                match self {
                    $($name::$variant => $word),+
                }
            }

            /// The status a stored word names.
            pub fn parse(s: &str) -> Result<Self, UnknownStatus> {
                match s {
                    $($word => Ok($name::$variant),)+
                    _ => Err(UnknownStatus { kind: $kind, word: s.to_string() }),
                }
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl Type<Sqlite> for $name {
            fn type_info() -> SqliteTypeInfo {
                <&str as Type<Sqlite>>::type_info()
            }
            fn compatible(ty: &SqliteTypeInfo) -> bool {
                <&str as Type<Sqlite>>::compatible(ty)
            }
        }

        impl Encode<'_, Sqlite> for $name {
            fn encode_by_ref(
                &self,
                buf: &mut <Sqlite as Database>::ArgumentBuffer,
            ) -> Result<IsNull, BoxDynError> {
                <&str as Encode<Sqlite>>::encode_by_ref(&self.as_str(), buf)
            }
        }

        impl<'r> Decode<'r, Sqlite> for $name {
            fn decode(value: SqliteValueRef<'r>) -> Result<Self, BoxDynError> {
                let word = <&str as Decode<Sqlite>>::decode(value)?;
                Ok($name::parse(word)?)
            }
        }
    };
}

status_enum!(
    /// Lifecycle of a batch: `pending` until its first lease, `running`, then one of the three
    /// terminal states.
    BatchStatus, "batch" {
        Pending = "pending",
        Running = "running",
        Succeeded = "succeeded",
        Failed = "failed",
        Cancelled = "cancelled",
    }
);

status_enum!(
    /// Lifecycle of a scene: `pending` until its first lease, `running`, then `complete`
    /// (every result stored, critical pick made), `failed` (a shard ran out of attempts) or
    /// `cancelled`.
    SceneStatus, "scene" {
        Pending = "pending",
        Running = "running",
        Complete = "complete",
        Failed = "failed",
        Cancelled = "cancelled",
    }
);

status_enum!(
    /// Lifecycle of a shard: `pending` in the queue, `leased` to a worker until its deadline
    /// (back to `pending` when it expires), then `done`, `failed` (last attempt used up) or
    /// `cancelled`.
    ShardStatus, "shard" {
        Pending = "pending",
        Leased = "leased",
        Done = "done",
        Failed = "failed",
        Cancelled = "cancelled",
    }
);

impl BatchStatus {
    /// Whether the batch has ended (no shard of it will be leased again).
    pub fn is_terminal(&self) -> bool {
        matches!(self, Self::Succeeded | Self::Failed | Self::Cancelled)
    }
}

impl SceneStatus {
    /// Whether the scene has ended.
    pub fn is_terminal(&self) -> bool {
        matches!(self, Self::Complete | Self::Failed | Self::Cancelled)
    }
}

impl ShardStatus {
    /// Whether results may still be stored for the shard.
    pub fn is_open(&self) -> bool {
        matches!(self, Self::Pending | Self::Leased)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sqlx::sqlite::SqlitePoolOptions;

    #[test]
    fn every_status_word_parses_back() {
        for s in BatchStatus::ALL {
            assert_eq!(BatchStatus::parse(s.as_str()), Ok(*s));
        }
        for s in SceneStatus::ALL {
            assert_eq!(SceneStatus::parse(s.as_str()), Ok(*s));
        }
        for s in ShardStatus::ALL {
            assert_eq!(ShardStatus::parse(s.as_str()), Ok(*s));
        }
        let e = SceneStatus::parse("done").expect_err("a shard word, not a scene's");
        assert_eq!(e.to_string(), "unknown scene status `done`");
    }

    /// The enums bind and decode as the words of the schema's CHECK constraints.
    #[tokio::test]
    async fn statuses_round_trip_through_sqlite() {
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            .connect("sqlite::memory:")
            .await
            .expect("in-memory database");
        let back: ShardStatus = sqlx::query_scalar("SELECT ?")
            .bind(ShardStatus::Leased)
            .fetch_one(&pool)
            .await
            .expect("round trip");
        assert_eq!(back, ShardStatus::Leased);
        let err = sqlx::query_scalar::<_, SceneStatus>("SELECT 'exploded'")
            .fetch_one(&pool)
            .await
            .expect_err("an unknown word is an error");
        assert!(
            err.to_string().contains("unknown scene status `exploded`"),
            "{err}"
        );
    }
}
