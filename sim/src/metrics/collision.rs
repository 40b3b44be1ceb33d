//! Per-frame collision detection: the agents whose boxes meet the ego's, the first in dataset
//! order being l5kit's collision.
//!
//! This is the hot part of the metrics (every frame of every unroll checks ~100 agents), so the
//! cheap centre-distance prefilter runs before the exact separating-axis test.

use serde::{Deserialize, Serialize};

use crate::geometry::{CollisionKind, OrientedBox, classify_collision, may_touch};
use crate::ids::TrackId;
use crate::scene::AgentState;

/// A collision of the ego with one agent at one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct CollisionEvent {
    pub kind: CollisionKind,
    /// Step index (0 = scenario start).
    pub frame: usize,
    pub track_id: TrackId,
}

/// The l5kit collision event of `agent`, whose box is known to meet the ego's.
pub(crate) fn event_of(ego: &OrientedBox, agent: &AgentState, frame: usize) -> CollisionEvent {
    CollisionEvent {
        kind: classify_collision(ego, &agent.bbox()),
        frame,
        track_id: agent.track_id,
    }
}

/// Whether `agent`'s box meets the ego's (the prefilter first).
#[inline]
pub(crate) fn touches(ego: &OrientedBox, agent: &AgentState) -> bool {
    let b = agent.bbox();
    may_touch(ego, &b) && ego.intersects(&b)
}

/// The first agent of `agents` (dataset order) that collides with the ego box, as l5kit's
/// `detect_collision` does; pedestrians and unknown objects count too.
pub fn detect_collision<'a>(
    ego: &OrientedBox,
    agents: impl IntoIterator<Item = &'a AgentState>,
    frame: usize,
) -> Option<CollisionEvent> {
    agents
        .into_iter()
        .find(|a| touches(ego, a))
        .map(|a| event_of(ego, a, frame))
}
