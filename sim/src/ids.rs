//! Newtype identifiers shared across the domain, so a track id can never be confused with an
//! index into a frame's agent list.

use serde::{Deserialize, Serialize};
use std::fmt;

/// A Lyft track id: the same physical agent across the frames of one scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct TrackId(pub u64);

impl fmt::Display for TrackId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}
