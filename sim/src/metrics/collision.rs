//! Per-frame collision detection: the first agent in dataset order whose box meets the ego's.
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

/// The collision of the ego with `agent` at `frame`, if their boxes meet.
#[inline]
pub(crate) fn check_agent(
    ego: &OrientedBox,
    agent: &AgentState,
    frame: usize,
) -> Option<CollisionEvent> {
    let b = agent.bbox();
    if !may_touch(ego, &b) || !ego.intersects(&b) {
        return None;
    }
    Some(CollisionEvent {
        kind: classify_collision(ego, &b),
        frame,
        track_id: agent.track_id,
    })
}

/// The first agent of `agents` (dataset order) that collides with the ego box, as l5kit's
/// `detect_collision` does; pedestrians and unknown objects count too.
pub fn detect_collision<'a>(
    ego: &OrientedBox,
    agents: impl IntoIterator<Item = &'a AgentState>,
    frame: usize,
) -> Option<CollisionEvent> {
    agents.into_iter().find_map(|a| check_agent(ego, a, frame))
}
