//! The ego side of a rollout: the batched [`EgoPolicy`] interface and scripted policies.
//!
//! A policy plans for a whole batch at once so that a neural planner can run one batched
//! forward pass per simulation step; scripted policies simply loop.

use std::fmt;
use std::str::FromStr;

use crate::geometry::Pose2;
use crate::rollout::StepView;

/// What a policy decides for one instance at one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EgoAction {
    /// The next pose in the ego's current frame (what a planner's first waypoint gives).
    Relative(Pose2),
    /// The next pose in the world frame (exact log replay).
    Absolute(Pose2),
}

/// A policy failure (for example a tensor error in a neural policy).
#[derive(Debug, thiserror::Error)]
#[error("ego policy `{policy}` failed: {cause}")]
pub struct PolicyError {
    pub policy: String,
    pub cause: Box<dyn std::error::Error + Send + Sync>,
}

/// Drives the ego of every instance in a batch.
pub trait EgoPolicy: Send + Sync {
    /// A short name for logs and tables.
    fn name(&self) -> String;

    /// Plans one 0.1 s step for every view; `actions[i]` answers `batch[i]`. Both slices have
    /// the same length.
    fn plan(&self, batch: &[StepView<'_>], actions: &mut [EgoAction]) -> Result<(), PolicyError>;

    /// [`EgoPolicy::plan`], adding to `timing` the time spent building inputs and in forward
    /// passes where the policy can tell them apart (a neural planner). The default tells
    /// nothing and just plans.
    fn plan_timed(
        &self,
        batch: &[StepView<'_>],
        actions: &mut [EgoAction],
        timing: &mut PlanTiming,
    ) -> Result<(), PolicyError> {
        let _ = timing;
        self.plan(batch, actions)
    }
}

/// Time inside [`EgoPolicy::plan_timed`] that a policy can attribute: building its inputs and
/// its forward passes. The rest of the call is the policy's own overhead.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlanTiming {
    pub features: std::time::Duration,
    pub forward: std::time::Duration,
}

/// Scripted egos for tests and baselines.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ScriptedEgo {
    /// Follow the logged ego poses exactly.
    Replay,
    /// Stay where it is.
    Stop,
    /// Move this many metres per step along the current heading.
    Advance(f64),
}

impl EgoPolicy for ScriptedEgo {
    fn name(&self) -> String {
        self.to_string()
    }

    fn plan(&self, batch: &[StepView<'_>], actions: &mut [EgoAction]) -> Result<(), PolicyError> {
        for (view, action) in batch.iter().zip(actions.iter_mut()) {
            *action = match *self {
                ScriptedEgo::Replay => {
                    EgoAction::Absolute(view.scenario.logged_ego(view.step as isize + 1))
                }
                ScriptedEgo::Stop => EgoAction::Relative(Pose2::default()),
                ScriptedEgo::Advance(d) => EgoAction::Relative(Pose2::new(d, 0.0, 0.0)),
            };
        }
        Ok(())
    }
}

impl fmt::Display for ScriptedEgo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ScriptedEgo::Replay => write!(f, "replay"),
            ScriptedEgo::Stop => write!(f, "stop"),
            ScriptedEgo::Advance(d) => write!(f, "advance:{d}"),
        }
    }
}

/// Why a scripted-ego spec did not parse.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("unknown ego `{0}`: expected `replay`, `stop` or `advance:<metres per step>`")]
pub struct ParseEgoError(pub String);

impl FromStr for ScriptedEgo {
    type Err = ParseEgoError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = || ParseEgoError(s.to_string());
        match s.trim() {
            "replay" | "log" => Ok(ScriptedEgo::Replay),
            "stop" => Ok(ScriptedEgo::Stop),
            other => {
                let d = other.strip_prefix("advance:").ok_or_else(err)?;
                let d: f64 = d.parse().map_err(|_| err())?;
                if d.is_finite() {
                    Ok(ScriptedEgo::Advance(d))
                } else {
                    Err(err())
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_specs() {
        assert_eq!("replay".parse::<ScriptedEgo>(), Ok(ScriptedEgo::Replay));
        assert_eq!("stop".parse::<ScriptedEgo>(), Ok(ScriptedEgo::Stop));
        assert_eq!(
            "advance:2.5".parse::<ScriptedEgo>(),
            Ok(ScriptedEgo::Advance(2.5))
        );
        assert!("advance:x".parse::<ScriptedEgo>().is_err());
        assert!("advance:NaN".parse::<ScriptedEgo>().is_err());
        assert!("fly".parse::<ScriptedEgo>().is_err());
    }
}
