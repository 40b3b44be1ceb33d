//! Properties of the coordinator's request validation on arbitrary bytes, shared by the
//! cargo-fuzz target `wire_convert` (`fuzz/`, nightly) and the bounded proptest tests of this
//! crate (`tests/fuzz_props.rs`), so both check the same thing.
//!
//! The bytes are decoded (prost) as each request the coordinator validates without its store:
//! SubmitBatch (with no dataset roots, so dataset references are refused and nothing is read),
//! CompleteShard's results and PollWork's cached scenes, plus every id parser on the bytes as
//! text. Validation returns the request's domain value or an error naming the fields, never
//! panics; what it accepts is consistent (stored scenarios decode, combinations are sorted and
//! below 2^agents, parsed ids print back to themselves).
//!
//! Not a public API: hidden from the docs, only for `fuzz/` and tests.

use drfsearch_proto::v1 as pb;
use drfsearch_sim::scenario::Scenario;
use prost::Message;

use crate::config::Config;
use crate::error::Error;
use crate::ids::{BatchId, JobId, PolicyVersion, RoundId, SceneId, ShardId, WorkerId};
use drfsearch_proto::convert::columns::SeriesKept;

use crate::service::work::{ResultChecks, cached_scenes, decode_results, encode_results};
use crate::submit::{idempotency_key, prepare, request_hash};

fn checked_error(e: Error) {
    if let Error::InvalidArgument(v) = &e {
        assert!(!v.is_empty(), "InvalidArgument without violations");
        assert!(
            v.0.len() <= drfsearch_proto::convert::MAX_VIOLATIONS,
            "{} violations kept",
            v.0.len()
        );
    }
    let _ = e.to_string();
    let s = tonic::Status::from(e);
    // What reaches the client is small whatever the input: one HTTP/2 trailer.
    assert!(
        s.message().len() <= crate::error::MAX_STATUS_MESSAGE_BYTES,
        "a {}-byte status message",
        s.message().len()
    );
    assert!(
        s.details().len()
            <= crate::error::MAX_STATUS_DETAILS_BYTES
                + crate::error::MAX_STATUS_MESSAGE_BYTES
                + 128,
        "{} bytes of status details",
        s.details().len()
    );
}

/// Measures the peak heap growth (bytes) while a closure runs: the fuzz target's counting
/// allocator, or nothing (`|f| { f(); 0 }`) where none is installed.
pub type PeakBytes<'a> = &'a dyn Fn(&mut dyn FnMut()) -> usize;

/// Heap the coordinator's validation may use per byte of request, on top of a constant: the
/// decoded domain values of what is valid (a few times their wire size) and the stored
/// encodings. What is invalid costs its first violations and a count.
pub const VALIDATION_BYTES_PER_INPUT_BYTE: usize = 16;

/// The constant part of [`VALIDATION_BYTES_PER_INPUT_BYTE`]'s bound.
pub const VALIDATION_BYTES_BASE: usize = 4 << 20;

/// SubmitBatch and CompleteShard validation on the bytes decoded as each request, with the
/// heap they use bounded by the input's size (`peak` measures it; see [`PeakBytes`]) and the
/// error they return bounded whatever the input ([`checked_error`]).
pub fn bounded_validation(data: &[u8], peak: PeakBytes<'_>) {
    let bound = VALIDATION_BYTES_BASE + VALIDATION_BYTES_PER_INPUT_BYTE * data.len();
    if let Ok(req) = pb::SubmitBatchRequest::decode(data) {
        let used = peak(&mut || match prepare(&req, &Config::default(), &[]) {
            Ok(_) => {}
            Err(e) => checked_error(e),
        });
        assert!(
            used <= bound,
            "SubmitBatch validation used {used} bytes for {} input bytes",
            data.len()
        );
    }
    if let Ok(req) = pb::CompleteShardRequest::decode(data)
        && let Some(pb::complete_shard_request::Outcome::Results(res)) = &req.outcome
    {
        let n = res.results.len() as u64;
        let checks = ResultChecks {
            steps: res
                .results
                .first()
                .and_then(|r| r.metrics.as_ref())
                .map_or(0, |m| m.steps),
            weights: Default::default(),
        };
        let used = peak(&mut || match decode_results(res, 0, n, &checks) {
            Ok(_) => {}
            Err(e) => checked_error(e),
        });
        assert!(
            used <= bound,
            "CompleteShard validation used {used} bytes for {} input bytes",
            data.len()
        );
    }
}

