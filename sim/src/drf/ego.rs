//! The ego's perceived risk and the "aggressive driving" flag (DRF.md section 5, METRICS.md
//! "Subjective risk"): the ego's field with the follow-up's parameters over all other vehicles,
//! and a scenario counted as aggressive when that risk exceeds a threshold in more than a
//! fraction of its simulated frames.

use serde::{Deserialize, Serialize};

use crate::geometry::Pose2;
use crate::scene::AgentState;

use super::params::FieldParams;
use super::risk::perceived_risk;

/// The ego's perceived risk at `pose` (its centre), `speed` (m/s) and `steering` (rad) from the
/// vehicles among `others` ([`crate::scene::AgentClass::is_vehicle`]; others are ignored). Use
/// [`FieldParams::ego_default`] for the metric.
pub fn ego_risk<'a>(
    pose: Pose2,
    speed: f64,
    steering: f64,
    others: impl Iterator<Item = &'a AgentState>,
    params: &FieldParams,
) -> f64 {
    perceived_risk(
        pose,
        speed,
        steering,
        others.filter(|a| a.class.is_vehicle()).map(|a| a.bbox()),
        params,
    )
}

/// The steering angle (rad) that drives a car with `wheelbase` from `from` to `to` on a circular
/// arc (the chord's curvature 2 sin(alpha) / chord, delta = atan(L kappa)): a way to give
/// [`ego_risk`] a steering angle from consecutive simulated ego poses. Zero when the poses
/// coincide.
pub fn steering_between(from: &Pose2, to: &Pose2, wheelbase: f64) -> f64 {
    let local = from.to_local(to.position());
    let d2 = local.norm_squared();
    if d2 > 1e-12 {
        (wheelbase * 2.0 * local.y / d2).atan()
    } else {
        0.0
    }
}

/// When a scenario counts as aggressive driving.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AggressiveDrivingConfig {
    /// Risk above which a frame is risky (the paper's 1e5).
    pub threshold: f64,
    /// A scenario is aggressive when strictly more than this fraction of its frames is risky
    /// (the follow-up's 0.5).
    pub fraction: f64,
}

impl Default for AggressiveDrivingConfig {
    fn default() -> Self {
        Self {
            threshold: 1e5,
            fraction: 0.5,
        }
    }
}

impl AggressiveDrivingConfig {
    /// Whether the per-frame risks of a scenario's simulated frames make it aggressive driving:
    /// risk > threshold in more than `fraction` of the frames. An empty series is not.
    pub fn is_aggressive(&self, risks: impl IntoIterator<Item = f64>) -> bool {
        let (mut n, mut risky) = (0usize, 0usize);
        for r in risks {
            n += 1;
            if r > self.threshold {
                risky += 1;
            }
        }
        n > 0 && risky as f64 > self.fraction * n as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TrackId;
    use crate::geometry::Vec2;
    use crate::scene::AgentClass;

    fn car(x: f64, y: f64, class: AgentClass) -> AgentState {
        AgentState {
            track_id: TrackId(1),
            position: Vec2::new(x, y),
            yaw: 0.0,
            speed: 0.0,
            length: 4.5,
            width: 1.6,
            class,
            p_car: 1.0,
        }
    }

    #[test]
    fn ego_risk_counts_vehicles_only() {
        let params = FieldParams::ego_default();
        let others = [car(10.0, 0.0, AgentClass::Car)];
        let r = ego_risk(Pose2::default(), 10.0, 0.0, others.iter(), &params);
        // DRF.md: 5.84e4 for this car at 10 m/s.
        assert!((r / 5.84e4 - 1.0).abs() < 0.02, "{r}");
        let ped = [car(10.0, 0.0, AgentClass::Pedestrian)];
        assert_eq!(
            ego_risk(Pose2::default(), 10.0, 0.0, ped.iter(), &params),
            0.0
        );
        let two = [
            car(10.0, 0.0, AgentClass::Car),
            car(10.0, 0.0, AgentClass::Truck),
        ];
        let r2 = ego_risk(Pose2::default(), 10.0, 0.0, two.iter(), &params);
        assert!((r2 - 2.0 * r).abs() < 1e-9 * r);
    }

    #[test]
    fn steering_between_poses_recovers_the_arc() {
        // A car on a circle of radius R = L / tan(delta) moves 1.2 m along it.
        let (l, delta) = (1.6f64, 0.1f64);
        let r = l / delta.tan();
        let a = 1.2 / r;
        let to = Pose2::new(r * a.sin(), r - r * a.cos(), a);
        assert!((steering_between(&Pose2::default(), &to, l) - delta).abs() < 1e-9);
        assert_eq!(steering_between(&to, &to, l), 0.0);
    }

    #[test]
    fn aggressive_needs_more_than_the_fraction() {
        let cfg = AggressiveDrivingConfig::default();
        assert!(!cfg.is_aggressive([2e5, 2e5, 1.0, 1.0]));
        assert!(cfg.is_aggressive([2e5, 2e5, 2e5, 1.0]));
        // Exactly at the threshold is not above it.
        assert!(!cfg.is_aggressive([1e5, 1e5, 1e5]));
        assert!(!cfg.is_aggressive(std::iter::empty()));
        let strict = AggressiveDrivingConfig {
            threshold: 10.0,
            fraction: 0.0,
        };
        assert!(strict.is_aggressive([0.0, 0.0, 11.0]));
    }
}
