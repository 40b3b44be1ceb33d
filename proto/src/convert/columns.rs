//! A shard's results in columns (`ShardColumns`, what CompleteShard carries) <-> the domain's
//! `CombinationResult`s, and the checks a coordinator runs before it stores them.
//!
//! One message per shard with packed columns costs a few memory copies to decode however many
//! combinations it holds, where one message per combination costs an allocation per series
//! and per list. Indices are implicit (entry k is combination `start + k`), so a shard cannot
//! report a combination twice or leave one out; the variable-length parts (failure frames,
//! collisions) are concatenated and located through [`Offsets`]. Per-frame series travel only
//! for the combinations asked for ([`SeriesKept`]).
//!
//! Failures are canonical in columns: at most one per validator, in validator order (a
//! bitmask plus one frame per set bit), which is how `sim::metrics` reports them.

use std::collections::HashSet;
use std::ops::Range;

use drfsearch_sim::metrics::{Failure, Metrics, Validator};
use drfsearch_sim::search::CombinationResult;

use super::Violations;
use super::results::{category_from_pb, kind_from_pb, validator_from_pb};
use crate::v1 as pb;

/// Which combinations of a shard keep their per-frame series on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeriesKept {
    /// Every combination.
    All,
    /// The `k` most critical (lowest cost first, ties to the lower index: the critical pick's
    /// order).
    MostCritical(u32),
}

impl SeriesKept {
    /// `keep_series` as batches and leases state it (`None`: all).
    pub fn from_keep(keep: Option<u32>) -> Self {
        keep.map_or(SeriesKept::All, SeriesKept::MostCritical)
    }
}

/// The critical pick's order over `(cost, index)`: lower cost first, ties to the lower index.
pub fn critical_order(a: (f64, u64), b: (f64, u64)) -> std::cmp::Ordering {
    a.0.total_cmp(&b.0).then(a.1.cmp(&b.1))
}

/// The indices (positions in the shard) of the `k` most critical of `costs`.
pub fn most_critical(costs: &[f64], k: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..costs.len()).collect();
    order.sort_by(|&a, &b| critical_order((costs[a], a as u64), (costs[b], b as u64)));
    order.truncate(k);
    order.sort_unstable();
    order
}

/// Bit of a validator in `ShardColumns.failed`: bit (v - 1) for Validator number v.
pub fn validator_bit(v: Validator) -> u32 {
    1 << (pb::Validator::from(v) as i32 - 1)
}

/// The four per-frame series of `m` alone (the `series_pb` form).
pub fn series_only(m: &Metrics) -> pb::Metrics {
    pb::Metrics {
        displacement_error: m.displacement_error.clone(),
        distance_to_reference: m.distance_to_reference.clone(),
        speed_difference: m.speed_difference.clone(),
        ego_risk: m.ego_risk.clone(),
        ..Default::default()
    }
}

/// `results` (a scene's, or a shard's) as they read back once stored with `series` kept: the
/// four per-frame series of every combination `series` does not keep are emptied.
pub fn drop_unkept_series(results: &mut [CombinationResult], series: SeriesKept) {
    let SeriesKept::MostCritical(k) = series else {
        return;
    };
    let costs: Vec<f64> = results.iter().map(|r| r.cost).collect();
    let kept = most_critical(&costs, k as usize);
    for (i, r) in results.iter_mut().enumerate() {
        if kept.binary_search(&i).is_err() {
            let m = &mut r.metrics;
            for series in [
                &mut m.displacement_error,
                &mut m.distance_to_reference,
                &mut m.speed_difference,
                &mut m.ego_risk,
            ] {
                series.clear();
            }
        }
    }
}

