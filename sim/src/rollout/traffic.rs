//! The agent side of a rollout: the [`TrafficModel`] interface and log replay.
//!
//! A traffic model owns a set of agents (by track id) for one instance and moves them each step;
//! every other agent replays its log. DRF agents implement the same trait, so the engine never
//! changes when a new behaviour arrives.

use crate::ids::TrackId;
use crate::rollout::StepView;
use crate::scene::AgentState;

/// Moves the agents of one instance that do not simply replay their log.
pub trait TrafficModel: Send {
    /// The controlled tracks, in a fixed order; their logged states are replaced by simulated
    /// ones. Each must be present in the scenario's start frame.
    fn controlled(&self) -> &[TrackId];

    /// Computes the controlled agents' states at `view.step + 1`. `current[i]` is the state of
    /// `controlled()[i]` at `view.step` (also visible in `view.agents`); write `next[i]`.
    fn step(&mut self, view: &StepView<'_>, current: &[AgentState], next: &mut [AgentState]);
}

/// Every agent replays its log.
#[derive(Debug, Clone, Copy, Default)]
pub struct LogReplay;

impl TrafficModel for LogReplay {
    fn controlled(&self) -> &[TrackId] {
        &[]
    }

    fn step(&mut self, _view: &StepView<'_>, _current: &[AgentState], _next: &mut [AgentState]) {}
}
