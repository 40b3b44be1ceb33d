//! Which agents a search gives DRF behaviours to.
//!
//! The M vehicles nearest the ego at the scenario's first frame, within a radius, that are
//! present in every frame of the window (a DRF agent needs its logged path for the whole
//! unroll), ordered nearest first. Bit i of a combination index belongs to the i-th of them.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::ids::TrackId;
use crate::scenario::Scenario;

/// How DRF agents are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SelectionConfig {
    /// M: how many agents get a behaviour (2^M combinations).
    pub agents: usize,
    /// Only vehicles whose centre is within this distance of the ego at step 0 (m).
    pub radius: f64,
    /// The largest M accepted (2^M unrolls per scenario grow fast).
    pub max_agents: usize,
    /// Search with fewer agents than asked for when the scenario has fewer candidates,
    /// instead of failing.
    pub allow_fewer: bool,
    /// Skip vehicles whose logged speed never exceeds this over the window (m/s): a DRF agent
    /// sets its own speed, so a parked car would otherwise pull out into traffic.
    pub min_logged_speed: f64,
}

impl Default for SelectionConfig {
    fn default() -> Self {
        Self {
            agents: 6,
            radius: 60.0,
            max_agents: 12,
            allow_fewer: false,
            min_logged_speed: 1.0,
        }
    }
}

/// Why agents could not be chosen.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum SelectionError {
    #[error("agents: {agents} is above the limit of {max} (2^{agents} combinations)")]
    TooManyAgents { agents: usize, max: usize },
    #[error("radius: {0} m must be positive and finite")]
    BadRadius(f64),
    #[error("min_logged_speed: {0} m/s must be non-negative and finite")]
    BadMinSpeed(f64),
    #[error(
        "scene {scene}, frame {frame}: only {found} moving vehicles within {radius} m are present for the whole \
         {steps}-step window, {wanted} were asked for (lower --agents, raise --radius, or allow fewer)"
    )]
    NotEnoughAgents {
        scene: usize,
        frame: usize,
        steps: usize,
        radius: f64,
        wanted: usize,
        found: usize,
    },
}

impl SelectionConfig {
    pub fn validate(&self) -> Result<(), SelectionError> {
        if self.agents > self.max_agents || self.agents > 63 {
            return Err(SelectionError::TooManyAgents {
                agents: self.agents,
                max: self.max_agents.min(63),
            });
        }
        if !(self.radius.is_finite() && self.radius > 0.0) {
            return Err(SelectionError::BadRadius(self.radius));
        }
        if !(self.min_logged_speed.is_finite() && self.min_logged_speed >= 0.0) {
            return Err(SelectionError::BadMinSpeed(self.min_logged_speed));
        }
        Ok(())
    }
}

/// The scenario's DRF agents, nearest first (ties by track id).
pub fn select_agents(
    scenario: &Scenario,
    cfg: &SelectionConfig,
) -> Result<Vec<TrackId>, SelectionError> {
    cfg.validate()?;
    let start = scenario.frame(0);
    let ego = start.ego.position();
    let near: Vec<(f64, TrackId)> = start
        .agents
        .iter()
        .filter(|a| a.class.is_vehicle())
        .map(|a| ((a.position - ego).norm(), a.track_id))
        .filter(|(d, _)| *d <= cfg.radius)
        .collect();
    // Frames of the window each candidate is present in, counted in one pass over the window
    // (linear in its agent observations: a frame of thousands of agents costs thousands, not
    // millions). A count reaches `t` only if the agent is in every frame up to `t`.
    let mut present: HashMap<TrackId, usize> = near.iter().map(|(_, id)| (*id, 0)).collect();
    for t in 1..=scenario.steps {
        for a in &scenario.frame(t).agents {
            if let Some(n) = present.get_mut(&a.track_id)
                && *n == t - 1
            {
                *n = t;
            }
        }
    }
    let mut candidates: Vec<(f64, TrackId)> = near
        .into_iter()
        .filter(|(_, id)| present.get(id) == Some(&scenario.steps))
        .collect();
    candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    if candidates.len() < cfg.agents && !cfg.allow_fewer {
        return Err(SelectionError::NotEnoughAgents {
            scene: scenario.scene_index,
            frame: scenario.start_frame,
            steps: scenario.steps,
            radius: cfg.radius,
            wanted: cfg.agents,
            found: candidates.len(),
        });
    }
    Ok(candidates
        .into_iter()
        .take(cfg.agents)
        .map(|(_, id)| id)
        .collect())
}
