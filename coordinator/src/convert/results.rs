//! `Metrics`, `CostTerms` and `CombinationResult` <-> their `drfsearch.v1` messages.
//!
//! Per-frame collisions are dense on the domain side (one `Option` per frame) and sparse on the
//! wire (only frames with a hit), which keeps result messages small.

use drfsearch_proto::v1 as pb;
use drfsearch_sim::TrackId;
use drfsearch_sim::geometry::CollisionKind;
use drfsearch_sim::metrics::{CollisionEvent, Failure, Metrics, Validator};
use drfsearch_sim::search::{CombinationResult, CostTerms};

use super::Violations;

fn kind_to_pb(k: CollisionKind) -> pb::CollisionKind {
    match k {
        CollisionKind::Front => pb::CollisionKind::Front,
        CollisionKind::Rear => pb::CollisionKind::Rear,
        CollisionKind::Side => pb::CollisionKind::Side,
    }
}

fn kind_from_pb(k: i32) -> Option<CollisionKind> {
    match pb::CollisionKind::try_from(k).ok()? {
        pb::CollisionKind::Front => Some(CollisionKind::Front),
        pb::CollisionKind::Rear => Some(CollisionKind::Rear),
        pb::CollisionKind::Side => Some(CollisionKind::Side),
        pb::CollisionKind::Unspecified => None,
    }
}

pub fn validator_to_pb(v: Validator) -> pb::Validator {
    match v {
        Validator::Displacement => pb::Validator::Displacement,
        Validator::DistanceToReference => pb::Validator::DistanceToReference,
        Validator::CollisionFront => pb::Validator::CollisionFront,
        Validator::CollisionRear => pb::Validator::CollisionRear,
        Validator::CollisionSide => pb::Validator::CollisionSide,
        Validator::PassiveEgo => pb::Validator::PassiveEgo,
        Validator::AggressiveEgo => pb::Validator::AggressiveEgo,
    }
}

fn validator_from_pb(v: i32) -> Option<Validator> {
    Some(match pb::Validator::try_from(v).ok()? {
        pb::Validator::Displacement => Validator::Displacement,
        pb::Validator::DistanceToReference => Validator::DistanceToReference,
        pb::Validator::CollisionFront => Validator::CollisionFront,
        pb::Validator::CollisionRear => Validator::CollisionRear,
        pb::Validator::CollisionSide => Validator::CollisionSide,
        pb::Validator::PassiveEgo => Validator::PassiveEgo,
        pb::Validator::AggressiveEgo => Validator::AggressiveEgo,
        pb::Validator::Unspecified => return None,
    })
}

fn failure_to_pb(f: &Failure) -> pb::Failure {
    pb::Failure {
        validator: validator_to_pb(f.validator) as i32,
        frame: f.frame as u32,
    }
}

/// Encodes metrics; `omit_series` leaves out the per-frame series (collisions and verdicts stay).
pub fn metrics_to_pb(m: &Metrics, omit_series: bool) -> pb::Metrics {
    let series = |s: &Vec<f64>| if omit_series { Vec::new() } else { s.clone() };
    pb::Metrics {
        steps: m.steps as u32,
        collisions: m
            .collisions
            .iter()
            .flatten()
            .map(|c| pb::CollisionEvent {
                kind: kind_to_pb(c.kind) as i32,
                frame: c.frame as u32,
                track_id: c.track_id.0,
            })
            .collect(),
        displacement_error: series(&m.displacement_error),
        distance_to_reference: series(&m.distance_to_reference),
        speed_difference: series(&m.speed_difference),
        failures: m.failures.iter().map(failure_to_pb).collect(),
        intervention: m.intervention.as_ref().map(failure_to_pb),
        driven_distance: m.driven_distance,
        driven_distance_before_intervention: m.driven_distance_before_intervention,
        ego_risk: series(&m.ego_risk),
        aggressive_driving: m.aggressive_driving,
    }
}

fn failure_from_pb(f: &pb::Failure, path: &str, v: &mut Violations) -> Option<Failure> {
    match validator_from_pb(f.validator) {
        Some(validator) => Some(Failure {
            validator,
            frame: f.frame as usize,
        }),
        None => {
            v.push(
                format!("{path}.validator"),
                format!("unknown validator {}", f.validator),
            );
            None
        }
    }
}

