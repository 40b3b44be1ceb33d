//! The identifiers a search worker handles, as newtypes so that a scene id can never be passed
//! where a shard id is expected. To the worker they are opaque tokens the coordinator issued:
//! their format (UUIDs, row ids, version names) is the coordinator's business and is checked
//! there, so the worker never parses them. They are made from the wire strings once, where a
//! lease or a registration is decoded (`From<String>`), and turned back into wire strings only
//! when a request is built (`From<Id> for String`).

use std::borrow::Borrow;
use std::fmt;

macro_rules! opaque_id {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Default, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub struct $name(String);

        impl $name {
            /// The id as the wire spells it.
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl From<String> for $name {
            fn from(wire: String) -> Self {
                Self(wire)
            }
        }

        impl From<&str> for $name {
            fn from(wire: &str) -> Self {
                Self(wire.to_string())
            }
        }

        impl From<$name> for String {
            fn from(id: $name) -> String {
                id.0
            }
        }

        impl From<&$name> for String {
            fn from(id: &$name) -> String {
                id.0.clone()
            }
        }

        impl Borrow<str> for $name {
            fn borrow(&self) -> &str {
                &self.0
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }
    };
}

opaque_id!(
    /// This worker as the coordinator registered it (new after each registration).
    WorkerId
);
opaque_id!(
    /// A leased shard: a range of one scene's combinations.
    ShardId
);
opaque_id!(
    /// The batch a shard's scene belongs to.
    BatchId
);
opaque_id!(
    /// A scene of a batch.
    SceneId
);
opaque_id!(
    /// A registered policy version (its weights are named by hash beside it).
    PolicyVersion
);

/// A scene on the wire is (batch id, scene id): scene ids are unique only within their batch.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SceneRef {
    pub batch: BatchId,
    pub scene: SceneId,
}

impl From<&SceneRef> for drfsearch_proto::v1::SceneRef {
    fn from(r: &SceneRef) -> Self {
        Self {
            batch_id: r.batch.clone().into(),
            scene_id: r.scene.clone().into(),
        }
    }
}

impl fmt::Display for SceneRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "scene {} of batch {}", self.scene, self.batch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_keep_the_wire_string() {
        let shard = ShardId::from("17".to_string());
        assert_eq!(shard.as_str(), "17");
        assert_eq!(shard.to_string(), "17");
        assert_eq!(String::from(&shard), "17");
        let r = SceneRef {
            batch: BatchId::from("b-1"),
            scene: SceneId::from("4"),
        };
        let wire = drfsearch_proto::v1::SceneRef::from(&r);
        assert_eq!(
            (wire.batch_id.as_str(), wire.scene_id.as_str()),
            ("b-1", "4")
        );
        assert_eq!(r.to_string(), "scene 4 of batch b-1");
    }
}