/// Encodes a shard's results, in index order and contiguous, as columns, with the series of
/// the combinations `series` keeps.
pub fn to_columns(results: &[CombinationResult], series: SeriesKept) -> pb::ShardColumns {
    let n = results.len();
    let mut c = pb::ShardColumns {
        steps: results.first().map_or(0, |r| r.metrics.steps as u32),
        distance: Vec::with_capacity(n),
        accidents: Vec::with_capacity(n),
        cost: Vec::with_capacity(n),
        failed: Vec::with_capacity(n),
        aggressive_driving: Vec::with_capacity(n),
        intervention: Vec::with_capacity(n),
        intervention_frame: Vec::with_capacity(n),
        driven_distance: Vec::with_capacity(n),
        driven_distance_before_intervention: Vec::with_capacity(n),
        max_displacement: Vec::with_capacity(n),
        max_distance_to_reference: Vec::with_capacity(n),
        events: None,
        series: Vec::new(),
    };
    let mut e = pb::ShardEvents {
        collision_counts: Vec::with_capacity(n),
        contact_counts: Vec::with_capacity(n),
        ..Default::default()
    };
    for r in results {
        let m = &r.metrics;
        c.distance.push(r.terms.distance);
        c.accidents.push(r.terms.accidents);
        c.cost.push(r.cost);
        let mut failures: Vec<&Failure> = m.failures.iter().collect();
        failures.sort_by_key(|f| f.validator);
        failures.dedup_by_key(|f| f.validator);
        c.failed
            .push(failures.iter().map(|f| validator_bit(f.validator)).sum());
        e.failure_frames
            .extend(failures.iter().map(|f| f.frame as u32));
        c.aggressive_driving.push(m.aggressive_driving);
        match m.intervention {
            Some(f) => {
                c.intervention.push(pb::Validator::from(f.validator) as i32);
                c.intervention_frame.push(f.frame as u32);
            }
            None => {
                c.intervention.push(pb::Validator::Unspecified as i32);
                c.intervention_frame.push(0);
            }
        }
        c.driven_distance.push(m.driven_distance);
        c.driven_distance_before_intervention
            .push(m.driven_distance_before_intervention);
        c.max_displacement.push(m.max_displacement());
        c.max_distance_to_reference
            .push(m.max_distance_to_reference());
        let before = e.collision_frames.len();
        for hit in m.collisions.iter().flatten() {
            e.collision_kinds
                .push(pb::CollisionKind::from(hit.kind) as i32);
            e.collision_frames.push(hit.frame as u32);
            e.collision_tracks.push(hit.track_id.0);
        }
        e.collision_counts
            .push((e.collision_frames.len() - before) as u32);
        e.contact_counts.push(m.contacts.len() as u32);
        for ct in &m.contacts {
            e.contact_tracks.push(ct.track_id.0);
            e.contact_frames.push(ct.frame as u32);
            e.contact_categories
                .push(pb::CollisionCategory::from(ct.category) as i32);
            e.contact_ego_speeds.push(ct.ego_speed);
            e.contact_track_speeds.push(ct.track_speed);
            e.contact_off_corridor.push(ct.off_corridor);
        }
    }
    let kept: Vec<usize> = match series {
        SeriesKept::All => (0..n).collect(),
        SeriesKept::MostCritical(k) => most_critical(&c.cost, k as usize),
    };
    c.series = kept
        .into_iter()
        .map(|k| pb::CombinationSeries {
            index: results[k].index,
            series: Some(series_only(&results[k].metrics)),
        })
        .collect();
    c.events = Some(e);
    c
}

/// Encodes wire results (one message per combination, in index order and contiguous) as
/// columns: for tests and tools that build results by hand.
pub fn pb_to_columns(
    results: &[pb::CombinationResult],
    series: SeriesKept,
) -> Result<pb::ShardColumns, Violations> {
    let mut v = Violations::default();
    let decoded: Vec<CombinationResult> = results
        .iter()
        .enumerate()
        .filter_map(|(i, r)| match CombinationResult::try_from(r) {
            Ok(d) => Some(d),
            Err(e) => {
                v.extend_under(&format!("results[{i}]"), e);
                None
            }
        })
        .collect();
    v.into_result(to_columns(&decoded, series))
}

/// Where each combination's failure frames and collisions sit in a checked shard's events.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Offsets {
    /// `failures[k]..failures[k + 1]`: combination k's entries of `failure_frames`.
    pub failures: Vec<usize>,
    /// `collisions[k]..collisions[k + 1]`: combination k's collisions.
    pub collisions: Vec<usize>,
    /// `contacts[k]..contacts[k + 1]`: combination k's contacts.
    pub contacts: Vec<usize>,
}

fn prefix(counts: impl Iterator<Item = usize>, n: usize) -> Vec<usize> {
    let mut out = Vec::with_capacity(n + 1);
    out.push(0);
    let mut sum = 0usize;
    for c in counts {
        sum = sum.saturating_add(c);
        out.push(sum);
    }
    out
}

