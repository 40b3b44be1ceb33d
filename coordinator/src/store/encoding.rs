//! How the store encodes what it keeps as BLOBs: the prost encoding of the `drfsearch.v1`
//! messages, the versioned wire contract, instead of the serde form of Rust structs (renaming
//! a field of a `sim` type made every stored row unreadable; protobuf field numbers do not
//! change).
//!
//! - A scenario window is the `Scenario` message that leases carry.
//! - A batch's settings are the `SearchSettings` message GetBatch returns (every field
//!   explicit, from `From<&BatchSettings>`).
//! - A shard's results are one `shard_results` row ([`StoredShard`]), each value stored once:
//!   `verdicts` holds every combination's cost terms and verdicts as JSON ([`verdicts_json`]),
//!   which SQL can read (the `combination_results` view expands it); `columns_pb`, a
//!   `ShardColumns` message, holds what the JSON does not, the steps and the variable-length
//!   events (failure frames, collisions, contacts); `series_pb`, a `ShardColumns` message
//!   holding only `series`, the per-frame series of the combinations the batch's `keep_series`
//!   kept (NULL: none). Reading a row decodes `columns_pb`, fills the per-combination columns
//!   from the JSON ([`fill_from_verdicts`]: shortest round-trip numbers read back bit for bit)
//!   and merges `series_pb` in (protobuf merges concatenated messages field by field), which
//!   gives the columns the worker sent. Rows written before the JSON was the only copy hold
//!   every column in `columns_pb` as well, and are read as they are.
//! - Databases written before the columnar rows kept one `Metrics` per combination in two
//!   parts ([`StoredMetrics`], what their conversion reads).

use std::cmp::Ordering;

use drfsearch_proto::convert::columns::{
    self, Offsets, SeriesKept, at_fault_summary, first_collision, most_critical,
};
use drfsearch_proto::convert::results::{Series, metrics_to_pb};
use drfsearch_proto::v1 as pb;
use drfsearch_sim::metrics::{Metrics, Validator};
use prost::Message;

/// The most critical combination of a shard (the critical pick's order: lower cost first,
/// ties to the lower index, as SQLite's `ORDER BY cost, combination` compares finite REALs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Best {
    pub combination: u64,
    pub cost: f64,
    pub distance: f64,
    pub accidents: u32,
}

/// A shard's results as one `shard_results` row.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredShard {
    /// Combinations of the shard (its range's length).
    pub combinations: u64,
    /// `ShardColumns` with only `steps` and `events`: the per-combination columns are in
    /// `verdicts`.
    pub columns_pb: Vec<u8>,
    /// `ShardColumns` with only `series`; `None` when no series is kept.
    pub series_pb: Option<Vec<u8>>,
    /// Per combination, the JSON array the `combination_results` view reads.
    pub verdicts: String,
    pub best: Best,
}

impl StoredShard {
    /// Binds the shard's `shard_results` row, in the table's column order (`shard_id`,
    /// `scene_id`, `combination_start`, `combinations`, `columns_pb`, `series_pb`, `verdicts`,
    /// the four `best_*`, `created_ms`), to the next twelve parameters of `q`: the one place
    /// that maps a shard onto its row, for the report's guarded insert and the migration's.
    pub(crate) fn bind_row<'q>(
        &'q self,
        q: sqlx::query::Query<'q, sqlx::Sqlite, sqlx::sqlite::SqliteArguments>,
        shard: i64,
        scene: i64,
        start: u64,
        created_ms: i64,
    ) -> sqlx::query::Query<'q, sqlx::Sqlite, sqlx::sqlite::SqliteArguments> {
        q.bind(shard)
            .bind(scene)
            .bind(start as i64)
            .bind(self.combinations as i64)
            .bind(&self.columns_pb)
            .bind(self.series_pb.as_deref())
            .bind(&self.verdicts)
            .bind(self.best.combination as i64)
            .bind(self.best.cost)
            .bind(self.best.distance)
            .bind(i64::from(self.best.accidents))
            .bind(created_ms)
    }
}