/// Decodes metrics reported by a worker.
pub fn metrics_from_pb(m: &pb::Metrics, path: &str, v: &mut Violations) -> Option<Metrics> {
    let before = v.0.len();
    let n = m.steps as usize + 1;
    let mut collisions = vec![None; n];
    for (i, c) in m.collisions.iter().enumerate() {
        let cp = format!("{path}.collisions[{i}]");
        let Some(kind) = kind_from_pb(c.kind) else {
            v.push(
                format!("{cp}.kind"),
                format!("unknown collision kind {}", c.kind),
            );
            continue;
        };
        match collisions.get_mut(c.frame as usize) {
            Some(slot) => {
                *slot = Some(CollisionEvent {
                    kind,
                    frame: c.frame as usize,
                    track_id: TrackId(c.track_id),
                })
            }
            None => v.push(
                format!("{cp}.frame"),
                format!("{} is past the last frame {}", c.frame, m.steps),
            ),
        }
    }
    for (name, s) in [
        ("displacement_error", &m.displacement_error),
        ("distance_to_reference", &m.distance_to_reference),
        ("speed_difference", &m.speed_difference),
        ("ego_risk", &m.ego_risk),
    ] {
        if s.len() > n {
            v.push(
                format!("{path}.{name}"),
                format!("{} values for {n} frames", s.len()),
            );
        }
        if let Some(i) = s.iter().position(|x| !x.is_finite()) {
            v.push(format!("{path}.{name}[{i}]"), "must be finite");
        }
    }
    v.finite(|| format!("{path}.driven_distance"), m.driven_distance);
    v.finite(
        || format!("{path}.driven_distance_before_intervention"),
        m.driven_distance_before_intervention,
    );
    let failures: Vec<Failure> = m
        .failures
        .iter()
        .enumerate()
        .filter_map(|(i, f)| failure_from_pb(f, &format!("{path}.failures[{i}]"), v))
        .collect();
    let intervention = m
        .intervention
        .as_ref()
        .and_then(|f| failure_from_pb(f, &format!("{path}.intervention"), v));
    if v.0.len() > before {
        return None;
    }
    Some(Metrics {
        steps: m.steps as usize,
        collisions,
        displacement_error: m.displacement_error.clone(),
        distance_to_reference: m.distance_to_reference.clone(),
        speed_difference: m.speed_difference.clone(),
        failures,
        intervention,
        driven_distance: m.driven_distance,
        driven_distance_before_intervention: m.driven_distance_before_intervention,
        ego_risk: m.ego_risk.clone(),
        aggressive_driving: m.aggressive_driving,
    })
}

pub fn terms_to_pb(t: &CostTerms) -> pb::CostTerms {
    pb::CostTerms {
        distance: t.distance,
        accidents: t.accidents,
    }
}

pub fn result_to_pb(r: &CombinationResult, omit_series: bool) -> pb::CombinationResult {
    pb::CombinationResult {
        index: r.index,
        terms: Some(terms_to_pb(&r.terms)),
        cost: r.cost,
        metrics: Some(metrics_to_pb(&r.metrics, omit_series)),
    }
}

/// Decodes one reported combination result.
pub fn result_from_pb(
    r: &pb::CombinationResult,
    path: &str,
    v: &mut Violations,
) -> Option<CombinationResult> {
    let before = v.0.len();
    let terms = match &r.terms {
        Some(t) => {
            v.finite(|| format!("{path}.terms.distance"), t.distance);
            CostTerms {
                distance: t.distance,
                accidents: t.accidents,
            }
        }
        None => {
            v.push(format!("{path}.terms"), "required");
            return None;
        }
    };
    v.finite(|| format!("{path}.cost"), r.cost);
    let metrics = match &r.metrics {
        Some(m) => metrics_from_pb(m, &format!("{path}.metrics"), v),
        None => {
            v.push(format!("{path}.metrics"), "required");
            None
        }
    };
    if v.0.len() > before {
        return None;
    }
    Some(CombinationResult {
        index: r.index,
        terms,
        cost: r.cost,
        metrics: metrics?,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A plausible 40-step result: a rear collision at frame 12 and an intervention there.
    pub fn sample_result(index: u64, steps: usize) -> CombinationResult {
        let n = steps + 1;
        let mut collisions = vec![None; n];
        collisions[12.min(steps)] = Some(CollisionEvent {
            kind: CollisionKind::Rear,
            frame: 12.min(steps),
            track_id: TrackId(101),
        });
        let f = Failure {
            validator: Validator::CollisionRear,
            frame: 12.min(steps),
        };
        CombinationResult {
            index,
            terms: CostTerms {
                distance: 1000.0 + index as f64 * 0.5,
                accidents: (index % 2) as u32,
            },
            cost: 1000.0 + index as f64 * 0.5 - (index % 2) as f64,
            metrics: Metrics {
                steps,
                collisions,
                displacement_error: (0..n).map(|i| i as f64 * 0.1).collect(),
                distance_to_reference: (0..(n * 4 / 5)).map(|i| i as f64 * 0.01).collect(),
                speed_difference: (0..n).map(|i| -(i as f64) * 0.05).collect(),
                failures: vec![f],
                intervention: Some(f),
                driven_distance: 38.5,
                driven_distance_before_intervention: 11.0,
                ego_risk: (0..n).map(|i| 1000.0 * i as f64).collect(),
                aggressive_driving: index.is_multiple_of(3),
            },
        }
    }

    #[test]
    fn results_round_trip() {
        let r = sample_result(5, 40);
        let wire = result_to_pb(&r, false);
        let mut v = Violations::default();
        let back = result_from_pb(&wire, "r", &mut v).expect("decodes");
        assert!(v.is_empty());
        assert_eq!(back, r);
        let slim = result_to_pb(&r, true);
        assert!(
            slim.metrics
                .as_ref()
                .is_some_and(|m| m.displacement_error.is_empty())
        );
    }

    #[test]
    fn bad_results_are_reported() {
        let mut wire = result_to_pb(&sample_result(1, 10), false);
        wire.cost = f64::INFINITY;
        if let Some(m) = wire.metrics.as_mut() {
            m.collisions[0].frame = 50;
            m.ego_risk[3] = f64::NAN;
        }
        let mut v = Violations::default();
        assert!(result_from_pb(&wire, "results[0]", &mut v).is_none());
        let fields: Vec<_> = v.0.iter().map(|f| f.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "results[0].cost",
                "results[0].metrics.collisions[0].frame",
                "results[0].metrics.ego_risk[3]"
            ]
        );
    }
}
