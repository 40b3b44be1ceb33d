//! The search against IL egos: exact state sharing changes no bit of any result (both presets,
//! the real sample and synthetic windows, one and two threads), and the forward passes' bits:
//! SHA-256 of seeded `small` and `urban-driver` outputs on fixed inputs, computed with this
//! candle and gemm version on the CPU named at [`PINNED_FORWARD`], and reproduced there with
//! every kernel choice the CPU has (gemm, and the reference kernel compiled for each instruction
//! set: `drfsearch_worker::policy::kernels`). The reference kernel compiled for the baseline
//! instruction set is scalar code that no vector width or cache size can reorder, so gemm
//! agreeing with it is the evidence that an AVX-512 machine prints the same hashes, and one
//! has (an AMD EPYC of family 26, `avx512` among the choices: docs/DETERMINISM.md). A mismatch
//! on another CPU kind means the kernels must be fixed there, not these constants; a mismatch
//! after a dependency update means the update changed the bits.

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
use drfsearch_worker::policy::kernels::{Kernels, with_kernels};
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

/// A one-thread policy called off any rayon pool (a worker's shard runs on a blocking thread)
/// computes its products on a thread of its own, never on rayon's global pool: candle's CPU
/// matmul hands every product to the current pool, which there is the global one, sized to the
/// machine's cores and shared by every caller (two workers' searches would queue on it). Every
/// thread of the global pool is held while the forward pass runs; a watchdog lets them go after
/// 20 s, and the pass must have ended before it had to.
#[test]
fn a_one_thread_policy_leaves_rayons_global_pool_alone() {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    use std::sync::{Arc, Condvar, Mutex};
    use std::time::Duration;

    let ws = pinned_inputs();
    let p = policy(Preset::UrbanDriver, 7, 1);
    let gate = Arc::new((Mutex::new(false), Condvar::new()));
    let held = Arc::new(AtomicUsize::new(0));
    let watchdog = Arc::new(AtomicBool::new(false));
    let threads = rayon::current_num_threads();
    for _ in 0..threads {
        let (gate, held, watchdog) = (gate.clone(), held.clone(), watchdog.clone());
        rayon::spawn(move || {
            held.fetch_add(1, Ordering::SeqCst);
            let (open, cv) = &*gate;
            let open = open.lock().expect("gate");
            let (_open, waited) = cv
                .wait_timeout_while(open, Duration::from_secs(20), |o| !*o)
                .expect("gate");
            if waited.timed_out() {
                watchdog.store(true, Ordering::SeqCst);
            }
            held.fetch_sub(1, Ordering::SeqCst);
        });
    }
    while held.load(Ordering::SeqCst) < threads {
        std::thread::yield_now();
    }
    let out = probe::with_views(&ws, 2, |views| p.predict(views))
        .expect("views")
        .expect("forward");
    {
        let (open, cv) = &*gate;
        *open.lock().expect("gate") = true;
        cv.notify_all();
    }
    while held.load(Ordering::SeqCst) > 0 {
        std::thread::yield_now();
    }
    assert!(!out.is_empty());
    assert!(
        !watchdog.load(Ordering::SeqCst),
        "the forward pass waited for rayon's global pool ({threads} threads)"
    );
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

/// (preset, folded inference, the network's frozen pass, its training forward) SHA-256 of the
/// outputs' f32 bits, computed on an AMD EPYC (AVX2, no AVX-512) with candle 0.11.1 and gemm
/// 0.19.0, and pinned; the same on an AVX-512 AMD EPYC (family 26) with every choice there.
const PINNED_FORWARD: [(Preset, [&str; 3]); 2] = [
    (
        Preset::Small,
        [
            "36006fc92d88453ba38e90ba396776681aa96cae43338b37fdc6006e57f221f0",
            "3ff7d6c42e549e9a83a4693fae53961f7a55c80566ca7a7ddb8f84016fae82b4",
            "71cc251b4b98a5e1694f161f8890ce5695578eafdc43f86a245c2de2adacfa68",
        ],
    ),
    (
        Preset::UrbanDriver,
        [
            "4cfb998769f6812dd1ed011592b4487c03b96dd7768f6df260f0bae4cecd8456",
            "fbe68cfc81478ade9bc24405fdf655281d93c41fce0017eb1e31a35348a4efa5",
            "fcdfcfa3a786d5ce6032d2b6b56bb3972d6ccd9e18aa475ce67fe527891c14db",
        ],
    ),
];

#[test]
fn seeded_forward_passes_give_the_pinned_bits_with_every_kernel_choice() {
    let ws = pinned_inputs();
    assert!(ws.len() >= 4, "only {} windows", ws.len());
    let kernels = Kernels::supported();
    assert!(
        kernels.len() >= 3,
        "gemm, scalar and at least AVX2: {kernels:?}"
    );
    let mut got = Vec::new();
    for (preset, pinned) in PINNED_FORWARD {
        let model = seeded(preset, 7);
        let folded = FoldedWeights::new(&model).expect("fold");
        for &k in &kernels {
            let shas = with_kernels(k, || {
                probe::with_views(&ws, 2, |views| {
                    let inputs = FeatureBatch::new(model.config().features)
                        .pack_views(views, &Device::Cpu)
                        .expect("pack");
                    let sha =
                        |out: Result<candle_core::Tensor, drfsearch_worker::policy::Error>| {
                            let v: Vec<f32> = out
                                .and_then(|t| Ok(t.flatten_all()?.to_vec1()?))
                                .expect("forward");
                            sha_of(&v)
                        };
                    [
                        sha(model.forward_folded(&inputs, &folded)),
                        sha(model.forward(&inputs, Mode::Infer)),
                        sha(model.forward(&inputs, Mode::Train)),
                    ]
                })
                .expect("probe")
            })
            .expect("a supported choice");
            got.push((preset, k, shas, pinned));
        }
    }
    for (preset, k, shas, pinned) in &got {
        assert_eq!(
            shas.each_ref().map(String::as_str),
            *pinned,
            "{preset:?} with {k} kernels: the forward passes' bits (folded, frozen, training) \
             differ from the pinned ones (all: {got:?})"
        );
    }
}