/// One combination's cost terms and verdicts, as the `verdicts` JSON holds them (an array, in
/// this field order; `migrations/README.md` documents it). `at_fault` is `None` for results
/// stored before the at-fault classification existed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    pub distance: f64,
    pub accidents: u32,
    pub cost: f64,
    /// Failing validators: bit (v - 1) for `drfsearch.v1.Validator` v.
    pub failed: u32,
    pub aggressive_driving: bool,
    pub intervention: Option<(Validator, u32)>,
    /// The first collision's frame and other track.
    pub first_collision: Option<(u32, u64)>,
    pub driven_distance: f64,
    pub driven_distance_before_intervention: f64,
    pub max_displacement: f64,
    pub max_distance_to_reference: f64,
    /// Tracks hit by the ego's fault, and the collision categories that occur (bit (c - 1)
    /// for `drfsearch.v1.CollisionCategory` c).
    pub at_fault: Option<(u32, u32)>,
}

/// One combination's array in the `verdicts` JSON, in [`Verdict`]'s field order: written with
/// the validator's name borrowed (`S = &'static str`), read back with it owned.
type VerdictRow<S = &'static str> = (
    f64,
    u32,
    f64,
    u32,
    u8,
    Option<S>,
    Option<u32>,
    Option<u32>,
    Option<u64>,
    f64,
    f64,
    f64,
    f64,
    Option<u8>,
    Option<u32>,
    Option<u32>,
);

impl Verdict {
    /// Combination `k` of checked columns.
    pub fn of(c: &pb::ShardColumns, at: &Offsets, k: usize) -> Self {
        Verdict {
            distance: c.distance[k],
            accidents: c.accidents[k],
            cost: c.cost[k],
            failed: c.failed[k],
            aggressive_driving: c.aggressive_driving[k],
            intervention: columns::intervention(c, k).map(|v| (v, c.intervention_frame[k])),
            first_collision: first_collision(c, at, k),
            driven_distance: c.driven_distance[k],
            driven_distance_before_intervention: c.driven_distance_before_intervention[k],
            max_displacement: c.max_displacement[k],
            max_distance_to_reference: c.max_distance_to_reference[k],
            at_fault: Some(at_fault_summary(c, at, k)),
        }
    }

    fn row(&self) -> VerdictRow {
        (
            self.distance,
            self.accidents,
            self.cost,
            self.failed,
            u8::from(self.aggressive_driving),
            self.intervention.map(|(v, _)| v.as_str()),
            self.intervention.map(|(_, f)| f),
            self.first_collision.map(|(f, _)| f),
            self.first_collision.map(|(_, t)| t),
            self.driven_distance,
            self.driven_distance_before_intervention,
            self.max_displacement,
            self.max_distance_to_reference,
            self.at_fault.map(|(n, _)| u8::from(n > 0)),
            self.at_fault.map(|(n, _)| n),
            self.at_fault.map(|(_, c)| c),
        )
    }
}

/// The `verdicts` JSON of a shard: one array per combination, in index order. Numbers are
/// written in their shortest form that reads back as the same double.
pub fn verdicts_json(verdicts: impl Iterator<Item = Verdict>) -> String {
    let rows: Vec<VerdictRow> = verdicts.map(|v| v.row()).collect();
    serde_json::to_string(&rows).unwrap_or_else(|_| "[]".into())
}