/// SubmitBatch validation ([`prepare`] with the default configuration and no dataset roots).
pub fn submit_batch(data: &[u8]) {
    let Ok(req) = pb::SubmitBatchRequest::decode(data) else {
        return;
    };
    let _ = request_hash(&req);
    let _ = idempotency_key(&req);
    match prepare(&req, &Config::default(), &[]) {
        Ok(batch) => {
            assert_eq!(batch.scenes.len(), req.scenes.len(), "every scene is kept");
            for s in &batch.scenes {
                let crate::store::batches::StoredWindow::Bytes(bytes) = &s.window else {
                    panic!("without dataset roots every window is sent inline, and kept");
                };
                let wire = pb::Scenario::decode(&bytes[..]).expect("stored window decodes");
                Scenario::try_from(&wire).expect("stored window converts");
                if let Some(list) = &s.combinations {
                    assert!(list.windows(2).all(|w| w[0] < w[1]), "sorted, distinct");
                    let m = s.agents.len();
                    assert!(list.iter().all(|c| m < 64 && *c < 1u64 << m), "below 2^m");
                }
                if s.log_replay {
                    assert!(s.agents.is_empty(), "a log-replay scene has no DRF agents");
                }
            }
        }
        Err(e) => checked_error(e),
    }
}

/// CompleteShard's results, as one message per combination or as columns (checked to cover
/// `0..n` for the `n` combinations given, and once for `1..n+1`, then encoded for storage as a
/// report is), and PollWork's cached scenes.
pub fn worker_reports(data: &[u8]) {
    if let Ok(res) = pb::ShardResults::decode(data) {
        let n = res
            .columns
            .as_ref()
            .map_or(res.results.len(), |c| c.cost.len()) as u64;
        // The batch's steps as the first result or the columns state them (so the checks
        // after decoding run too), under the default weights.
        let steps = match &res.columns {
            Some(c) => c.steps,
            None => res
                .results
                .first()
                .and_then(|r| r.metrics.as_ref())
                .map_or(0, |m| m.steps),
        };
        let checks = ResultChecks {
            steps,
            weights: Default::default(),
        };
        for (start, end) in [(0, n), (1, n + 1)] {
            if res.columns.is_none() {
                match decode_results(&res, start, end, &checks) {
                    Ok(decoded) => {
                        let mut idx: Vec<u64> = decoded.iter().map(|d| d.index).collect();
                        idx.sort_unstable();
                        assert!(idx.into_iter().eq(start..end), "indices {start}..{end}");
                    }
                    Err(e) => checked_error(e),
                }
            }
            for kept in [SeriesKept::All, SeriesKept::MostCritical(1)] {
                match encode_results(res.clone(), start, end, &checks, kept) {
                    Ok(stored) => assert_eq!(stored.combinations, end - start, "{start}..{end}"),
                    Err(e) => checked_error(e),
                }
            }
        }
    }
    if let Ok(poll) = pb::PollWorkRequest::decode(data) {
        match cached_scenes(&poll.cached_scenes) {
            Ok(set) => assert!(set.len() <= poll.cached_scenes.len()),
            Err(e) => checked_error(e),
        }
    }
}

/// Every id parser on the bytes as text: an id that parses prints to text that parses to it.
pub fn ids(data: &[u8]) {
    let s = String::from_utf8_lossy(data);
    macro_rules! round_trip {
        ($($t:ty),*) => {$(
            match <$t>::parse(&s) {
                Ok(id) => assert_eq!(<$t>::parse(&id.to_string()).ok(), Some(id)),
                Err(e) => {
                    let _ = e.to_string();
                }
            }
        )*};
    }
    round_trip!(
        BatchId,
        WorkerId,
        JobId,
        RoundId,
        SceneId,
        ShardId,
        PolicyVersion
    );
}

/// Every request validation of this crate on the same bytes.
pub fn requests(data: &[u8]) {
    submit_batch(data);
    worker_reports(data);
    ids(data);
}
