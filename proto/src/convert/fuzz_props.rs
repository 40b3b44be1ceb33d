//! The cargo-fuzz properties of the wire conversions (`crate::fuzzing`, run for minutes by the
//! `wire_convert` target of `fuzz/`) with a bounded number of proptest cases, so that every
//! `cargo test` checks them too: valid encodings broken by a few byte edits, and arbitrary
//! bytes. Below them, the inputs the fuzz target found crashing, as regression tests.

use drfsearch_sim::fuzzing::mutate;
use proptest::prelude::*;

use crate::fuzzing::{self, seed_messages};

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

proptest! {
    #![proptest_config(config())]

    #[test]
    fn wire_conversions_never_panic(
        seed in any::<prop::sample::Index>(),
        e in edits(),
        raw in prop::collection::vec(any::<u8>(), 0..96),
    ) {
        let seeds = seed_messages();
        fuzzing::wire(&mutate(seed.get::<Vec<u8>>(&seeds), &e));
        fuzzing::wire(&raw);
    }
}

#[test]
fn seed_messages_convert() {
    use crate::v1 as pb;
    use drfsearch_sim::drf::DrfParams;
    use drfsearch_sim::metrics::MetricsConfig;
    use drfsearch_sim::scenario::Scenario;
    use drfsearch_sim::search::CombinationResult;
    use prost::Message;
    let seeds = seed_messages();
    // Each seed converts as the message it was made as, so the round trips of the
    // properties run on valid values (a seed that only fails to decode checks nothing).
    let scenario = pb::Scenario::decode(seeds[0].as_slice()).expect("seed 0 is a Scenario");
    Scenario::try_from(&scenario).expect("the seed scenario converts");
    let result = pb::CombinationResult::decode(seeds[1].as_slice()).expect("seed 1 decodes");
    CombinationResult::try_from(&result).expect("the seed result converts");
    let results = pb::ShardResults::decode(seeds[2].as_slice()).expect("seed 2 decodes");
    assert_eq!(results.results.len(), 2);
    for r in &results.results {
        CombinationResult::try_from(r).expect("each seed shard result converts");
    }
    let params = pb::DrfParams::decode(seeds[3].as_slice()).expect("seed 3 decodes");
    DrfParams::try_from(&params).expect("the seed DRF parameters convert");
    let metrics = pb::MetricsConfig::decode(seeds[4].as_slice()).expect("seed 4 decodes");
    MetricsConfig::try_from(&metrics).expect("the seed thresholds convert");
    // The request seeds (the other crates' fuzz targets start from them: the coordinator's
    // `the_seed_request_is_valid` and the worker's `the_lease_seed_is_a_valid_lease` check them
    // whole): every part this crate converts does.
    let settings = pb::SearchSettings::decode(seeds[5].as_slice()).expect("seed 5 decodes");
    MetricsConfig::try_from(settings.metrics.as_ref().expect("seed 5 has thresholds"))
        .expect("the seed settings' thresholds convert");
    let submit = pb::SubmitBatchRequest::decode(seeds[6].as_slice()).expect("seed 6 decodes");
    let Some(pb::scene_input::Source::Inline(inline)) = &submit.scenes[0].source else {
        panic!("seed 6 submits an inline scene");
    };
    Scenario::try_from(inline).expect("the seed submission's scene converts");
    let lease = pb::ShardLease::decode(seeds[7].as_slice()).expect("seed 7 decodes");
    let window = pb::Scenario::decode(lease.scenario.clone().expect("seed 7 has a window"))
        .expect("the seed lease's window decodes");
    Scenario::try_from(&window).expect("the seed lease's window converts");
    for p in [&lease.aggressive, &lease.cautious] {
        DrfParams::try_from(p.as_ref().expect("seed 7 has both behaviours"))
            .expect("the seed lease's behaviours convert");
    }
    MetricsConfig::try_from(lease.metrics.as_ref().expect("seed 7 has thresholds"))
        .expect("the seed lease's thresholds convert");
    let poll = pb::PollWorkRequest::decode(seeds[8].as_slice()).expect("seed 8 decodes");
    assert_eq!(poll.cached_scenes.len(), 1, "seed 8 is the poll");
    let columns = pb::ShardResults::decode(seeds[9].as_slice())
        .expect("seed 9 decodes")
        .columns
        .expect("seed 9 is a shard's columns");
    let want = crate::convert::columns::Expected {
        range: 0..2,
        steps: 10,
    };
    crate::convert::columns::check(&columns, &want).expect("the seed columns check");
    assert_eq!(
        seeds.len(),
        10,
        "a new seed needs its conversion checked here"
    );
    for (i, s) in seeds.iter().enumerate() {
        assert!(!s.is_empty(), "seed {i} is empty");
        fuzzing::wire(s);
    }
}

/// Writes the seed messages under `$DRFSEARCH_FUZZ_CORPUS/wire_convert/`; ignored in normal
/// runs (see docs/DEVELOPING.md, Fuzzing).
#[test]
#[ignore = "writes the fuzz seed corpus; run on demand"]
fn write_fuzz_seed_corpus() {
    let named = seed_messages()
        .into_iter()
        .enumerate()
        .map(|(i, s)| (format!("seed-wire-{i}"), s));
    drfsearch_sim::fuzzing::write_seed_corpus("wire_convert", named)
        .expect("writing the seed corpus");
}

/// Found while writing the `wire_convert` target (before its runs): metrics claiming
/// `u32::MAX` steps made `Metrics::try_from` allocate one collision slot per step (about
/// 128 GiB) for a message of a dozen bytes. Now refused, naming the field, above
/// [`crate::MAX_STEPS`].
#[test]
fn metrics_with_billions_of_steps_are_refused_before_allocating() {
    use crate::v1 as pb;
    use drfsearch_sim::search::CombinationResult;
    use prost::Message;
    let wire = pb::CombinationResult {
        terms: Some(pb::CostTerms::default()),
        metrics: Some(pb::Metrics {
            steps: u32::MAX,
            ..Default::default()
        }),
        ..Default::default()
    };
    let bytes = wire.encode_to_vec();
    assert!(bytes.len() < 16, "{} bytes", bytes.len());
    fuzzing::wire(&bytes);
    let err = CombinationResult::try_from(&wire).expect_err("too many steps");
    assert_eq!(err.0[0].field, "metrics.steps", "{err}");
    let ok = pb::Metrics {
        steps: crate::MAX_STEPS,
        ..Default::default()
    };
    assert!(drfsearch_sim::metrics::Metrics::try_from(&ok).is_ok());
}