/// Fills the per-combination columns of `c` (a stored `columns_pb`, which holds only the
/// steps and events) from its row's `verdicts` JSON. An `Err` says what in the JSON is wrong.
pub fn fill_from_verdicts(c: &mut pb::ShardColumns, verdicts: &str) -> Result<(), String> {
    let rows: Vec<VerdictRow<String>> =
        serde_json::from_str(verdicts).map_err(|e| e.to_string())?;
    let n = rows.len();
    c.distance = Vec::with_capacity(n);
    c.accidents = Vec::with_capacity(n);
    c.cost = Vec::with_capacity(n);
    c.failed = Vec::with_capacity(n);
    c.aggressive_driving = Vec::with_capacity(n);
    c.intervention = Vec::with_capacity(n);
    c.intervention_frame = Vec::with_capacity(n);
    c.driven_distance = Vec::with_capacity(n);
    c.driven_distance_before_intervention = Vec::with_capacity(n);
    c.max_displacement = Vec::with_capacity(n);
    c.max_distance_to_reference = Vec::with_capacity(n);
    for (k, r) in rows.into_iter().enumerate() {
        // The rest (first collision, at-fault summary) is derived from the events.
        let (
            distance,
            accidents,
            cost,
            failed,
            aggressive,
            intervention,
            intervention_frame,
            _,
            _,
            driven,
            driven_before_intervention,
            max_displacement,
            max_distance_to_reference,
            _,
            _,
            _,
        ) = r;
        let intervention = match intervention.as_deref() {
            None => pb::Validator::Unspecified,
            Some(name) => Validator::ALL
                .iter()
                .find(|v| v.as_str() == name)
                .map(|&v| pb::Validator::from(v))
                .ok_or_else(|| format!("[{k}][5]: unknown validator {name:?}"))?,
        };
        c.distance.push(distance);
        c.accidents.push(accidents);
        c.cost.push(cost);
        c.failed.push(failed);
        c.aggressive_driving.push(match aggressive {
            0 => false,
            1 => true,
            x => return Err(format!("[{k}][4]: {x} is not 0 or 1")),
        });
        c.intervention.push(intervention as i32);
        c.intervention_frame.push(intervention_frame.unwrap_or(0));
        c.driven_distance.push(driven);
        c.driven_distance_before_intervention
            .push(driven_before_intervention);
        c.max_displacement.push(max_displacement);
        c.max_distance_to_reference.push(max_distance_to_reference);
    }
    Ok(())
}

/// The critical pick's order between two (cost, index) pairs of finite costs.
fn pick_order(a: (f64, u64), b: (f64, u64)) -> Ordering {
    a.0.partial_cmp(&b.0)
        .unwrap_or(Ordering::Equal)
        .then(a.1.cmp(&b.1))
}

/// The most critical combination of checked columns starting at `start` (`None`: empty).
pub fn best_of(c: &pb::ShardColumns, start: u64) -> Option<Best> {
    let k = (0..c.cost.len())
        .min_by(|&a, &b| pick_order((c.cost[a], a as u64), (c.cost[b], b as u64)))?;
    Some(Best {
        combination: start + k as u64,
        cost: c.cost[k],
        distance: c.distance[k],
        accidents: c.accidents[k],
    })
}

impl StoredShard {
    /// Encodes checked columns of the shard starting at `start` (`at` from
    /// `columns::check`), keeping the series of the combinations `kept` asks for among those
    /// sent. `None` for a shard without combinations.
    pub fn encode(
        mut c: pb::ShardColumns,
        at: &Offsets,
        start: u64,
        kept: SeriesKept,
    ) -> Option<Self> {
        let n = c.cost.len();
        let best = best_of(&c, start)?;
        if let SeriesKept::MostCritical(k) = kept {
            let keep: std::collections::HashSet<u64> = most_critical(&c.cost, k as usize)
                .into_iter()
                .map(|i| start + i as u64)
                .collect();
            c.series.retain(|s| keep.contains(&s.index));
        }
        let verdicts = verdicts_json((0..n).map(|k| Verdict::of(&c, at, k)));
        let series = std::mem::take(&mut c.series);
        let series_pb = (!series.is_empty()).then(|| {
            pb::ShardColumns {
                series,
                ..Default::default()
            }
            .encode_to_vec()
        });
        let columns_pb = pb::ShardColumns {
            steps: c.steps,
            events: c.events.take(),
            ..Default::default()
        }
        .encode_to_vec();
        Some(StoredShard {
            combinations: n as u64,
            columns_pb,
            series_pb,
            verdicts,
            best,
        })
    }
}

