//! `Metrics`, `CostTerms` and `CombinationResult` <-> their `drfsearch.v1` messages.
//!
//! Per-frame collisions are dense on the domain side (one `Option` per frame) and sparse on the
//! wire (only frames with a hit), which keeps result messages small. A result is encoded with
//! its per-frame series (`From`, what CompleteShard carries) or without them
//! ([`result_to_pb`] with [`Series::Omit`], what `GetSceneResults { omit_series }` returns).

use drfsearch_sim::TrackId;
use drfsearch_sim::geometry::CollisionKind;
use drfsearch_sim::metrics::{
    CategoryCounts, CollisionCategory, CollisionEvent, Contact, Failure, Metrics, Validator,
};
use drfsearch_sim::search::{CombinationResult, CostTerms};

use super::Violations;
use crate::v1 as pb;

/// Whether an encoded result keeps its per-frame series (collisions and verdicts always stay).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Series {
    Keep,
    Omit,
}

impl Series {
    /// `Omit` when `omit` is set (the wire's `omit_series` flag).
    pub fn omit_if(omit: bool) -> Self {
        if omit { Series::Omit } else { Series::Keep }
    }
}

impl From<CollisionKind> for pb::CollisionKind {
    fn from(k: CollisionKind) -> Self {
        match k {
            CollisionKind::Front => pb::CollisionKind::Front,
            CollisionKind::Rear => pb::CollisionKind::Rear,
            CollisionKind::Side => pb::CollisionKind::Side,
        }
    }
}

pub(crate) fn kind_from_pb(k: i32) -> Option<CollisionKind> {
    match pb::CollisionKind::try_from(k).ok()? {
        pb::CollisionKind::Front => Some(CollisionKind::Front),
        pb::CollisionKind::Rear => Some(CollisionKind::Rear),
        pb::CollisionKind::Side => Some(CollisionKind::Side),
        pb::CollisionKind::Unspecified => None,
    }
}

impl From<CollisionCategory> for pb::CollisionCategory {
    fn from(c: CollisionCategory) -> Self {
        match c {
            CollisionCategory::StoppedEgo => pb::CollisionCategory::StoppedEgo,
            CollisionCategory::StoppedTrack => pb::CollisionCategory::StoppedTrack,
            CollisionCategory::ActiveFront => pb::CollisionCategory::ActiveFront,
            CollisionCategory::ActiveRear => pb::CollisionCategory::ActiveRear,
            CollisionCategory::ActiveLateral => pb::CollisionCategory::ActiveLateral,
        }
    }
}

pub(crate) fn category_from_pb(c: i32) -> Option<CollisionCategory> {
    Some(match pb::CollisionCategory::try_from(c).ok()? {
        pb::CollisionCategory::StoppedEgo => CollisionCategory::StoppedEgo,
        pb::CollisionCategory::StoppedTrack => CollisionCategory::StoppedTrack,
        pb::CollisionCategory::ActiveFront => CollisionCategory::ActiveFront,
        pb::CollisionCategory::ActiveRear => CollisionCategory::ActiveRear,
        pb::CollisionCategory::ActiveLateral => CollisionCategory::ActiveLateral,
        pb::CollisionCategory::Unspecified => return None,
    })
}

impl From<&Contact> for pb::Contact {
    fn from(c: &Contact) -> Self {
        pb::Contact {
            track_id: c.track_id.0,
            frame: c.frame as u32,
            category: pb::CollisionCategory::from(c.category) as i32,
            ego_speed: c.ego_speed,
            track_speed: c.track_speed,
            off_corridor: c.off_corridor,
        }
    }
}

impl From<&CategoryCounts> for pb::CategoryCounts {
    fn from(c: &CategoryCounts) -> Self {
        let n = |x: usize| u32::try_from(x).unwrap_or(u32::MAX);
        pb::CategoryCounts {
            stopped_ego: n(c.stopped_ego),
            stopped_track: n(c.stopped_track),
            active_front: n(c.active_front),
            active_rear: n(c.active_rear),
            active_lateral: n(c.active_lateral),
        }
    }
}

impl From<&pb::CategoryCounts> for CategoryCounts {
    fn from(c: &pb::CategoryCounts) -> Self {
        CategoryCounts {
            stopped_ego: c.stopped_ego as usize,
            stopped_track: c.stopped_track as usize,
            active_front: c.active_front as usize,
            active_rear: c.active_rear as usize,
            active_lateral: c.active_lateral as usize,
        }
    }
}

