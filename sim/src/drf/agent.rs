//! DRF-controlled traffic agents: a [`TrafficModel`] that moves each of its tracks along the
//! track's own logged path at the speed the risk-threshold controller chooses (DRF.md
//! section 3), perceiving the ego and every other vehicle of the step.
//!
//! Everything that does not change during an unroll (paths, desired speeds, validated
//! parameters) is prepared in [`DrfTraffic::new`]; a step allocates nothing once the sample
//! buffer has grown to the scene's size.
//!
//! The combinations of one search batch differ only in which behaviour each agent has, and
//! while their worlds are identical ([`crate::rollout::Sharing`]) agent `i` decides the same way
//! in every combination that gives it the same behaviour: its state, its arc length along the
//! path and everything it perceives are the same bits. [`SharedDecisions`] lets the traffic of
//! a batch's combinations compute each such decision once per world and copy it to the rest.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use crate::DT;
use crate::geometry::{OrientedBox, Pose2};
use crate::ids::TrackId;
use crate::rollout::{StepView, TrafficModel, WorldId};
use crate::scenario::Scenario;
use crate::scene::{AgentState, ego_box};

use super::controller::{Decision, next_speed, sample_window};
use super::field::Field;
use super::params::{DrfParams, ParamsError};
use super::path::{LoggedPath, MIN_SPACING, PathCursor};
use super::risk::{BoxInField, RiskSamples};

/// The sharpest path curvature a DRF agent's field follows (1/m): a 5 m turning radius.
pub const MAX_CURVATURE: f64 = 1.0 / 5.0;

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
    #[error("DRF track {track}: {cause}")]
    Params { track: TrackId, cause: ParamsError },
    #[error(
        "DRF track {track}: behaviour {behaviour} was registered with other parameters in the \
         shared decisions"
    )]
    SharedBehaviour { track: TrackId, behaviour: u32 },
}

/// One agent's step, as decided in some world: what a traffic model sharing it copies.
#[derive(Debug, Clone, Copy)]
struct SharedStep {
    state: AgentState,
    s: f64,
    cursor: PathCursor,
    decision: Decision,
}

#[derive(Debug, Default)]
struct DecisionTable {
    /// The (unroll, step) the entries belong to; older entries are dropped.
    at: Option<(u64, usize)>,
    /// (world instance, agent index, behaviour) -> that agent's step.
    steps: HashMap<(usize, usize, u32), SharedStep>,
    /// (agent index, behaviour) -> the parameters registered for it.
    behaviours: HashMap<(usize, u32), DrfParams>,
}

/// Decisions shared between the DRF traffic of one batch's combinations (same scenario, same
/// tracks in the same order): agent `i` with behaviour `b` decides once per world.
///
/// Exact because a world id ([`WorldId`]) names the same bits for every view carrying it and an
/// agent's decision reads nothing else besides its parameters, which a behaviour id pins
/// ([`DrfTraffic::sharing_decisions`] refuses a behaviour registered with other parameters).
#[derive(Debug, Clone, Default)]
pub struct SharedDecisions(Arc<Mutex<DecisionTable>>);

impl SharedDecisions {
    pub fn new() -> Self {
        Self::default()
    }

    fn table(&self) -> std::sync::MutexGuard<'_, DecisionTable> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// A vehicle that keeps its logged path and takes its speed from the DRF controller: the part
/// of a DRF traffic agent that the DRF-controlled ego ([`crate::augment::DrfEgo`]) shares.
#[derive(Debug, Clone)]
pub(crate) struct PathDriver {
    pub(crate) params: DrfParams,
    pub(crate) path: LoggedPath,
    pub(crate) v_des: f64,
    /// Arc length along the path of the current state.
    pub(crate) s: f64,
    pub(crate) cursor: PathCursor,
}

impl PathDriver {
    /// The controller's decision at `pose` and speed `v` among the vehicles `others` (boxes, in
    /// perception order). `samples` is the reused quadrature buffer.
    pub(crate) fn decide(
        &self,
        pose: &Pose2,
        v: f64,
        others: impl Iterator<Item = OrientedBox>,
        samples: &mut RiskSamples,
    ) -> Decision {
        let params = &self.params;
        let v = if v.is_finite() { v.max(0.0) } else { 0.0 };
        let kappa =
            self.path
                .curvature_ahead(pose, self.s, params.steering_lookahead, &self.cursor);
        // A crawling agent on a jittery logged path reads curvatures no car can drive
        // (radius ~2 m); cap them at a passenger car's tightest turn, 5 m.
        let kappa = kappa.clamp(-MAX_CURVATURE, MAX_CURVATURE);
        let steering = (params.wheelbase * kappa).atan();
        // The field's shape does not depend on p; the controller picks p afterwards.
        let field = Field::new(*pose, steering, &params.field(1.0));
        let window = sample_window(params, v);
        let lead_range = params.lead_range_factor * params.safe_distance;
        let reach = window.1.max(lead_range);
        samples.clear();
        let mut lead_close = false;
        for b in others {
            let Some(at) = BoxInField::locate(&field, &b, reach) else {
                continue;
            };
            if !lead_close {
                lead_close = lead_gap(&field, &b, &at).is_some_and(|g| g <= lead_range);
            }
            samples.add_box_at(&field, &b, &at, window, params.vehicle_cost);
        }
        next_speed(samples, v, self.v_des, lead_close, params, DT)
    }

