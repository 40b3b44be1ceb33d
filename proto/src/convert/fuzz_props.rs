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
    // The seeds are valid, so the round trips of the properties run on them.
    for s in seed_messages() {
        fuzzing::wire(&s);
    }
}

/// Writes the seed messages under `$DRFSEARCH_FUZZ_CORPUS/wire_convert/`; ignored in normal
/// runs (see README.md, Fuzzing).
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
