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