/// What a shard's columns must agree with: its range and the batch's window length.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Expected {
    pub range: Range<u64>,
    pub steps: u32,
}

/// Checks a shard's columns before anything is stored: every per-combination column has one
/// entry per combination of the range, numbers are finite, enum values known, frames within
/// the window, the events add up, and each series is of a combination of the range, listed
/// once, with at most one value per frame. Returns where each combination's events are.
pub fn check(c: &pb::ShardColumns, want: &Expected) -> Result<Offsets, Violations> {
    let mut v = Violations::default();
    let n = want.range.end.saturating_sub(want.range.start) as usize;
    if c.steps != want.steps {
        v.push(
            "steps",
            format!(
                "{} steps, but the batch's windows have {}",
                c.steps, want.steps
            ),
        );
        return Err(v);
    }
    let lens = [
        ("distance", c.distance.len()),
        ("accidents", c.accidents.len()),
        ("cost", c.cost.len()),
        ("failed", c.failed.len()),
        ("aggressive_driving", c.aggressive_driving.len()),
        ("intervention", c.intervention.len()),
        ("intervention_frame", c.intervention_frame.len()),
        ("driven_distance", c.driven_distance.len()),
        (
            "driven_distance_before_intervention",
            c.driven_distance_before_intervention.len(),
        ),
        ("max_displacement", c.max_displacement.len()),
        (
            "max_distance_to_reference",
            c.max_distance_to_reference.len(),
        ),
    ];
    for (name, len) in lens {
        if len != n {
            v.push(
                name,
                format!(
                    "{len} entries for the {n} combinations {}..{}",
                    want.range.start, want.range.end
                ),
            );
        }
    }
    let Some(e) = &c.events else {
        v.push("events", "required");
        return Err(v);
    };
    for (name, len) in [
        ("events.collision_counts", e.collision_counts.len()),
        ("events.contact_counts", e.contact_counts.len()),
    ] {
        if len != n {
            v.push(name, format!("{len} entries for {n} combinations"));
        }
    }
    if !v.is_empty() {
        return Err(v);
    }
    for (name, col) in [
        ("distance", &c.distance),
        ("cost", &c.cost),
        ("driven_distance", &c.driven_distance),
        (
            "driven_distance_before_intervention",
            &c.driven_distance_before_intervention,
        ),
        ("max_displacement", &c.max_displacement),
        ("max_distance_to_reference", &c.max_distance_to_reference),
    ] {
        if let Some(k) = col.iter().position(|x| !x.is_finite()) {
            v.push(format!("{name}[{k}]"), "must be finite");
        }
    }
    let all_bits = (1u32 << Validator::ALL.len()) - 1;
    if let Some(k) = c.failed.iter().position(|f| f & !all_bits != 0) {
        v.push(format!("failed[{k}]"), "names an unknown validator");
    }
    for (k, (&iv, &frame)) in c.intervention.iter().zip(&c.intervention_frame).enumerate() {
        if iv != pb::Validator::Unspecified as i32 && validator_from_pb(iv).is_none() {
            v.push(
                format!("intervention[{k}]"),
                format!("unknown validator {iv}"),
            );
        }
        if frame > c.steps {
            v.push(
                format!("intervention_frame[{k}]"),
                format!("{frame} is past the last frame {}", c.steps),
            );
        } else if iv == pb::Validator::Unspecified as i32 && frame != 0 {
            v.push(
                format!("intervention_frame[{k}]"),
                format!("{frame} without an intervention (0 without one)"),
            );
        }
    }
    let offsets = Offsets {
        failures: prefix(c.failed.iter().map(|f| f.count_ones() as usize), n),
        collisions: prefix(e.collision_counts.iter().map(|&c| c as usize), n),
        contacts: prefix(e.contact_counts.iter().map(|&c| c as usize), n),
    };
    if offsets.failures[n] != e.failure_frames.len() {
        v.push(
            "events.failure_frames",
            format!(
                "{} frames for the {} failing validators",
                e.failure_frames.len(),
                offsets.failures[n]
            ),
        );
    }
    if let Some(k) = e.failure_frames.iter().position(|&f| f > c.steps) {
        v.push(
            format!("events.failure_frames[{k}]"),
            format!("is past the last frame {}", c.steps),
        );
    }
    let hits = offsets.collisions[n];
    for (name, len) in [
        ("events.collision_kinds", e.collision_kinds.len()),
        ("events.collision_frames", e.collision_frames.len()),
        ("events.collision_tracks", e.collision_tracks.len()),
    ] {
        if len != hits {
            v.push(name, format!("{len} entries for {hits} collisions"));
        }
    }
    if let Some(k) = e
        .collision_kinds
        .iter()
        .position(|&x| kind_from_pb(x).is_none())
    {
        v.push(
            format!("events.collision_kinds[{k}]"),
            "unknown collision kind",
        );
    }
    if let Some(k) = e.collision_frames.iter().position(|&f| f > c.steps) {
        v.push(
            format!("events.collision_frames[{k}]"),
            format!("is past the last frame {}", c.steps),
        );
    }
    let touches = offsets.contacts[n];
    for (name, len) in [
        ("events.contact_tracks", e.contact_tracks.len()),
        ("events.contact_frames", e.contact_frames.len()),
        ("events.contact_categories", e.contact_categories.len()),
        ("events.contact_ego_speeds", e.contact_ego_speeds.len()),
        ("events.contact_track_speeds", e.contact_track_speeds.len()),
        ("events.contact_off_corridor", e.contact_off_corridor.len()),
    ] {
        if len != touches {
            v.push(name, format!("{len} entries for {touches} contacts"));
        }
    }
    if let Some(k) = e
        .contact_categories
        .iter()
        .position(|&x| category_from_pb(x).is_none())
    {
        v.push(
            format!("events.contact_categories[{k}]"),
            "unknown collision category",
        );
    }
    if let Some(k) = e.contact_frames.iter().position(|&f| f > c.steps) {
        v.push(
            format!("events.contact_frames[{k}]"),
            format!("is past the last frame {}", c.steps),
        );
    }
    for (name, col) in [
        ("events.contact_ego_speeds", &e.contact_ego_speeds),
        ("events.contact_track_speeds", &e.contact_track_speeds),
    ] {
        if let Some(k) = col.iter().position(|x| !x.is_finite()) {
            v.push(format!("{name}[{k}]"), "must be finite");
        }
    }
    let frames = c.steps as usize + 1;
    let mut seen = HashSet::with_capacity(c.series.len());
    for (i, s) in c.series.iter().enumerate() {
        if !want.range.contains(&s.index) || !seen.insert(s.index) {
            v.push(
                format!("series[{i}].index"),
                format!(
                    "{} is not a combination of {}..{} listed once",
                    s.index, want.range.start, want.range.end
                ),
            );
        }
        let Some(m) = &s.series else {
            v.push(format!("series[{i}].series"), "required");
            continue;
        };
        for (name, xs) in [
            ("displacement_error", &m.displacement_error),
            ("distance_to_reference", &m.distance_to_reference),
            ("speed_difference", &m.speed_difference),
            ("ego_risk", &m.ego_risk),
        ] {
            if xs.len() > frames {
                v.push(
                    format!("series[{i}].series.{name}"),
                    format!("{} values for {frames} frames", xs.len()),
                );
            }
            if let Some(j) = xs.iter().position(|x| !x.is_finite()) {
                v.push(format!("series[{i}].series.{name}[{j}]"), "must be finite");
            }
        }
    }
    v.into_result(offsets)
}

