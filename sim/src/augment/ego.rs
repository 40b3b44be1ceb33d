//! The DRF-controlled ego: an [`EgoPolicy`] that keeps the ego exactly on its logged path and
//! chooses only its speed, from its own DRF controller plus a desired behaviour.
//!
//! The policy is stateless, so it plans any batch in any order: the ego's arc length along its
//! path and its speed are read back from the simulated poses of the view (each pose lies on the
//! path, so locating it there inverts the previous step). Positions and yaw come from the path
//! by arc length ([`LoggedPath::pose_at`]), never off it; past the end of the log the path runs
//! straight on along its last heading, as for DRF traffic agents.

use crate::DT;
use crate::EGO_EXTENT;
use crate::drf::agent::PathDriver;
use crate::drf::path::MIN_SPACING;
use crate::drf::{ControlCase, Decision, LoggedPath, ParamsError, PathCursor, RiskSamples};
use crate::geometry::{Pose2, wrap_angle};
use crate::rollout::{EgoAction, EgoPolicy, PolicyError, StepView};
use crate::scene::AgentState;

use super::behaviour::{EgoBehaviour, FollowedRule, NamedBehaviour};
use super::demo::representable_yaw;

/// Arc length (m) searched ahead of the last located pose: far more than a step can travel.
const LOCATE_REACH: f64 = 50.0;

/// What the DRF ego decided for one instance at one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoStep {
    /// The ego's speed at this step (m/s), from its last move along the path.
    pub speed: f64,
    /// The speed it chose for the next step (m/s).
    pub next_speed: f64,
    /// The next pose, on the logged path.
    pub pose: Pose2,
    /// Whether the behaviour's follower rule applied.
    pub followed: bool,
    /// The ego DRF's own decision (before the rule).
    pub drf: Decision,
}

/// The DRF-controlled ego with a desired behaviour.
#[derive(Debug, Clone)]
pub struct DrfEgo {
    name: String,
    behaviour: EgoBehaviour,
}

impl DrfEgo {
    /// A DRF ego showing `behaviour`, after validating its parameters.
    pub fn new(behaviour: NamedBehaviour) -> Result<Self, ParamsError> {
        behaviour.behaviour.validate()?;
        Ok(Self {
            name: behaviour.name,
            behaviour: behaviour.behaviour,
        })
    }

    pub fn behaviour(&self) -> &EgoBehaviour {
        &self.behaviour
    }

    /// The ego's logged path from step 0 to the last kept frame.
    pub fn path(view: &StepView<'_>) -> LoggedPath {
        let sc = view.scenario;
        let start = sc.frame(0).ego;
        LoggedPath::new(
            sc.all_frames()[sc.history_len()..]
                .iter()
                .map(|f| f.ego.position()),
            start.yaw,
            MIN_SPACING,
        )
    }

    /// One step of the ego of `view`.
    pub fn step(&self, view: &StepView<'_>, samples: &mut RiskSamples) -> EgoStep {
        let sc = view.scenario;
        let path = Self::path(view);
        // Where the ego is along its path now and one step ago.
        let mut cursor = PathCursor::default();
        let (mut s, mut s_prev) = (0.0, 0.0);
        for p in &view.ego[1..=view.step] {
            s_prev = s;
            s = path.locate(p.position(), LOCATE_REACH, &mut cursor);
        }
        let speed = if view.step == 0 {
            sc.frame(0).ego_speed
        } else {
            (s - s_prev) / DT
        };
        let logged_max = sc
            .all_frames()
            .iter()
            .map(|f| f.ego_speed)
            .fold(0.0f64, f64::max);
        let params = &self.behaviour.drf;
        let mut driver = PathDriver {
            v_des: params.desired_speed.resolve(logged_max),
            params: params.clone(),
            path,
            s,
            cursor,
        };
        let pose = view.ego_pose();
        let others = view
            .agents
            .iter()
            .filter(|a| a.class.is_vehicle())
            .map(AgentState::bbox);
        let drf = driver.decide(&pose, speed, others, samples);
        let rule = self
            .behaviour
            .when_followed
            .as_ref()
            .filter(|r| is_followed(r, &pose, view.agents));
        let next_speed = match rule {
            None => drf.speed,
            Some(r) => {
                let v = speed.max(0.0);
                let dv_max = r.max_accel * DT;
                let wanted = v + (r.gain * (r.target_speed - v)).clamp(-dv_max, dv_max);
                // The safe distance to the vehicle ahead always wins: when the DRF brakes
                // for it, the rule may not drive faster than the DRF.
                let risky = !matches!(drf.case, ControlCase::Keep | ControlCase::SlowToDesired);
                if risky { wanted.min(drf.speed) } else { wanted }
            }
        }
        .max(0.0);
        let mut next = driver.advance(next_speed);
        // Stored exactly by the dataset's rotation matrix (see `representable_yaw`).
        next.yaw = representable_yaw(next.yaw);
        EgoStep {
            speed,
            next_speed,
            pose: next,
            followed: rule.is_some(),
            drf,
        }
    }
}