    /// Moves `speed * DT` along the path and returns the new pose (on the path).
    pub(crate) fn advance(&mut self, speed: f64) -> Pose2 {
        self.s += speed * DT;
        self.path.pose_at(self.s, &mut self.cursor)
    }
}

/// One controlled agent's fixed setup and running state.
#[derive(Debug, Clone)]
struct Agent {
    track: TrackId,
    driver: PathDriver,
    last: Option<Decision>,
}

/// DRF traffic agents for one scenario.
#[derive(Debug, Clone)]
pub struct DrfTraffic {
    tracks: Vec<TrackId>,
    agents: Vec<Agent>,
    /// Reused quadrature buffer.
    samples: RiskSamples,
    /// The batch's shared decisions and each agent's behaviour id, when sharing.
    shared: Option<(SharedDecisions, Vec<u32>)>,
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
            p.validate().map_err(|source| DrfTrafficError::Params {
                track,
                cause: source,
            })?;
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
                driver: PathDriver {
                    v_des: p.desired_speed.resolve(logged_max),
                    params: p.clone(),
                    path,
                    s: 0.0,
                    cursor: PathCursor::default(),
                },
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
            shared: None,
        })
    }

    /// [`DrfTraffic::new`] whose agents share their decisions through `shared` with the other
    /// traffic models built on it: agent `i` has behaviour id `behaviours[i]`, and every model
    /// sharing `shared` must control the same tracks of the same scenario, giving equal ids
    /// equal parameters (checked: a behaviour id registered with other parameters is refused).
    pub fn sharing_decisions(
        scenario: &Scenario,
        tracks: &[TrackId],
        params: &[DrfParams],
        behaviours: &[u32],
        shared: &SharedDecisions,
    ) -> Result<DrfTraffic, DrfTrafficError> {
        if behaviours.len() != tracks.len() {
            return Err(DrfTrafficError::CountMismatch {
                tracks: tracks.len(),
                params: behaviours.len(),
            });
        }
        let mut traffic = Self::new(scenario, tracks, params)?;
        {
            let mut table = shared.table();
            for (i, (&b, p)) in behaviours.iter().zip(params).enumerate() {
                let known = table.behaviours.entry((i, b)).or_insert_with(|| p.clone());
                if known != p {
                    return Err(DrfTrafficError::SharedBehaviour {
                        track: tracks[i],
                        behaviour: b,
                    });
                }
            }
        }
        traffic.shared = Some((shared.clone(), behaviours.to_vec()));
        Ok(traffic)
    }

    /// The parameters of controlled track `i`.
    pub fn params(&self, i: usize) -> Option<&DrfParams> {
        self.agents.get(i).map(|a| &a.driver.params)
    }

    /// The desired speed v_des of controlled track `i` (m/s).
    pub fn desired_speed(&self, i: usize) -> Option<f64> {
        self.agents.get(i).map(|a| a.driver.v_des)
    }

    /// The logged path of controlled track `i`.
    pub fn path(&self, i: usize) -> Option<&LoggedPath> {
        self.agents.get(i).map(|a| &a.driver.path)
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
        match self.shared.take() {
            None => self.advance(view.step, &view.ego_pose(), view.agents, current, next),
            Some(shared) => {
                self.advance_shared(view, current, next, &shared);
                self.shared = Some(shared);
            }
        }
    }
}

impl DrfTraffic {
    /// [`DrfTraffic::advance`] through the shared decisions: each agent's step is copied when
    /// another model already made it in this world with this behaviour, and recorded otherwise.
    fn advance_shared(
        &mut self,
        view: &StepView<'_>,
        current: &[AgentState],
        next: &mut [AgentState],
        (shared, behaviours): &(SharedDecisions, Vec<u32>),
    ) {
        let WorldId {
            unroll,
            step,
            instance,
        } = view.world;
        let mut table = shared.table();
        if table.at != Some((unroll, step)) {
            table.at = Some((unroll, step));
            table.steps.clear();
        }
        let ego = ego_box(&view.ego_pose());
        for (i, agent) in self.agents.iter_mut().enumerate() {
            let (Some(cur), Some(out)) = (current.get(i), next.get_mut(i)) else {
                continue;
            };
            let key = (instance, i, behaviours[i]);
            if let Some(done) = table.steps.get(&key) {
                agent.driver.s = done.s;
                agent.driver.cursor = done.cursor;
                agent.last = Some(done.decision);
                *out = done.state;
                continue;
            }
            let (decision, state) =
                step_agent(agent, step, &ego, view.agents, cur, &mut self.samples);
            *out = state;
            table.steps.insert(
                key,
                SharedStep {
                    state,
                    s: agent.driver.s,
                    cursor: agent.driver.cursor,
                    decision,
                },
            );
        }
    }

