//! The search against IL egos: exact state sharing changes no bit of any result (both presets,
//! the real sample and synthetic windows, one and two threads), and a regression pin of the
//! forward pass: SHA-256 of seeded `small` and `urban-driver` outputs on fixed inputs, computed
//! with this candle and gemm version on the CPU named at [`AVX2_REGRESSION_PIN`]. The fused
//! kernels reduce over a fixed number of lanes and every GEMM is at most 512 deep (one fused
//! multiply-add chain per output, whatever the vector width), so an AVX-512 machine should print
//! the same hashes; that is the design's claim, not yet checked on a second CPU kind, so the
//! constants are named for the one they were computed on. A mismatch on another CPU kind means
//! the claim fails there (the kernels are what must be fixed); a mismatch here after a
//! dependency update means the update changed the forward pass's bits.

use std::sync::OnceLock;

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use drfsearch_sim::rollout::{EgoPolicy, Sharing};
use drfsearch_sim::scenario::{Scenario, ScenarioConfig};
use drfsearch_sim::scene::Scene;
use drfsearch_sim::search::{SearchConfig, SearchOutcome, SelectionConfig, exhaustive_profiled};
use drfsearch_sim::synth::{SynthConfig, generate_scene};
use drfsearch_sim::zarr::ZarrDataset;
use drfsearch_worker::policy::features::FeatureBatch;
use drfsearch_worker::policy::train::windows_from_scene;
use drfsearch_worker::policy::{
    FoldedWeights, HeadKind, IlPolicy, InferenceOptions, Mode, ModelConfig, Preset, TrainConfig,
    UrbanDriver, params, probe,
};
use sha2::{Digest, Sha256};

fn sample_scene() -> &'static Scene {
    static SCENE: OnceLock<Scene> = OnceLock::new();
    SCENE.get_or_init(|| {
        let path = drfsearch_sim::testdata::require_lyft_sample();
        ZarrDataset::open(&path)
            .and_then(|d| d.load_scene(0))
            .unwrap_or_else(|e| panic!("cannot read the Lyft sample at {}: {e}", path.display()))
    })
}

fn seeded(preset: Preset, seed: u64) -> UrbanDriver {
    let cfg = ModelConfig::preset(preset, HeadKind::Spline);
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = UrbanDriver::new(&cfg, vb).expect("model");
    params::init_deterministic(&varmap, seed).expect("init");
    model
}

fn policy(preset: Preset, seed: u64, threads: usize) -> IlPolicy {
    let opts = InferenceOptions {
        threads,
        ..InferenceOptions::default()
    };
    IlPolicy::from_model(seeded(preset, seed), &opts).expect("policy")
}

fn window(scene: &Scene, start_frame: usize, steps: usize) -> Scenario {
    Scenario::from_scene(
        scene,
        &ScenarioConfig {
            start_frame,
            steps,
            ..ScenarioConfig::default()
        },
    )
    .expect("window")
}

fn config(agents: usize, batch: usize, sharing: Sharing) -> SearchConfig {
    SearchConfig {
        selection: SelectionConfig {
            agents,
            radius: 80.0,
            allow_fewer: true,
            ..SelectionConfig::default()
        },
        batch,
        sharing,
        ..SearchConfig::default()
    }
}

/// `Debug` prints every float in its shortest round-trip form: equal strings, equal bits.
fn bits(o: &SearchOutcome) -> String {
    format!("{o:?}")
}

/// Searches with sharing off on one thread and on with one and two threads; all three must be
/// the same bits. Returns (worlds stepped with sharing, combination steps).
fn same_bits_shared(sc: &Scenario, ego: &dyn EgoPolicy, agents: usize, batch: usize) -> (u64, u64) {
    let (plain, off) =
        exhaustive_profiled(sc, ego, &config(agents, batch, Sharing::Off), 1).expect("plain");
    let (one, on) =
        exhaustive_profiled(sc, ego, &config(agents, batch, Sharing::Exact), 1).expect("shared");
    let (two, _) =
        exhaustive_profiled(sc, ego, &config(agents, batch, Sharing::Exact), 2).expect("2 threads");
    let what = format!("{} window {}", ego.name(), sc.start_frame);
    assert_eq!(bits(&plain), bits(&one), "{what}: sharing changed a result");
    assert_eq!(
        bits(&one),
        bits(&two),
        "{what}: two threads changed a result"
    );
    assert_eq!(off.unroll.worlds_stepped, off.unroll.instance_steps);
    assert_eq!(on.unroll.instance_steps, off.unroll.instance_steps);
    (on.unroll.worlds_stepped, on.unroll.instance_steps)
}

