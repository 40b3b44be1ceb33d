//! The cargo-fuzz properties of the coordinator's request validation (`crate::fuzzing`, run
//! for minutes by the `wire_convert` target of `fuzz/`) with a bounded number of proptest
//! cases, so that every `cargo test` checks them too: valid requests broken by a few byte
//! edits, arbitrary bytes and arbitrary id text. Below them, the inputs the fuzz target found
//! crashing, as regression tests.

use drfsearch_proto::fuzzing::seed_messages;
use drfsearch_sim::fuzzing::mutate;
use proptest::prelude::*;

use crate::fuzzing;

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: 256,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

fn edits() -> impl Strategy<Value = Vec<(u8, usize, u8)>> {
    prop::collection::vec(any::<(u8, usize, u8)>(), 0..8)
}

#[test]
fn the_seed_request_is_valid() {
    use drfsearch_proto::v1 as pb;
    use prost::Message;
    let submit = seed_messages()
        .into_iter()
        .find_map(|s| {
            pb::SubmitBatchRequest::decode(&s[..])
                .ok()
                .filter(|r| !r.scenes.is_empty() && r.settings.is_some())
        })
        .expect("a SubmitBatch seed");
    let batch = crate::submit::prepare(&submit, &crate::Config::default(), &[]).expect("valid");
    assert_eq!(batch.scenes[0].combinations, Some(vec![0, 3]));
}

#[test]
fn the_seed_columns_are_a_valid_report() {
    use drfsearch_proto::convert::columns::SeriesKept;
    use drfsearch_proto::v1 as pb;
    use prost::Message;
    let res = seed_messages()
        .into_iter()
        .find_map(|s| {
            pb::ShardResults::decode(&s[..])
                .ok()
                .filter(|r| r.columns.is_some())
        })
        .expect("a ShardResults seed with columns");
    let checks = crate::service::work::ResultChecks {
        steps: 10,
        weights: Default::default(),
    };
    let stored = crate::service::work::encode_results(res, 0, 2, &checks, SeriesKept::All)
        .expect("the seed columns are a valid report of 0..2");
    assert_eq!(stored.combinations, 2);
    assert!(stored.series_pb.is_some());
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn request_validation_never_panics(
        seed in any::<prop::sample::Index>(),
        e in edits(),
        raw in prop::collection::vec(any::<u8>(), 0..96),
    ) {
        let seeds = seed_messages();
        fuzzing::requests(&mutate(seed.get::<Vec<u8>>(&seeds), &e));
        fuzzing::requests(&raw);
    }

    #[test]
    fn ids_round_trip(text in "[0-9a-fA-F-]{0,40}|\\PC{0,40}") {
        fuzzing::ids(text.as_bytes());
    }
}

/// Found while writing the `wire_convert` target: CompleteShard's results were all decoded
/// before their count was checked, and each result's metrics allocate per step, so one small
/// message of many results could make the coordinator allocate without bound. Now the count is
/// checked first.
#[test]
fn shard_results_are_counted_before_they_are_decoded() {
    use drfsearch_proto::v1 as pb;
    let one = pb::CombinationResult {
        terms: Some(pb::CostTerms::default()),
        metrics: Some(pb::Metrics {
            steps: drfsearch_proto::MAX_STEPS,
            ..Default::default()
        }),
        ..Default::default()
    };
    let res = pb::ShardResults {
        results: vec![one; 1000],
        ..Default::default()
    };
    let checks = crate::service::work::ResultChecks {
        steps: 40,
        weights: Default::default(),
    };
    let err = crate::service::work::decode_results(&res, 0, 2, &checks).expect_err("count");
    assert!(err.to_string().contains("0..2"), "{err}");
}

/// A frame of many empty agents (two bytes each on the wire, two violations each): the
/// validation's error stays small ([`fuzzing::bounded_validation`] without an allocator; the
/// `request_bounds` fuzz target measures its heap too).
#[test]
fn a_frame_of_many_empty_agents_makes_a_small_error() {
    use drfsearch_proto::v1 as pb;
    use prost::Message;
    let submit = seed_messages()
        .into_iter()
        .find_map(|s| {
            pb::SubmitBatchRequest::decode(&s[..])
                .ok()
                .filter(|r| !r.scenes.is_empty() && r.settings.is_some())
        })
        .expect("a SubmitBatch seed");
    let mut hostile = submit.clone();
    if let Some(pb::scene_input::Source::Inline(sc)) = &mut hostile.scenes[0].source {
        sc.frames[0]
            .agents
            .extend(std::iter::repeat_n(pb::AgentState::default(), 200_000));
    }
    fuzzing::bounded_validation(&hostile.encode_to_vec(), &|f| {
        f();
        0
    });
}

proptest! {
    #![proptest_config(config())]

    /// The seed requests with a few byte edits: errors stay bounded (the twin of the
    /// `request_bounds` fuzz target, which also bounds the heap used per input byte).
    #[test]
    fn validation_errors_are_bounded(e in edits()) {
        for seed in seed_messages() {
            fuzzing::bounded_validation(&mutate(&seed, &e), &|f| {
                f();
                0
            });
        }
    }
}