impl From<Validator> for pb::Validator {
    fn from(v: Validator) -> Self {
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
}

pub(crate) fn validator_from_pb(v: i32) -> Option<Validator> {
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

impl From<&Failure> for pb::Failure {
    fn from(f: &Failure) -> Self {
        pb::Failure {
            validator: pb::Validator::from(f.validator) as i32,
            frame: f.frame as u32,
        }
    }
}

/// Encodes metrics; [`Series::Omit`] leaves out the per-frame series.
pub fn metrics_to_pb(m: &Metrics, series: Series) -> pb::Metrics {
    let series = |s: &Vec<f64>| match series {
        Series::Keep => s.clone(),
        Series::Omit => Vec::new(),
    };
    pb::Metrics {
        steps: m.steps as u32,
        collisions: m
            .collisions
            .iter()
            .flatten()
            .map(|c| pb::CollisionEvent {
                kind: pb::CollisionKind::from(c.kind) as i32,
                frame: c.frame as u32,
                track_id: c.track_id.0,
            })
            .collect(),
        displacement_error: series(&m.displacement_error),
        distance_to_reference: series(&m.distance_to_reference),
        speed_difference: series(&m.speed_difference),
        failures: m.failures.iter().map(pb::Failure::from).collect(),
        intervention: m.intervention.as_ref().map(pb::Failure::from),
        driven_distance: m.driven_distance,
        driven_distance_before_intervention: m.driven_distance_before_intervention,
        ego_risk: series(&m.ego_risk),
        aggressive_driving: m.aggressive_driving,
        contacts: m.contacts.iter().map(pb::Contact::from).collect(),
    }
}

/// Encodes metrics with every per-frame series.
impl From<&Metrics> for pb::Metrics {
    fn from(m: &Metrics) -> Self {
        metrics_to_pb(m, Series::Keep)
    }
}

fn failure_from_pb(
    f: &pb::Failure,
    path: impl FnOnce() -> String,
    v: &mut Violations,
) -> Option<Failure> {
    match validator_from_pb(f.validator) {
        Some(validator) => Some(Failure {
            validator,
            frame: f.frame as usize,
        }),
        None => {
            v.push_with(
                || format!("{}.validator", path()),
                || format!("unknown validator {}", f.validator),
            );
            None
        }
    }
}

/// Decodes metrics reported by a worker (paths relative to the metrics: `collisions[0].frame`).
impl TryFrom<&pb::Metrics> for Metrics {
    type Error = Violations;

    fn try_from(m: &pb::Metrics) -> Result<Self, Violations> {
        let mut v = Violations::default();
        if m.steps > crate::MAX_STEPS {
            v.push(
                "steps",
                format!("{} is above the limit of {}", m.steps, crate::MAX_STEPS),
            );
            return Err(v);
        }
        let n = m.steps as usize + 1;
        let mut collisions = vec![None; n];
        for (i, c) in m.collisions.iter().enumerate() {
            let Some(kind) = kind_from_pb(c.kind) else {
                v.push_with(
                    || format!("collisions[{i}].kind"),
                    || format!("unknown collision kind {}", c.kind),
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
                None => v.push_with(
                    || format!("collisions[{i}].frame"),
                    || format!("{} is past the last frame {}", c.frame, m.steps),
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
                v.push(name, format!("{} values for {n} frames", s.len()));
            }
            if let Some(i) = s.iter().position(|x| !x.is_finite()) {
                v.push(format!("{name}[{i}]"), "must be finite");
            }
        }
        v.finite(|| "driven_distance".into(), m.driven_distance);
        v.finite(
            || "driven_distance_before_intervention".into(),
            m.driven_distance_before_intervention,
        );
        let failures: Vec<Failure> = m
            .failures
            .iter()
            .enumerate()
            .filter_map(|(i, f)| failure_from_pb(f, || format!("failures[{i}]"), &mut v))
            .collect();
        let intervention = m
            .intervention
            .as_ref()
            .and_then(|f| failure_from_pb(f, || "intervention".into(), &mut v));
        let contacts: Vec<Contact> = m
            .contacts
            .iter()
            .enumerate()
            .filter_map(|(i, c)| contact_from_pb(c, m.steps, i, &mut v))
            .collect();
        v.into_result(Metrics {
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
            contacts,
        })
    }
}

/// Decodes `contacts[i]`; the field paths are built only for a violation that is kept.
fn contact_from_pb(c: &pb::Contact, steps: u32, i: usize, v: &mut Violations) -> Option<Contact> {
    if c.frame > steps {
        v.push_with(
            || format!("contacts[{i}].frame"),
            || format!("{} is past the last frame {steps}", c.frame),
        );
    }
    v.finite(|| format!("contacts[{i}].ego_speed"), c.ego_speed);
    v.finite(|| format!("contacts[{i}].track_speed"), c.track_speed);
    let Some(category) = category_from_pb(c.category) else {
        v.push_with(
            || format!("contacts[{i}].category"),
            || format!("unknown collision category {}", c.category),
        );
        return None;
    };
    Some(Contact {
        track_id: TrackId(c.track_id),
        frame: c.frame as usize,
        category,
        ego_speed: c.ego_speed,
        track_speed: c.track_speed,
        off_corridor: c.off_corridor,
    })
}

impl From<&CostTerms> for pb::CostTerms {
    fn from(t: &CostTerms) -> Self {
        pb::CostTerms {
            distance: t.distance,
            accidents: t.accidents,
        }
    }
}

/// Encodes one combination's result, with or without its per-frame series.
pub fn result_to_pb(r: &CombinationResult, series: Series) -> pb::CombinationResult {
    pb::CombinationResult {
        index: r.index,
        terms: Some(pb::CostTerms::from(&r.terms)),
        cost: r.cost,
        metrics: Some(metrics_to_pb(&r.metrics, series)),
    }
}

/// Encodes one combination's result with every per-frame series (what CompleteShard carries).
impl From<&CombinationResult> for pb::CombinationResult {
    fn from(r: &CombinationResult) -> Self {
        result_to_pb(r, Series::Keep)
    }
}

/// Decodes one reported combination result (paths relative to it: `metrics.ego_risk[3]`).
impl TryFrom<&pb::CombinationResult> for CombinationResult {
    type Error = Violations;

    fn try_from(r: &pb::CombinationResult) -> Result<Self, Violations> {
        let mut v = Violations::default();
        let terms = match &r.terms {
            Some(t) => {
                v.finite(|| "terms.distance".into(), t.distance);
                CostTerms {
                    distance: t.distance,
                    accidents: t.accidents,
                }
            }
            None => {
                v.push("terms", "required");
                return Err(v);
            }
        };
        v.finite(|| "cost".into(), r.cost);
        let metrics = match &r.metrics {
            Some(m) => match Metrics::try_from(m) {
                Ok(m) => Some(m),
                Err(e) => {
                    v.extend_under("metrics", e);
                    None
                }
            },
            None => {
                v.push("metrics", "required");
                None
            }
        };
        match metrics {
            Some(metrics) if v.is_empty() => Ok(CombinationResult {
                index: r.index,
                terms,
                cost: r.cost,
                metrics,
            }),
            _ => Err(v),
        }
    }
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
                contacts: vec![Contact {
                    track_id: TrackId(101),
                    frame: 12.min(steps),
                    category: CollisionCategory::ActiveRear,
                    ego_speed: 4.25,
                    track_speed: 9.5,
                    off_corridor: index.is_multiple_of(2),
                }],
            },
        }
    }

    #[test]
    fn results_round_trip() {
        let r = sample_result(5, 40);
        let wire = pb::CombinationResult::from(&r);
        let back = CombinationResult::try_from(&wire).expect("decodes");
        assert_eq!(back, r);
        let slim = result_to_pb(&r, Series::Omit);
        assert!(
            slim.metrics
                .as_ref()
                .is_some_and(|m| m.displacement_error.is_empty())
        );
        assert_eq!(result_to_pb(&r, Series::omit_if(false)), wire);
    }

    #[test]
    fn bad_results_are_reported() {
        let mut wire = pb::CombinationResult::from(&sample_result(1, 10));
        wire.cost = f64::INFINITY;
        if let Some(m) = wire.metrics.as_mut() {
            m.collisions[0].frame = 50;
            m.ego_risk[3] = f64::NAN;
            m.contacts[0].category = 9;
            m.contacts[0].ego_speed = f64::NAN;
        }
        let v = CombinationResult::try_from(&wire)
            .expect_err("rejected")
            .under("results[0]");
        let fields: Vec<_> = v.0.iter().map(|f| f.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "results[0].cost",
                "results[0].metrics.collisions[0].frame",
                "results[0].metrics.ego_risk[3]",
                "results[0].metrics.contacts[0].ego_speed",
                "results[0].metrics.contacts[0].category"
            ]
        );
    }
}