    /// One step of every controlled agent: what [`TrafficModel::step`] does with its view.
    /// `agents` are all agents of the step (controlled ones at their current states), `current`
    /// and `next` are indexed like [`TrafficModel::controlled`]. Step 0 restarts every agent at
    /// the beginning of its path.
    pub fn advance(
        &mut self,
        step: usize,
        ego_pose: &Pose2,
        agents: &[AgentState],
        current: &[AgentState],
        next: &mut [AgentState],
    ) {
        let ego = ego_box(ego_pose);
        for (i, agent) in self.agents.iter_mut().enumerate() {
            let (Some(cur), Some(out)) = (current.get(i), next.get_mut(i)) else {
                continue;
            };
            *out = step_agent(agent, step, &ego, agents, cur, &mut self.samples).1;
        }
    }
}

/// One agent's step among `agents` (all of the step's agents, itself included) and the ego's
/// box: its decision and its next state. Step 0 restarts it at the beginning of its path.
fn step_agent(
    agent: &mut Agent,
    step: usize,
    ego: &OrientedBox,
    agents: &[AgentState],
    cur: &AgentState,
    samples: &mut RiskSamples,
) -> (Decision, AgentState) {
    if step == 0 {
        agent.driver.s = 0.0;
        agent.driver.cursor = PathCursor::default();
    }
    let others = std::iter::once(*ego).chain(
        agents
            .iter()
            .filter(|a| a.track_id != agent.track && a.class.is_vehicle())
            .map(AgentState::bbox),
    );
    let decision = agent.driver.decide(&cur.pose(), cur.speed, others, samples);
    let p = agent.driver.advance(decision.speed);
    agent.last = Some(decision);
    let state = AgentState {
        position: p.position(),
        yaw: p.yaw,
        speed: decision.speed,
        ..*cur
    };
    (decision, state)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Vec2;
    use crate::rollout::{Instance, ScriptedEgo, unroll};
    use crate::scene::{AgentClass, LoggedFrame};

    fn state(id: u64, x: f64, y: f64, speed: f64, class: AgentClass) -> AgentState {
        AgentState {
            track_id: TrackId(id),
            position: Vec2::new(x, y),
            yaw: 0.0,
            speed,
            length: 4.5,
            width: 1.8,
            class,
            p_car: 1.0,
        }
    }

    /// Frames `0..n` with the ego at `ego(t)` and agents `agents(t)`; step 0 is frame `origin`.
    fn scenario(
        n: usize,
        origin: usize,
        steps: usize,
        ego: impl Fn(usize) -> Pose2,
        agents: impl Fn(usize) -> Vec<AgentState>,
    ) -> Scenario {
        let frames = (0..n)
            .map(|t| LoggedFrame {
                frame_index: t,
                timestamp_ns: t as i64 * 100_000_000,
                ego: ego(t),
                ego_speed: 0.0,
                agents: agents(t),
            })
            .collect();
        Scenario::from_frames(0, frames, origin, steps).expect("scenario")
    }

    #[test]
    fn constructor_rejects_bad_input() {
        let sc = scenario(
            6,
            0,
            5,
            |_| Pose2::default(),
            |t| {
                let mut v = vec![state(1, 10.0, 0.0, 1.0, AgentClass::Car)];
                if t > 2 {
                    v.push(state(2, 20.0, 0.0, 1.0, AgentClass::Car));
                }
                v
            },
        );
        let p = DrfParams::default();
        assert_eq!(
            DrfTraffic::new(&sc, &[TrackId(2)], std::slice::from_ref(&p)).expect_err("late"),
            DrfTrafficError::MissingTrack {
                scene: 0,
                frame: 0,
                track: TrackId(2)
            }
        );
        assert!(matches!(
            DrfTraffic::new(&sc, &[TrackId(1)], &[]),
            Err(DrfTrafficError::CountMismatch {
                tracks: 1,
                params: 0
            })
        ));
        assert!(matches!(
            DrfTraffic::new(&sc, &[TrackId(1), TrackId(1)], &[p.clone(), p.clone()]),
            Err(DrfTrafficError::DuplicateTrack { .. })
        ));
        let bad = DrfParams {
            t_la: f64::INFINITY,
            ..p
        };
        let err = DrfTraffic::new(&sc, &[TrackId(1)], &[bad]).expect_err("invalid");
        assert!(err.to_string().contains("t_la"), "{err}");
    }

    #[test]
    fn path_uses_future_frames_and_desired_speed_the_logged_max() {
        // The agent drives 1 m per frame east for 10 frames, then turns north; the window is 4
        // steps from frame 2 with the rest kept as future. History frames are not on the path.
        let pos = |t: usize| {
            if t <= 10 {
                (t as f64, 0.0)
            } else {
                (10.0, (t - 10) as f64)
            }
        };
        let sc = scenario(
            16,
            2,
            4,
            |_| Pose2::new(0.0, -500.0, 0.0),
            |t| {
                let (x, y) = pos(t);
                let speed = if t == 0 { 11.9 } else { 10.0 };
                vec![state(7, x, y, speed, AgentClass::Car)]
            },
        );
        let traffic =
            DrfTraffic::new(&sc, &[TrackId(7)], &[DrfParams::default()]).expect("traffic");
        let path = traffic.path(0).expect("path");
        // From (2, 0) to (10, 0) to (10, 5): 13 m.
        assert!((path.length() - 13.0).abs() < 1e-12, "{}", path.length());
        let end = path.pose_at(15.0, &mut PathCursor::default());
        assert!((end.x - 10.0).abs() < 1e-12 && (end.y - 7.0).abs() < 1e-12);
        // Logged maximum 11.9 m/s (in a history frame): nearest choice 11.1.
        assert_eq!(traffic.desired_speed(0), Some(11.1));
    }

    #[test]
    fn follows_a_curved_path_and_brakes_for_the_ego() {
        // A quarter circle of radius 30 m, logged at 8 m/s, then straight north.
        let r = 30.0;
        let logged = |t: usize| {
            let a = (t as f64 * 0.8 / r).min(std::f64::consts::FRAC_PI_2);
            let extra = (t as f64 * 0.8 - r * a).max(0.0);
            Vec2::new(r * a.sin(), r - r * a.cos() + extra)
        };
        let agents = |t: usize| {
            let p = logged(t);
            vec![AgentState {
                position: p,
                yaw: if t == 0 { 0.0 } else { 0.5 },
                ..state(3, p.x, p.y, 8.0, AgentClass::Car)
            }]
        };
        let far = scenario(80, 0, 60, |_| Pose2::new(-300.0, 0.0, 0.0), agents);
        let traffic =
            DrfTraffic::new(&far, &[TrackId(3)], &[DrfParams::default()]).expect("traffic");
        let mut inst = [Instance::new(&far, traffic)];
        let out = unroll(&mut inst, &ScriptedEgo::Stop).expect("unroll");
        for t in 0..=60 {
            let a = out[0].controlled_at(t)[0];
            let off = (a.position - Vec2::new(0.0, r)).norm() - r;
            // On the arc part: on the polyline of the logged points (chords of 0.8 m sag by
            // under 3 mm).
            if a.position.y < r - 0.5 {
                assert!(off.abs() < 0.01, "step {t}: {off} m off the arc");
            }
        }
        let free = out[0].controlled_at(60)[0].speed;
        // Free road: it speeds up from 8 toward 8.7 m/s.
        assert!(free > 8.0 && free < 8.7, "{free}");
        // Now the ego stands on the path 25 m ahead along the straight part: the agent slows.
        let straight = |t: usize| {
            vec![state(4, t as f64 * 0.8, 0.0, 8.0, AgentClass::Car), {
                let mut ped = state(5, 12.0, 0.0, 0.0, AgentClass::Pedestrian);
                ped.length = 0.5;
                ped
            }]
        };
        let blocked = scenario(40, 0, 30, |_| Pose2::new(25.0, 0.0, 0.0), straight);
        let clear = scenario(40, 0, 30, |_| Pose2::new(25.0, 50.0, 0.0), straight);
        let speeds = |sc: &Scenario| {
            let traffic =
                DrfTraffic::new(sc, &[TrackId(4)], &[DrfParams::default()]).expect("traffic");
            let mut inst = [Instance::new(sc, traffic)];
            let out = unroll(&mut inst, &ScriptedEgo::Stop).expect("unroll");
            out[0].controlled_at(30)[0].speed
        };
        let (b, c) = (speeds(&blocked), speeds(&clear));
        // The pedestrian on the path is not a vehicle and changes nothing; the ego does.
        assert!(c > 8.0, "clear road: {c}");
        assert!(b < 6.0, "ego ahead: {b}");
    }
}