/// Combination `k` of checked columns as the wire's `CombinationResult` (index
/// `start + k`), with `series` merged in when given.
pub fn combination(
    c: &pb::ShardColumns,
    at: &Offsets,
    start: u64,
    k: usize,
    series: Option<&pb::Metrics>,
) -> pb::CombinationResult {
    let e = c.events.as_ref();
    let empty = pb::ShardEvents::default();
    let e = e.unwrap_or(&empty);
    let failed = c.failed[k];
    let frames = &e.failure_frames[at.failures[k]..at.failures[k + 1]];
    let failures = Validator::ALL
        .iter()
        .filter(|&&v| failed & validator_bit(v) != 0)
        .zip(frames)
        .map(|(&v, &frame)| pb::Failure {
            validator: pb::Validator::from(v) as i32,
            frame,
        })
        .collect();
    let hits = at.collisions[k]..at.collisions[k + 1];
    let collisions = hits
        .map(|h| pb::CollisionEvent {
            kind: e.collision_kinds[h],
            frame: e.collision_frames[h],
            track_id: e.collision_tracks[h],
        })
        .collect();
    let contacts = (at.contacts[k]..at.contacts[k + 1])
        .map(|h| pb::Contact {
            track_id: e.contact_tracks[h],
            frame: e.contact_frames[h],
            category: e.contact_categories[h],
            ego_speed: e.contact_ego_speeds[h],
            track_speed: e.contact_track_speeds[h],
            off_corridor: e.contact_off_corridor[h],
        })
        .collect();
    let intervention =
        (c.intervention[k] != pb::Validator::Unspecified as i32).then(|| pb::Failure {
            validator: c.intervention[k],
            frame: c.intervention_frame[k],
        });
    let s = series.cloned().unwrap_or_default();
    pb::CombinationResult {
        index: start + k as u64,
        terms: Some(pb::CostTerms {
            distance: c.distance[k],
            accidents: c.accidents[k],
        }),
        cost: c.cost[k],
        metrics: Some(pb::Metrics {
            steps: c.steps,
            collisions,
            displacement_error: s.displacement_error,
            distance_to_reference: s.distance_to_reference,
            speed_difference: s.speed_difference,
            failures,
            intervention,
            driven_distance: c.driven_distance[k],
            driven_distance_before_intervention: c.driven_distance_before_intervention[k],
            ego_risk: s.ego_risk,
            aggressive_driving: c.aggressive_driving[k],
            contacts,
        }),
    }
}

