//! How the store encodes what it keeps as BLOBs: the prost encoding of the `drfsearch.v1`
//! messages, the versioned wire contract, instead of the serde form of Rust structs (renaming
//! a field of a `sim` type made every stored row unreadable; protobuf field numbers do not
//! change).
//!
//! - A scenario window is the `Scenario` message that leases carry.
//! - A batch's settings are the `SearchSettings` message GetBatch returns (every field
//!   explicit, from `From<&BatchSettings>`).
//! - A combination's metrics are stored in two parts: `metrics_pb`, the `Metrics` message
//!   without its per-frame series (verdicts, collisions, failures, distances; what
//!   `GetSceneResults { omit_series }` returns), and `series_pb`, a `Metrics` message holding
//!   only the four per-frame series, or NULL where the batch's `keep_series` setting dropped
//!   them. Protobuf merges concatenated messages field by field (repeated fields append,
//!   absent scalars stay), so decoding `metrics_pb` and merging `series_pb` into it gives the
//!   full message, equal to what the worker's results encode to; dropping the series is a
//!   plain `UPDATE ... SET series_pb = NULL`, with no decoding.

use drfsearch_proto::convert::results::{Series, metrics_to_pb};
use drfsearch_proto::v1 as pb;
use drfsearch_sim::metrics::Metrics;
use prost::Message;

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

    #[test]
    fn a_corrupt_blob_is_an_error_not_a_panic() {
        assert!(decode_metrics(&[0xff, 0xff, 0xff], None).is_err());
    }
}
