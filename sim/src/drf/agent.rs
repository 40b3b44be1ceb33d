//! DRF-controlled traffic agents: a [`TrafficModel`] that moves each of its tracks along the
//! track's own logged path at the speed the risk-threshold controller chooses (DRF.md
//! section 3), perceiving the ego and every other vehicle of the step.
//!
//! Everything that does not change during an unroll (paths, desired speeds, validated
//! parameters) is prepared in [`DrfTraffic::new`]; a step allocates nothing once the sample
//! buffer has grown to the scene's size.

use crate::DT;
use crate::geometry::OrientedBox;
use crate::ids::TrackId;
use crate::rollout::{StepView, TrafficModel};
use crate::scenario::Scenario;
use crate::scene::{AgentState, ego_box};

use super::controller::{Decision, next_speed, sample_range};
use super::field::Field;
use super::params::{DrfParams, ParamsError};
use super::path::{LoggedPath, MIN_SPACING, PathCursor};
use super::risk::{BoxInField, RiskSamples};

/// Why a DRF traffic model could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DrfTrafficError {
    #[error("{tracks} DRF tracks were given but {params} parameter sets")]
    CountMismatch { tracks: usize, params: usize },
    #[error("scene {scene}: DRF track {track} is not in the start frame {frame}")]
    MissingTrack {
        scene: usize,
        frame: usize,
        track: TrackId,
    },
    #[error("DRF track {track} is listed twice")]
    DuplicateTrack { track: TrackId },
    #[error("DRF track {track}: {source}")]
    Params {
        track: TrackId,
        #[source]
        source: ParamsError,
    },
}

/// One controlled agent's fixed setup and running state.
#[derive(Debug, Clone)]
struct Agent {
    track: TrackId,
    params: DrfParams,
    path: LoggedPath,
    v_des: f64,
    /// Arc length along the path of the current state.
    s: f64,
    cursor: PathCursor,
    last: Option<Decision>,
}

/// DRF traffic agents for one scenario.
#[derive(Debug, Clone)]
pub struct DrfTraffic {
    tracks: Vec<TrackId>,
    agents: Vec<Agent>,
    /// Reused quadrature buffer.
    samples: RiskSamples,
}

impl DrfTraffic {
    /// Controls `tracks` of `scenario`, track `i` with `params[i]`. Each track must be in the
    /// start frame; its path is its logged positions from there to the last kept frame.
    pub fn new(
        scenario: &Scenario,
        tracks: &[TrackId],
        params: &[DrfParams],
    ) -> Result<DrfTraffic, DrfTrafficError> {
        if tracks.len() != params.len() {
            return Err(DrfTrafficError::CountMismatch {
                tracks: tracks.len(),
                params: params.len(),
            });
        }
        let origin = scenario.history_len();
        let frames = scenario.all_frames();
        let mut agents = Vec::with_capacity(tracks.len());
        for (k, (&track, p)) in tracks.iter().zip(params).enumerate() {
            if tracks[..k].contains(&track) {
                return Err(DrfTrafficError::DuplicateTrack { track });
            }
            p.validate()
                .map_err(|source| DrfTrafficError::Params { track, source })?;
            let start = scenario
                .frame(0)
                .agents
                .iter()
                .find(|a| a.track_id == track)
                .ok_or(DrfTrafficError::MissingTrack {
                    scene: scenario.scene_index,
                    frame: scenario.start_frame,
                    track,
                })?;
            let states = || {
                frames
                    .iter()
                    .filter_map(move |f| f.agents.iter().find(|a| a.track_id == track))
            };
            let logged_max = states().map(|a| a.speed).fold(0.0f64, f64::max);
            let path = LoggedPath::new(
                frames[origin..]
                    .iter()
                    .filter_map(|f| f.agents.iter().find(|a| a.track_id == track))
                    .map(|a| a.position),
                start.yaw,
                MIN_SPACING,
            );
            agents.push(Agent {
                track,
                v_des: p.desired_speed.resolve(logged_max),
                params: p.clone(),
                path,
                s: 0.0,
                cursor: PathCursor::default(),
                last: None,
            });
        }
        tracing::debug!(
            scene = scenario.scene_index,
            start_frame = scenario.start_frame,
            agents = agents.len(),
            "DRF traffic ready"
        );
        Ok(DrfTraffic {
            tracks: tracks.to_vec(),
            agents,
            samples: RiskSamples::new(),
        })
    }

