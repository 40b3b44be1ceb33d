//! The cargo-fuzz properties of the worker (`crate::fuzzing`, run for minutes by the
//! `checkpoint_manifest` and `wire_convert` targets of `fuzz/`) with a bounded number of
//! proptest cases, so that every `cargo test` checks them too: a real checkpoint and valid
//! leases broken by a few byte edits, and arbitrary bytes. Below them, the inputs the fuzz
//! targets found crashing, as regression tests.

use std::path::Path;

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use drfsearch_proto::fuzzing::seed_messages;
use drfsearch_sim::fuzzing::mutate;
use proptest::prelude::*;

use crate::fuzzing;
use crate::policy::checkpoint::{self, MANIFEST_FILE, SaveInfo, WEIGHTS_FILE};
use crate::policy::{HeadKind, ModelConfig, Preset, UrbanDriver, params};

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

/// A tiny valid architecture, so that its checkpoint is a few kilobytes.
fn tiny_model() -> ModelConfig {
    ModelConfig {
        d_model: 4,
        subgraph_layers: 1,
        heads: 2,
        mlp_hidden: 8,
        ..ModelConfig::preset(Preset::Small, HeadKind::Spline)
    }
}

/// `manifest.json`, a NUL byte and `weights.safetensors` of a freshly initialised tiny model
/// saved as a checkpoint: the input format of [`fuzzing::policy_load`].
fn checkpoint_seed() -> Vec<u8> {
    let tmp = tempfile::tempdir().expect("tmp");
    let cfg = tiny_model();
    let varmap = VarMap::new();
    UrbanDriver::new(
        &cfg,
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
    )
    .expect("model");
    let info = SaveInfo {
        model: &cfg,
        training: None,
        iteration: 0,
        datasets: &[],
        parent: None,
        round: None,
    };
    checkpoint::save(tmp.path(), &params::named_tensors(&varmap), None, &info).expect("save");
    let read = |name: &str| std::fs::read(tmp.path().join(name)).expect("read");
    let mut seed = read(MANIFEST_FILE);
    seed.push(0);
    seed.extend(read(WEIGHTS_FILE));
    seed
}

#[test]
fn the_checkpoint_seed_loads() {
    let seed = checkpoint_seed();
    let split = seed.iter().position(|b| *b == 0).expect("separator");
    let path = Path::new(MANIFEST_FILE);
    let m = checkpoint::parse_manifest(path, &seed[..split]).expect("manifest");
    checkpoint::check_manifest(path, &m, Some(&tiny_model())).expect("checks");
    fuzzing::policy_load(&seed);
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn checkpoint_manifests_never_panic(e in edits()) {
        fuzzing::policy_load(&mutate(&checkpoint_seed(), &e));
    }

    #[test]
    fn manifest_text_never_panics(raw in prop::collection::vec(any::<u8>(), 0..64)) {
        fuzzing::manifest(&raw);
    }

    #[test]
    fn leases_never_panic(
        seed in any::<prop::sample::Index>(),
        e in edits(),
        raw in prop::collection::vec(any::<u8>(), 0..96),
    ) {
        let seeds = seed_messages();
        fuzzing::lease(&mutate(seed.get::<Vec<u8>>(&seeds), &e));
        fuzzing::lease(&raw);
    }
}

/// Writes seed inputs under `$DRFSEARCH_FUZZ_CORPUS/<target>/`; ignored in normal runs (see
/// docs/DEVELOPING.md, Fuzzing).
#[test]
#[ignore = "writes the fuzz seed corpus; run on demand"]
fn write_fuzz_seed_corpus() {
    let seed = checkpoint_seed();
    let split = seed.iter().position(|b| *b == 0).expect("separator");
    let seeds = [
        ("seed-checkpoint".to_string(), seed.clone()),
        ("seed-manifest".to_string(), seed[..split].to_vec()),
    ];
    drfsearch_sim::fuzzing::write_seed_corpus("checkpoint_manifest", seeds)
        .expect("writing the seed corpus");
}

/// Found while writing the `checkpoint_manifest` target (before its runs): a manifest whose
/// `d_model` is 2^33 overflowed the parameter count (`d_model^2`) in the checks before the
/// weights are read (a panic in debug builds, a wrapped count in release). Now the
/// architecture is refused, naming the field.
#[test]
fn manifests_whose_parameter_count_overflows_are_refused() {
    let seed = checkpoint_seed();
    let split = seed.iter().position(|b| *b == 0).expect("separator");
    let mut json: serde_json::Value = serde_json::from_slice(&seed[..split]).expect("json");
    json["model"]["d_model"] = serde_json::json!(1u64 << 33);
    json["model"]["heads"] = serde_json::json!(2);
    let text = serde_json::to_vec(&json).expect("json");
    fuzzing::manifest(&text);
    let path = Path::new(MANIFEST_FILE);
    let m = checkpoint::parse_manifest(path, &text).expect("parses");
    let err = checkpoint::check_manifest(path, &m, None).expect_err("refused");
    assert!(err.to_string().contains("d_model"), "{err}");
    assert_eq!(m.model.num_parameters(), usize::MAX);
}