/// Whether a vehicle among `agents` follows the ego at `ego` closely enough for `rule`.
pub fn is_followed(rule: &FollowedRule, ego: &Pose2, agents: &[AgentState]) -> bool {
    agents.iter().any(|a| {
        if !a.class.is_vehicle() {
            return false;
        }
        let local = ego.to_local(a.position);
        if local.x >= 0.0 || local.y.abs() > rule.corridor_half_width {
            return false;
        }
        if wrap_angle(a.yaw - ego.yaw).abs() > rule.max_heading_difference {
            return false;
        }
        let gap = -local.x - 0.5 * EGO_EXTENT.0 - 0.5 * a.length;
        gap < rule.gap
    })
}

impl EgoPolicy for DrfEgo {
    fn name(&self) -> String {
        format!("drf-ego:{}", self.name)
    }

    fn plan(&self, batch: &[StepView<'_>], actions: &mut [EgoAction]) -> Result<(), PolicyError> {
        let mut samples = RiskSamples::new();
        for (view, action) in batch.iter().zip(actions.iter_mut()) {
            *action = EgoAction::Absolute(self.step(view, &mut samples).pose);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TrackId;
    use crate::augment::behaviour::BehaviourSet;
    use crate::drf::DrfParams;
    use crate::geometry::Vec2;
    use crate::rollout::{Instance, unroll};
    use crate::scenario::Scenario;
    use crate::scene::{AgentClass, LoggedFrame};

    fn car(id: u64, x: f64, y: f64, yaw: f64) -> AgentState {
        AgentState {
            track_id: TrackId(id),
            position: Vec2::new(x, y),
            yaw,
            speed: 0.0,
            length: 4.5,
            width: 1.8,
            class: AgentClass::Car,
            p_car: 1.0,
        }
    }

    /// A window of `steps` steps with history 3: the ego logged at `ego(t)` m/s-scale poses on a
    /// gentle curve, agents `agents(t)` (frame index t, step 0 = frame 3).
    fn scenario(
        steps: usize,
        ego: impl Fn(usize) -> Pose2,
        ego_speed: f64,
        agents: impl Fn(usize) -> Vec<AgentState>,
    ) -> Scenario {
        let frames = (0..steps + 14)
            .map(|t| LoggedFrame {
                frame_index: t,
                timestamp_ns: t as i64 * 100_000_000,
                ego: ego(t),
                ego_speed,
                agents: agents(t),
            })
            .collect();
        Scenario::from_frames(0, frames, 3, steps).expect("scenario")
    }

    fn ego_of(name: &str) -> DrfEgo {
        DrfEgo::new(BehaviourSet::builtin().get(name).expect("builtin")).expect("valid")
    }

    /// Ego speeds per step, from consecutive poses' arc lengths.
    fn speeds(sc: &Scenario, ego: &DrfEgo) -> (Vec<f64>, Vec<Pose2>) {
        let out = unroll(&mut [Instance::log_replay(sc)], ego).expect("unroll");
        let path = LoggedPath::new(
            sc.all_frames()[sc.history_len()..]
                .iter()
                .map(|f| f.ego.position()),
            sc.frame(0).ego.yaw,
            MIN_SPACING,
        );
        let mut c = PathCursor::default();
        let s: Vec<f64> = out[0]
            .ego
            .iter()
            .map(|p| path.locate(p.position(), LOCATE_REACH, &mut c))
            .collect();
        (
            s.windows(2).map(|w| (w[1] - w[0]) / DT).collect(),
            out[0].ego.clone(),
        )
    }

    /// Distance from `p` to the polyline through `pts`.
    fn off_path(pts: &[Vec2], p: Vec2) -> f64 {
        pts.windows(2)
            .map(|w| {
                let d = w[1] - w[0];
                let t = ((p - w[0]).dot(&d) / d.norm_squared()).clamp(0.0, 1.0);
                (w[0] + d * t - p).norm()
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// A logged ego driving east at 8 m/s along a slight S-curve.
    fn curve(t: usize) -> Pose2 {
        let x = t as f64 * 0.8;
        let y = 3.0 * (x / 40.0).sin();
        Pose2::new(x, y, (3.0 / 40.0 * (x / 40.0).cos()).atan())
    }

    #[test]
    fn a_close_follower_makes_the_assertive_ego_speed_up_within_the_limit() {
        // A car 10 m behind (bumper to bumper) closing at 10 m/s; the ego logged at 8 m/s.
        let follower = |t: usize| {
            let x = -(10.0 + 0.5 * (4.87 + 4.5)) + (t as f64 - 3.0) * 1.0;
            vec![car(1, x, 0.0, 0.0)]
        };
        let straight = |t: usize| Pose2::new((t as f64 - 3.0) * 0.8, 0.0, 0.0);
        let sc = scenario(30, straight, 8.0, follower);
        let (v, poses) = speeds(&sc, &ego_of("assertive-when-followed"));
        let (base, _) = speeds(&sc, &ego_of("drf-only"));
        let mut prev = 8.0;
        for (t, &vt) in v.iter().enumerate() {
            assert!(vt <= 15.0 + 1e-9, "step {t}: {vt} above the 15 m/s target");
            assert!(
                vt - prev <= 2.0 * DT + 1e-9,
                "step {t}: {prev} -> {vt} exceeds 2 m/s^2"
            );
            prev = vt;
        }
        // It speeds up at the gain's rate while the follower is close: 0.025 * (15 - 8).
        assert!((v[0] - (8.0 + 0.025 * 7.0)).abs() < 1e-9, "{}", v[0]);
        assert!(v[5] > v[0] && v[5] > base[5], "{v:?} vs {base:?}");
        for p in &poses {
            assert_eq!(p.y, 0.0);
        }
        // The cautious behaviour pushes the other way.
        let (slow, _) = speeds(&sc, &ego_of("cautious-when-followed"));
        assert!(slow[5] < base[5] && slow[0] < 8.0, "{slow:?}");
        assert!(slow.windows(2).all(|w| w[0] - w[1] <= 1.0 * DT + 1e-9));
    }

    #[test]
    fn with_nobody_behind_it_follows_the_drf_speed_profile() {
        // Free road: the DRF keeps v += clamp(k_v (v_des - v), +-dv_max) toward v_des = 8.7
        // (the choice nearest the logged 8 m/s).
        let sc = scenario(40, curve, 8.0, |_| Vec::new());
        let (v, _) = speeds(&sc, &ego_of("assertive-when-followed"));
        let mut expect = 8.0f64;
        for (t, &vt) in v.iter().enumerate() {
            expect += (0.025 * (8.7 - expect)).clamp(-0.4, 0.4);
            assert!((vt - expect).abs() < 1e-9, "step {t}: {vt} vs {expect}");
        }
        // A car far ahead in the corridor but not behind: the rule stays off, both behaviours
        // give the same speeds.
        let ahead = |t: usize| vec![car(2, 200.0 + t as f64, 0.0, 0.0)];
        let sc = scenario(40, curve, 8.0, ahead);
        assert_eq!(
            speeds(&sc, &ego_of("assertive-when-followed")).0,
            speeds(&sc, &ego_of("drf-only")).0
        );
    }

    #[test]
    fn it_stops_behind_a_stopped_lead_at_the_safe_distance() {
        let straight = |t: usize| Pose2::new((t as f64 - 3.0) * 0.8, 0.0, 0.0);
        let lead_x = 60.0;
        let sc = scenario(200, straight, 8.0, |_| vec![car(3, lead_x, 0.0, 0.0)]);
        let (v, poses) = speeds(&sc, &ego_of("assertive-when-followed"));
        let last = poses.last().expect("poses");
        let gap = lead_x - last.x - 0.5 * (4.87 + 4.5);
        // The controller creeps toward the speed whose risk is the threshold, so it settles
        // rather than stopping dead.
        let end = v.last().copied().unwrap_or(1.0);
        assert!(end.abs() < 0.1, "still moving at {end} m/s, gap {gap} m");
        let sd = DrfParams::follow_up_default().safe_distance;
        assert!(gap > 0.3 * sd && gap < 1.5 * sd, "gap {gap} m, SD {sd} m");
        // It never came closer than that, never reversed.
        assert!(poses.iter().all(|p| p.x <= last.x + 1e-9));
        assert!(v.iter().all(|&s| s >= -1e-12));
    }

    #[test]
    fn it_never_leaves_the_logged_path() {
        // Curved path, a follower closing in and a slow lead: the speed varies, the path not.
        let agents = |t: usize| {
            let tf = t as f64;
            vec![
                car(
                    1,
                    -12.0 + tf * 1.1,
                    3.0 * ((-12.0 + tf * 1.1) / 40.0).sin(),
                    0.0,
                ),
                car(
                    2,
                    45.0 + tf * 0.3,
                    3.0 * ((45.0 + tf * 0.3) / 40.0).sin(),
                    0.0,
                ),
            ]
        };
        let sc = scenario(60, curve, 8.0, agents);
        let pts: Vec<Vec2> = sc.all_frames()[sc.history_len()..]
            .iter()
            .map(|f| f.ego.position())
            .collect();
        for name in ["assertive-when-followed", "cautious-when-followed"] {
            let (v, poses) = speeds(&sc, &ego_of(name));
            for (t, p) in poses.iter().enumerate() {
                let off = off_path(&pts, p.position());
                assert!(off < 1e-9, "{name} step {t}: {off} m off the path");
            }
            assert!(v.iter().any(|&s| (s - v[0]).abs() > 0.1), "{name}: {v:?}");
        }
        // Deterministic and batch-independent: the same instance alone or in a batch of three.
        let ego = ego_of("assertive-when-followed");
        let alone = unroll(&mut [Instance::log_replay(&sc)], &ego).expect("unroll");
        let other = scenario(60, curve, 5.0, |_| Vec::new());
        let mut three = [
            Instance::log_replay(&other),
            Instance::log_replay(&sc),
            Instance::log_replay(&other),
        ];
        let batch = unroll(&mut three, &ego).expect("unroll");
        assert_eq!(alone[0], batch[1]);
    }
}