    /// The parameters of controlled track `i`.
    pub fn params(&self, i: usize) -> Option<&DrfParams> {
        self.agents.get(i).map(|a| &a.params)
    }

    /// The desired speed v_des of controlled track `i` (m/s).
    pub fn desired_speed(&self, i: usize) -> Option<f64> {
        self.agents.get(i).map(|a| a.v_des)
    }

    /// The logged path of controlled track `i`.
    pub fn path(&self, i: usize) -> Option<&LoggedPath> {
        self.agents.get(i).map(|a| &a.path)
    }

    /// The controller's last decision for controlled track `i` (`None` before the first step).
    pub fn last_decision(&self, i: usize) -> Option<Decision> {
        self.agents.get(i).and_then(|a| a.last)
    }
}

/// Distance from a car's reference point to the near end of box `b` if the car's predicted
/// path runs through `b` (the path's centre line crosses it) ahead of the car.
fn lead_gap(field: &Field, b: &OrientedBox, at: &BoxInField) -> Option<f64> {
    let fc = at.point;
    if fc.s < 0.0 {
        return None;
    }
    let (uf, ul) = b.axes();
    let (uf, ul) = (field.local_dir(uf), field.local_dir(ul));
    let lat = field.lateral_dir_local(at.centre);
    let (hl, hw) = (0.5 * b.length, 0.5 * b.width);
    let across =
        hl * (uf.x * lat.x + uf.y * lat.y).abs() + hw * (ul.x * lat.x + ul.y * lat.y).abs();
    if fc.lateral.abs() > across {
        return None;
    }
    // Tangent = lateral rotated by 90 degrees.
    let along = hl * (uf.x * lat.y - uf.y * lat.x).abs() + hw * (ul.x * lat.y - ul.y * lat.x).abs();
    Some(fc.s - along)
}

impl TrafficModel for DrfTraffic {
    fn controlled(&self) -> &[TrackId] {
        &self.tracks
    }

    fn step(&mut self, view: &StepView<'_>, current: &[AgentState], next: &mut [AgentState]) {
        let ego = ego_box(&view.ego_pose());
        for (i, agent) in self.agents.iter_mut().enumerate() {
            let (Some(cur), Some(out)) = (current.get(i), next.get_mut(i)) else {
                continue;
            };
            if view.step == 0 {
                agent.s = 0.0;
                agent.cursor = PathCursor::default();
            }
            let params = &agent.params;
            let v = if cur.speed.is_finite() {
                cur.speed.max(0.0)
            } else {
                0.0
            };
            let pose = cur.pose();
            let kappa = agent.path.curvature_ahead(
                &pose,
                agent.s,
                params.steering_lookahead,
                &agent.cursor,
            );
            let steering = (params.wheelbase * kappa).atan();
            // The field's shape does not depend on p; the controller picks p afterwards.
            let field = Field::new(pose, steering, &params.field(1.0));
            let d_max = sample_range(params, v);
            let lead_range = params.lead_range_factor * params.safe_distance;
            let reach = d_max.max(lead_range);
            let samples = &mut self.samples;
            samples.clear();
            let mut lead_close = false;
            let mut perceive = |b: &OrientedBox| {
                // No point of a box farther than `reach` (straight-line distance bounds arc
                // length) can matter.
                let r = reach + b.half_diagonal();
                if (b.center - cur.position).norm_squared() > r * r {
                    return;
                }
                let at = BoxInField::new(&field, b);
                if !lead_close {
                    lead_close = lead_gap(&field, b, &at).is_some_and(|g| g <= lead_range);
                }
                samples.add_box_at(&field, b, &at, d_max, params.vehicle_cost);
            };
            perceive(&ego);
            for a in view.agents {
                if a.track_id != agent.track && a.class.is_vehicle() {
                    perceive(&a.bbox());
                }
            }
            let decision = next_speed(samples, v, agent.v_des, lead_close, params, DT);
            agent.s += decision.speed * DT;
            let p = agent.path.pose_at(agent.s, &mut agent.cursor);
            agent.last = Some(decision);
            *out = AgentState {
                position: p.position(),
                yaw: p.yaw,
                speed: decision.speed,
                ..*cur
            };
        }
    }
}
