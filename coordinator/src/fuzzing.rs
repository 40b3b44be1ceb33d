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
use crate::service::work::{cached_scenes, decode_results};
use crate::submit::{idempotency_key, prepare, request_hash};

fn checked_error(e: Error) {
    if let Error::InvalidArgument(v) = &e {
        assert!(!v.is_empty(), "InvalidArgument without violations");
    }
    let _ = e.to_string();
    let _ = tonic::Status::from(e);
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
                let wire = pb::Scenario::decode(&s.scenario_pb[..]).expect("stored window decodes");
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

/// CompleteShard's results (checked to cover `0..n` for the `n` results given, and once for
/// `1..n+1`) and PollWork's cached scenes.
pub fn worker_reports(data: &[u8]) {
    if let Ok(res) = pb::ShardResults::decode(data) {
        let n = res.results.len() as u64;
        for (start, end) in [(0, n), (1, n + 1)] {
            match decode_results(&res, start, end) {
                Ok(decoded) => {
                    let mut idx: Vec<u64> = decoded.iter().map(|d| d.index).collect();
                    idx.sort_unstable();
                    assert!(idx.into_iter().eq(start..end), "indices {start}..{end}");
                }
                Err(e) => checked_error(e),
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