/// What dashboards read of combination `k`'s contacts: how many tracks the ego hit by its
/// fault, and which nuPlan categories occur (bit (c - 1) for CollisionCategory c).
pub fn at_fault_summary(c: &pb::ShardColumns, at: &Offsets, k: usize) -> (u32, u32) {
    let Some(e) = c.events.as_ref() else {
        return (0, 0);
    };
    let (mut at_fault, mut categories) = (0u32, 0u32);
    for h in at.contacts[k]..at.contacts[k + 1] {
        let Some(category) = category_from_pb(e.contact_categories[h]) else {
            continue;
        };
        categories |= 1 << (e.contact_categories[h] - 1);
        at_fault += u32::from(category.at_fault(e.contact_off_corridor[h]));
    }
    (at_fault, categories)
}

/// Decodes checked columns into the domain's results (index order); combinations without a
/// series have empty series.
pub fn from_columns(
    c: &pb::ShardColumns,
    want: &Expected,
) -> Result<Vec<CombinationResult>, Violations> {
    let at = check(c, want)?;
    let n = want.range.end.saturating_sub(want.range.start) as usize;
    let series: std::collections::HashMap<u64, &pb::Metrics> = c
        .series
        .iter()
        .filter_map(|s| Some((s.index, s.series.as_ref()?)))
        .collect();
    let mut v = Violations::default();
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let index = want.range.start + k as u64;
        let wire = combination(c, &at, want.range.start, k, series.get(&index).copied());
        match CombinationResult::try_from(&wire) {
            Ok(r) => out.push(r),
            Err(e) => v.extend_under(&format!("combination {index}"), e),
        }
    }
    v.into_result(out)
}

/// The intervention validator of combination `k` of checked columns, if any.
pub fn intervention(c: &pb::ShardColumns, k: usize) -> Option<Validator> {
    validator_from_pb(c.intervention[k])
}