#[test]
fn il_searches_of_the_sample_are_the_same_bits_with_shared_worlds() {
    let sc = window(sample_scene(), 100, 20);
    for preset in [Preset::Small, Preset::UrbanDriver] {
        let ego = policy(preset, 7, 1);
        let (stepped, total) = same_bits_shared(&sc, &ego, 5, 32);
        assert!(
            stepped < total / 2,
            "{preset:?}: {stepped} of {total} worlds"
        );
    }
}

#[test]
fn il_searches_of_synthetic_windows_are_the_same_bits_with_shared_worlds() {
    let synth = SynthConfig {
        num_scenes: 3,
        seed: 5,
        frames_per_scene: 80,
        ..SynthConfig::default()
    };
    let ego = policy(Preset::Small, 11, 1);
    let (mut stepped, mut total) = (0, 0);
    for index in 0..3 {
        let c = generate_scene(&synth, index).expect("synth");
        let scene =
            Scene::from_records(index, &c.scenes[0], &c.frames, &c.agents, 0).expect("scene");
        for start in [5, 35] {
            // 5 does not divide 2^4: worlds are shared within batches, never across.
            let (s, t) = same_bits_shared(&window(&scene, start, 25), &ego, 4, 5);
            stepped += s;
            total += t;
        }
    }
    assert!(stepped < total, "no world shared: {stepped} of {total}");
}

/// The inputs of the pinned hashes: every 40th training window of the sample at step 2 (ego
/// and traffic replaying the log until then).
fn pinned_inputs() -> Vec<Scenario> {
    windows_from_scene(sample_scene(), &TrainConfig::default(), 40)
}

fn sha_of(values: &[f32]) -> String {
    let mut h = Sha256::new();
    for v in values {
        h.update(v.to_bits().to_le_bytes());
    }
    hex::encode(h.finalize())
}

/// (preset, folded inference, training forward) SHA-256 of the outputs' f32 bits, computed on
/// an AMD EPYC (AVX2, no AVX-512) and pinned.
const AVX2_REGRESSION_PIN: [(Preset, &str, &str); 2] = [
    (
        Preset::Small,
        "86f076b6bb2da2ecfb3d9fcf6703602e60a91b393a56a531e39b0caf9de50636",
        "674bee30e29303f27fab22db6b55ad2010319ca1ce00772145fe50700bdd9955",
    ),
    (
        Preset::UrbanDriver,
        "3981455a2426e1fb1aaa16c0f6fa39da284349bb95c17edad0cc37a05739110b",
        "cc8ccb107fbd2bb82b7a34e4a465510e7e886796a975043d8586ac4279be49d2",
    ),
];

#[test]
fn seeded_forward_passes_match_the_avx2_regression_pin() {
    let ws = pinned_inputs();
    assert!(ws.len() >= 4, "only {} windows", ws.len());
    let mut got = Vec::new();
    for (preset, folded_sha, plain_sha) in AVX2_REGRESSION_PIN {
        let model = seeded(preset, 7);
        let folded = FoldedWeights::new(&model).expect("fold");
        let (fast, plain) = probe::with_views(&ws, 2, |views| {
            let inputs = FeatureBatch::new(model.config().features)
                .pack_views(views, &Device::Cpu)
                .expect("pack");
            let fast: Vec<f32> = model
                .forward_folded(&inputs, &folded)
                .and_then(|t| Ok(t.flatten_all()?.to_vec1()?))
                .expect("folded");
            let plain: Vec<f32> = model
                .forward(&inputs, Mode::Infer)
                .and_then(|t| Ok(t.flatten_all()?.to_vec1()?))
                .expect("plain");
            (fast, plain)
        })
        .expect("probe");
        got.push((preset, sha_of(&fast), sha_of(&plain), folded_sha, plain_sha));
    }
    for (preset, fast, plain, folded_sha, plain_sha) in &got {
        assert_eq!(
            (fast.as_str(), plain.as_str()),
            (*folded_sha, *plain_sha),
            "{preset:?}: the forward pass's bits differ from the pinned ones (all: {got:?})"
        );
    }
}