impl StoredShard {
    /// Encodes a shard's results (in index order, contiguous from `start`): what tests and the
    /// conversion of older rows store.
    pub fn from_results(
        results: &[drfsearch_sim::search::CombinationResult],
        start: u64,
        kept: SeriesKept,
    ) -> Option<Self> {
        let c = columns::to_columns(results, kept);
        let want = columns::Expected {
            range: start..start + results.len() as u64,
            steps: c.steps,
        };
        let at = columns::check(&c, &want).ok()?;
        Self::encode(c, &at, start, kept)
    }
}

/// A combination's metrics as stored: the summary and, if kept, the per-frame series.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredMetrics {
    /// `Metrics` without per-frame series.
    pub summary: Vec<u8>,
    /// `Metrics` with only the per-frame series set.
    pub series: Option<Vec<u8>>,
}

impl StoredMetrics {
    /// Encodes `m`, keeping its per-frame series when `keep_series` is set.
    pub fn encode(m: &Metrics, keep_series: bool) -> Self {
        let summary = metrics_to_pb(m, Series::Omit).encode_to_vec();
        let series =
            keep_series.then(|| drfsearch_proto::convert::columns::series_only(m).encode_to_vec());
        StoredMetrics { summary, series }
    }
}

/// The wire `Metrics` of a stored row: the summary, with the series merged in when given.
pub fn decode_metrics(
    summary: &[u8],
    series: Option<&[u8]>,
) -> Result<pb::Metrics, prost::DecodeError> {
    let mut m = pb::Metrics::decode(summary)?;
    if let Some(s) = series {
        m.merge(s)?;
    }
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use drfsearch_sim::TrackId;
    use drfsearch_sim::geometry::CollisionKind;
    use drfsearch_sim::metrics::{CollisionCategory, CollisionEvent, Contact, Failure, Validator};

    fn metrics() -> Metrics {
        let n = 5;
        let mut collisions = vec![None; n];
        collisions[3] = Some(CollisionEvent {
            kind: CollisionKind::Rear,
            frame: 3,
            track_id: TrackId(17),
        });
        Metrics {
            steps: n - 1,
            collisions,
            displacement_error: vec![0.0, 0.1, 0.25, 1.5, 2.0],
            distance_to_reference: vec![0.0, 0.3, 0.7, 1.0],
            speed_difference: vec![0.0, -0.5, -1.0, -1.5, -2.0],
            failures: vec![Failure {
                validator: Validator::CollisionRear,
                frame: 3,
            }],
            intervention: Some(Failure {
                validator: Validator::CollisionRear,
                frame: 3,
            }),
            driven_distance: 12.5,
            driven_distance_before_intervention: 9.0,
            ego_risk: vec![1.0, 2.0, 3.0, 4.0, 5.0],
            aggressive_driving: true,
            contacts: vec![Contact {
                track_id: TrackId(17),
                frame: 3,
                category: CollisionCategory::StoppedEgo,
                ego_speed: 0.0,
                track_speed: 7.5,
                off_corridor: false,
            }],
        }
    }

    /// Summary + series decode to exactly the message a worker's result encodes to, and the
    /// summary alone to what `omit_series` returns.
    #[test]
    fn the_two_parts_merge_into_the_full_message() {
        let m = metrics();
        let stored = StoredMetrics::encode(&m, true);
        let full = decode_metrics(&stored.summary, stored.series.as_deref()).expect("decodes");
        assert_eq!(full, pb::Metrics::from(&m));
        let slim = decode_metrics(&stored.summary, None).expect("decodes");
        assert_eq!(slim, metrics_to_pb(&m, Series::Omit));
        assert_eq!(StoredMetrics::encode(&m, false).series, None);
        assert_eq!(StoredMetrics::encode(&m, false).summary, stored.summary);
    }

    /// Three combinations that differ in every per-combination column: with and without an
    /// intervention, collisions, contacts and failures, driving aggressively or not.
    fn shard() -> Vec<drfsearch_sim::search::CombinationResult> {
        use drfsearch_sim::search::{CombinationResult, CostTerms};
        (0..3u64)
            .map(|i| {
                let mut m = metrics();
                if i == 1 {
                    m.collisions = vec![None; 5];
                    m.failures.clear();
                    m.intervention = None;
                    m.contacts.clear();
                    m.aggressive_driving = false;
                }
                m.driven_distance += 0.1 * i as f64;
                let terms = CostTerms {
                    distance: 7.25 + i as f64 / 3.0,
                    accidents: u32::from(i != 1),
                };
                CombinationResult {
                    index: 40 + i,
                    terms,
                    cost: terms.distance - 1e3 * f64::from(terms.accidents),
                    metrics: m,
                }
            })
            .collect()
    }

    /// A stored row holds each value once: `columns_pb` only the steps and the events (the
    /// per-combination columns are in `verdicts`), and the three columns read back as the
    /// columns the worker sent, bit for bit.
    #[test]
    fn a_row_stores_each_value_once_and_reads_back_the_columns_sent() {
        let results = shard();
        let sent = columns::to_columns(&results, SeriesKept::All);
        let stored = StoredShard::from_results(&results, 40, SeriesKept::All).expect("a shard");
        let columns = pb::ShardColumns::decode(stored.columns_pb.as_slice()).expect("decodes");
        assert_eq!(
            columns,
            pb::ShardColumns {
                steps: sent.steps,
                events: sent.events.clone(),
                ..Default::default()
            },
            "columns_pb holds only what the verdicts JSON does not"
        );
        let mut read = columns;
        fill_from_verdicts(&mut read, &stored.verdicts).expect("the JSON reads");
        read.merge(stored.series_pb.as_deref().expect("series kept"))
            .expect("series decode");
        assert_eq!(read, sent);
        let bits = |c: &pb::ShardColumns| {
            [
                &c.distance,
                &c.cost,
                &c.driven_distance,
                &c.max_displacement,
            ]
            .map(|xs| xs.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
        };
        assert_eq!(bits(&read), bits(&sent));
        assert!(
            read.intervention
                .contains(&(pb::Validator::Unspecified as i32))
                && read
                    .intervention
                    .iter()
                    .any(|&v| v != pb::Validator::Unspecified as i32),
            "the shard has combinations with and without an intervention"
        );
    }

    /// A `verdicts` JSON that does not read as the columns is an error naming what is wrong.
    #[test]
    fn a_bad_verdicts_json_is_an_error_not_a_panic() {
        let stored =
            StoredShard::from_results(&shard(), 40, SeriesKept::MostCritical(0)).expect("a shard");
        let fill = |json: &str| fill_from_verdicts(&mut pb::ShardColumns::default(), json);
        assert!(fill(&stored.verdicts).is_ok());
        for bad in [
            "not json",
            "[[1.0, 2]]",
            "{}",
            &stored
                .verdicts
                .replacen("\"collision_rear\"", "\"no_such\"", 1),
        ] {
            assert!(fill(bad).is_err(), "{bad} read as columns");
        }
        let flag = stored.verdicts.replacen(",1,\"", ",7,\"", 1);
        assert_ne!(
            flag, stored.verdicts,
            "the JSON has an aggressive flag before a validator"
        );
        let e = fill(&flag).expect_err("an aggressive flag of 7");
        assert!(e.contains("[0][4]"), "{e}");
    }

    #[test]
    fn a_corrupt_blob_is_an_error_not_a_panic() {
        assert!(decode_metrics(&[0xff, 0xff, 0xff], None).is_err());
    }
}