/// The first collision of combination `k` (frame and other agent), for dashboards.
pub fn first_collision(c: &pb::ShardColumns, at: &Offsets, k: usize) -> Option<(u32, u64)> {
    let e = c.events.as_ref()?;
    let h = at.collisions[k];
    (h < at.collisions[k + 1]).then(|| (e.collision_frames[h], e.collision_tracks[h]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::convert::results::tests::sample_result;

    fn shard(start: u64, n: u64, steps: usize) -> Vec<CombinationResult> {
        (start..start + n)
            .map(|j| {
                let mut r = sample_result(j, steps);
                if j % 3 == 0 {
                    r.metrics.collisions = vec![None; steps + 1];
                    r.metrics.failures.clear();
                    r.metrics.intervention = None;
                }
                r
            })
            .collect()
    }

    #[test]
    fn columns_round_trip_with_every_series() {
        let results = shard(64, 20, 40);
        let c = to_columns(&results, SeriesKept::All);
        let want = Expected {
            range: 64..84,
            steps: 40,
        };
        assert_eq!(from_columns(&c, &want).expect("decodes"), results);
    }

    #[test]
    fn only_the_most_critical_keep_their_series() {
        let results = shard(0, 16, 10);
        let c = to_columns(&results, SeriesKept::MostCritical(3));
        let mut want_kept: Vec<&CombinationResult> = results.iter().collect();
        want_kept.sort_by(|a, b| critical_order((a.cost, a.index), (b.cost, b.index)));
        let mut kept: Vec<u64> = want_kept[..3].iter().map(|r| r.index).collect();
        kept.sort_unstable();
        assert_eq!(c.series.iter().map(|s| s.index).collect::<Vec<_>>(), kept);
        let back = from_columns(
            &c,
            &Expected {
                range: 0..16,
                steps: 10,
            },
        )
        .expect("decodes");
        for (b, r) in back.iter().zip(&results) {
            assert_eq!(b.cost.to_bits(), r.cost.to_bits());
            assert_eq!(b.metrics.failures, r.metrics.failures);
            assert_eq!(b.metrics.collisions, r.metrics.collisions);
            if kept.contains(&r.index) {
                assert_eq!(b, r);
            } else {
                assert!(b.metrics.displacement_error.is_empty());
            }
        }
    }

    /// Results with the unkept series dropped are what columns keeping that many decode to.
    #[test]
    fn dropping_the_unkept_series_is_what_the_columns_keep() {
        let results = shard(0, 16, 10);
        let want = Expected {
            range: 0..16,
            steps: 10,
        };
        for series in [
            SeriesKept::All,
            SeriesKept::MostCritical(0),
            SeriesKept::MostCritical(3),
            SeriesKept::MostCritical(16),
        ] {
            let mut dropped = results.clone();
            drop_unkept_series(&mut dropped, series);
            let stored = from_columns(&to_columns(&results, series), &want).expect("decodes");
            assert_eq!(dropped, stored, "{series:?}");
        }
        let mut one = results.clone();
        drop_unkept_series(&mut one, SeriesKept::MostCritical(1));
        assert_eq!(
            one.iter()
                .filter(|r| !r.metrics.displacement_error.is_empty())
                .count(),
            1
        );
    }

    #[test]
    fn bad_columns_name_their_fields() {
        let results = shard(0, 4, 10);
        let mut c = to_columns(&results, SeriesKept::All);
        let want = Expected {
            range: 0..4,
            steps: 10,
        };
        c.cost[2] = f64::NAN;
        c.failed[1] = 1 << 12;
        if let Some(e) = c.events.as_mut() {
            e.collision_frames[0] = 99;
        }
        c.series[3].index = 0;
        let v = check(&c, &want).expect_err("rejected");
        let fields: Vec<&str> = v.0.iter().map(|f| f.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "cost[2]",
                "failed[1]",
                "events.collision_frames[0]",
                "series[3].index"
            ],
            "{v}"
        );
        let mut short = to_columns(&results, SeriesKept::All);
        short.distance.pop();
        let v = check(&short, &want).expect_err("short");
        assert_eq!(v.0[0].field, "distance");
        let v = check(
            &to_columns(&results, SeriesKept::All),
            &Expected {
                range: 0..4,
                steps: 40,
            },
        )
        .expect_err("steps");
        assert_eq!(v.0[0].field, "steps");
    }

    /// A frame without an intervention has no meaning (and the store keeps none: it keeps
    /// the frame with its intervention), so it is rejected rather than dropped unsaid.
    #[test]
    fn an_intervention_frame_without_an_intervention_is_rejected() {
        let results = shard(0, 4, 10);
        let mut c = to_columns(&results, SeriesKept::All);
        let want = Expected {
            range: 0..4,
            steps: 10,
        };
        let k = c
            .intervention
            .iter()
            .position(|&v| v == pb::Validator::Unspecified as i32)
            .expect("a combination without an intervention");
        assert!(check(&c, &want).is_ok());
        c.intervention_frame[k] = 3;
        let v = check(&c, &want).expect_err("rejected");
        assert_eq!(v.0[0].field, format!("intervention_frame[{k}]"), "{v}");
    }
}
