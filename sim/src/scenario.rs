//! Scenario windows: the fixed-length slice of a scene that one closed-loop unroll covers.
//!
//! A scenario is `steps` simulated steps starting at `start_frame` (step 0 is the logged start
//! state), plus up to `history` logged frames before it (a policy's inputs look back) and up to
//! `future` logged frames after its end (expert targets and the ego's route look ahead). It owns
//! a copy of those frames, so it is small, self-contained and serialisable: workers receive
//! scenarios inline and need no access to the dataset.

use serde::{Deserialize, Serialize};

use crate::geometry::Pose2;
use crate::scene::{LoggedFrame, Scene};

/// Where a scenario window starts and how long it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ScenarioConfig {
    /// Scene-local frame index of step 0.
    pub start_frame: usize,
    /// Number of simulated 0.1 s steps (default 40 = 4 s).
    pub steps: usize,
    /// Logged frames kept before the start, when the scene has them (default 3).
    pub history: usize,
    /// Logged frames kept after the last step, when the scene has them (default 10 = 1 s).
    pub future: usize,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        Self {
            start_frame: 0,
            steps: 40,
            history: 3,
            future: 10,
        }
    }
}

/// Why a window cannot be cut from a scene.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ScenarioError {
    #[error("steps must be at least 1")]
    NoSteps,
    #[error(
        "scene {scene} has {frames} frames: a window of {steps} steps from frame {start} needs frame {needed}"
    )]
    OutOfScene {
        scene: usize,
        frames: usize,
        start: usize,
        steps: usize,
        needed: usize,
    },
}

/// A scenario window with its logged frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scenario {
    pub scene_index: usize,
    pub start_frame: usize,
    pub steps: usize,
    /// Logged frames from `start_frame - history_len` to `start_frame + steps + future_len`.
    frames: Vec<LoggedFrame>,
    /// Index into `frames` of step 0.
    origin: usize,
}

impl Scenario {
    /// Cuts a window out of a scene; history and future are clamped to what the scene has.
    pub fn from_scene(scene: &Scene, cfg: &ScenarioConfig) -> Result<Scenario, ScenarioError> {
        if cfg.steps == 0 {
            return Err(ScenarioError::NoSteps);
        }
        let last = cfg.start_frame + cfg.steps;
        if last >= scene.frames.len() {
            return Err(ScenarioError::OutOfScene {
                scene: scene.index,
                frames: scene.frames.len(),
                start: cfg.start_frame,
                steps: cfg.steps,
                needed: last,
            });
        }
        let lo = cfg.start_frame.saturating_sub(cfg.history);
        let hi = (last + cfg.future).min(scene.frames.len() - 1);
        Ok(Scenario {
            scene_index: scene.index,
            start_frame: cfg.start_frame,
            steps: cfg.steps,
            frames: scene.frames[lo..=hi].to_vec(),
            origin: cfg.start_frame - lo,
        })
    }

    /// Builds a scenario from frames directly (synthetic or inline scenes): `frames[origin]` is
    /// step 0 and `frames` must reach at least step `steps`.
    pub fn from_frames(
        scene_index: usize,
        frames: Vec<LoggedFrame>,
        origin: usize,
        steps: usize,
    ) -> Result<Scenario, ScenarioError> {
        if steps == 0 {
            return Err(ScenarioError::NoSteps);
        }
        if origin + steps >= frames.len() {
            return Err(ScenarioError::OutOfScene {
                scene: scene_index,
                frames: frames.len(),
                start: origin,
                steps,
                needed: origin + steps,
            });
        }
        let start_frame = frames[origin].frame_index;
        Ok(Scenario {
            scene_index,
            start_frame,
            steps,
            frames,
            origin,
        })
    }

    /// Logged frame at step `t` (negative: history; beyond `steps`: future), if kept.
    #[inline]
    pub fn logged(&self, t: isize) -> Option<&LoggedFrame> {
        let i = self.origin as isize + t;
        if i < 0 {
            None
        } else {
            self.frames.get(i as usize)
        }
    }

    /// Logged frame at simulated step `t` in `0..=steps` (always present by construction).
    #[inline]
    pub fn frame(&self, t: usize) -> &LoggedFrame {
        &self.frames[self.origin + t.min(self.steps)]
    }

    /// Logged ego pose at step `t`, clamped to the kept frames at both ends.
    pub fn logged_ego(&self, t: isize) -> Pose2 {
        let i = (self.origin as isize + t).clamp(0, self.frames.len() as isize - 1);
        self.frames[i as usize].ego
    }

    /// Logged frames kept before step 0.
    pub fn history_len(&self) -> usize {
        self.origin
    }

    /// Logged frames kept after step `steps`.
    pub fn future_len(&self) -> usize {
        self.frames.len() - 1 - self.origin - self.steps
    }

    /// All kept frames, oldest first.
    pub fn all_frames(&self) -> &[LoggedFrame] {
        &self.frames
    }

    /// The logged ego poses of the simulated window, steps `0..=steps`.
    pub fn logged_ego_path(&self) -> impl Iterator<Item = Pose2> + '_ {
        self.frames[self.origin..=self.origin + self.steps]
            .iter()
            .map(|f| f.ego)
    }

    /// A copy with a different number of steps (clamped to the kept frames).
    pub fn with_steps(&self, steps: usize) -> Scenario {
        let max = self.frames.len() - 1 - self.origin;
        Scenario {
            steps: steps.clamp(1, max.max(1)),
            ..self.clone()
        }
    }
}
