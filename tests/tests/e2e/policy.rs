//! Acceptance tests of the imitation-learning policy on the real Lyft sample scene.

use std::sync::OnceLock;

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use drfsearch_sim::rollout::{self, EgoPolicy, Instance, Rollout};
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::scene::{AgentClass, Scene};
use drfsearch_sim::zarr::ZarrDataset;
use drfsearch_worker::policy::checkpoint::{self, SaveInfo};
use drfsearch_worker::policy::features::{EGO_NORM, FeatureBatch, OTHER_NORM};
use drfsearch_worker::policy::train::windows_from_scene;
use drfsearch_worker::policy::{
    ConstantSpeed, Error, FoldedWeights, HeadKind, IlPolicy, InferenceOptions, Mode, ModelConfig,
    Preset, TrainConfig, Trainer, UrbanDriver, params, probe,
};

fn sample_scene() -> &'static Scene {
    static SCENE: OnceLock<Scene> = OnceLock::new();
    SCENE.get_or_init(|| {
        let path = drfsearch_sim::testdata::require_lyft_sample();
        ZarrDataset::open(&path)
            .and_then(|d| d.load_scene(0))
            .unwrap_or_else(|e| panic!("cannot read the Lyft sample at {}: {e}", path.display()))
    })
}

fn small(head: HeadKind) -> ModelConfig {
    ModelConfig::preset(Preset::Small, head)
}

fn fresh_model(cfg: &ModelConfig, seed: u64) -> (VarMap, UrbanDriver) {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = UrbanDriver::new(cfg, vb).expect("model");
    params::init_deterministic(&varmap, seed).expect("init");
    (varmap, model)
}

fn windows(cfg: &TrainConfig, stride: usize) -> Vec<Scenario> {
    windows_from_scene(sample_scene(), cfg, stride)
}

#[test]
fn parameter_counts_match_the_architecture() {
    for head in [HeadKind::Spline, HeadKind::Waypoints] {
        for preset in [Preset::UrbanDriver, Preset::Small] {
            let cfg = ModelConfig::preset(preset, head);
            let (varmap, _) = fresh_model(&cfg, 0);
            let n: usize = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
            assert_eq!(n, cfg.num_parameters(), "{preset:?} {head:?}");
        }
    }
    // Urban Driver's size, computed by hand: input 1 024, 3 subgraph layers of 197 376, type
    // embedding 15 x 256 = 3 840, attention 4 x 65 792 = 263 168, MLP 263 168 + 1 049 600, and
    // the head 1024 x 9 + 9 = 9 225 (spline) or 1024 x 30 + 30 = 30 750 (waypoints).
    let ud = ModelConfig::preset(Preset::UrbanDriver, HeadKind::Spline);
    assert_eq!(ud.num_parameters(), 2_182_153);
    let ud = ModelConfig::preset(Preset::UrbanDriver, HeadKind::Waypoints);
    assert_eq!(ud.num_parameters(), 2_203_678);
}

#[test]
fn features_of_the_sample_scene_are_in_the_ego_frame_and_normalised() {
    let cfg = TrainConfig::default();
    let ws = windows(&cfg, 40);
    assert!(ws.len() >= 3);
    let fc = small(HeadKind::Spline).features;
    probe::with_views(&ws, 5, |views| {
        let mut fb = FeatureBatch::new(fc);
        for v in views {
            fb.push(v);
        }
        assert_eq!(fb.len(), views.len());
        for (b, v) in views.iter().enumerate() {
            // Ego: current point at the origin, the previous one behind (moving forward).
            let ego: Vec<[f32; 3]> = fb.element_points(b, 0).collect();
            assert_eq!(ego.len(), 2);
            assert_eq!(ego[0], [0.0, 0.0, 0.0]);
            let back = v.ego_pose().relative(&v.ego_past(1));
            assert!((ego[1][0] as f64 - back.x / EGO_NORM[0]).abs() < 1e-5);
            assert!(back.x < -0.3, "the sample's ego drives forward");
            // Agents: sorted by distance, within 35 m, the first point is the current pose.
            let mut last = 0.0;
            let mut agents = 0;
            for s in 1..=fc.max_agents {
                let pts: Vec<[f32; 3]> = fb.element_points(b, s).collect();
                if pts.is_empty() {
                    continue;
                }
                agents += 1;
                assert!(pts.len() <= 4);
                let x = pts[0][0] as f64 * OTHER_NORM[0];
                let y = pts[0][1] as f64 * OTHER_NORM[1];
                let d = x.hypot(y);
                assert!(
                    d <= 35.0 + 1e-3 && d + 1e-3 >= last,
                    "agent {s}: {d} after {last}"
                );
                last = d;
            }
            // Only labelled agents (l5kit's label filter); UNKNOWN clutter is dropped.
            let within = v
                .agents
                .iter()
                .filter(|a| a.class != AgentClass::Unknown)
                .filter(|a| (a.position - v.ego_pose().position()).norm() <= 35.0)
                .count();
            assert_eq!(agents, within.min(30));
            // Route: starts at the ego's projection (a few cm off), runs ahead up to 35 m.
            let route: Vec<[f32; 3]> = fb.element_points(b, fc.max_agents + 1).collect();
            assert!(route.len() >= 10, "{} route points", route.len());
            let first = (
                route[0][0] as f64 * OTHER_NORM[0],
                route[0][1] as f64 * OTHER_NORM[1],
            );
            assert!(first.0.abs() < 0.5 && first.1.abs() < 0.5, "{first:?}");
            let lastp = route[route.len() - 1];
            assert!(lastp[0] as f64 * OTHER_NORM[0] > 10.0);
        }
        let inputs = fb.pack(&Device::Cpu).expect("pack");
        assert!(inputs.levels.len() >= 10, "route elements have many points");
        assert_eq!(
            inputs.levels[1],
            inputs.num_elements()
                - (0..views.len())
                    .map(|b| (1..=fc.max_agents)
                        .filter(|&s| fb.element_points(b, s).count() == 1)
                        .count())
                    .sum::<usize>()
        );
        assert!(inputs.levels.windows(2).all(|w| w[0] >= w[1]));
        assert_eq!(inputs.rows.dims(), &[inputs.num_points(), 3]);
    })
    .expect("probe");
}

#[test]
fn the_label_filter_drops_unknown_agents_and_leaves_about_a_dozen_elements() {
    let ws = windows(&TrainConfig::default(), 20);
    let on = small(HeadKind::Spline).features;
    assert!(on.filter_unknown_agents, "on by default");
    let off = drfsearch_worker::policy::FeatureConfig {
        filter_unknown_agents: false,
        ..on
    };
    probe::with_views(&ws, 0, |views| {
        let mut counts = Vec::new();
        for fc in [on, off] {
            let mut fb = FeatureBatch::new(fc);
            for v in views {
                fb.push(v);
            }
            let inputs = fb.pack(&Device::Cpu).expect("pack");
            let types: Vec<u32> = inputs.elem_type.to_vec1().expect("types");
            let unknown = types.iter().filter(|&&t| t == 1).count();
            let (n, e, b) = (inputs.num_points(), inputs.num_elements(), views.len());
            eprintln!(
                "filter {}: {b} instances, {:.1} elements and {:.1} valid points per instance, \
                 {unknown} unknown agents",
                fc.filter_unknown_agents,
                e as f64 / b as f64,
                n as f64 / b as f64
            );
            if fc.filter_unknown_agents {
                assert_eq!(unknown, 0);
            } else {
                assert!(unknown > 0, "the sample has unknown clutter");
            }
            counts.push((n, e));
        }
        let per = |x: usize| x as f64 / views.len() as f64;
        assert!(counts[0].0 < counts[1].0 && counts[0].1 < counts[1].1);
        // Ego + route + the labelled agents: about a dozen elements, as in the reference.
        assert!(
            (4.0..=20.0).contains(&per(counts[0].1)),
            "{}",
            per(counts[0].1)
        );
    })
    .expect("probe");
}

#[test]
fn folded_inference_matches_the_training_forward() {
    for preset in [Preset::Small, Preset::UrbanDriver] {
        let cfg = ModelConfig::preset(preset, HeadKind::Spline);
        let (_, model) = fresh_model(&cfg, 7);
        let folded = FoldedWeights::new(&model).expect("fold");
        let ws = windows(&TrainConfig::default(), 40);
        probe::with_views(&ws, 1, |views| {
            let mut fb = FeatureBatch::new(cfg.features);
            for v in views {
                fb.push(v);
            }
            let inputs = fb.pack(&Device::Cpu).expect("pack");
            let plain: Vec<f32> = model
                .forward(&inputs, Mode::Infer)
                .and_then(|t| Ok(t.flatten_all()?.to_vec1()?))
                .expect("plain");
            let fast: Vec<f32> = model
                .forward_folded(&inputs, &folded)
                .and_then(|t| Ok(t.flatten_all()?.to_vec1()?))
                .expect("folded");
            assert_eq!(plain.len(), fast.len());
            let scale = plain.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!(scale > 0.0);
            for (a, b) in plain.iter().zip(&fast) {
                assert!((a - b).abs() <= 1e-4 * scale, "{preset:?}: {a} vs {b}");
            }
        })
        .expect("probe");
    }
}

#[test]
fn a_batch_gives_the_same_outputs_as_single_instances() {
    let cfg = small(HeadKind::Spline);
    let (_, model) = fresh_model(&cfg, 3);
    let policy = IlPolicy::from_model(model, &InferenceOptions::default()).expect("policy");
    let ws = windows(&TrainConfig::default(), 30);
    probe::with_views(&ws, 2, |views| {
        let all = policy.predict(views).expect("batch");
        for (i, v) in views.iter().enumerate() {
            let one = policy.predict(std::slice::from_ref(v)).expect("single");
            for (a, b) in one.iter().zip(&all[i * 9..(i + 1) * 9]) {
                assert!((a - b).abs() <= 1e-5 * (1.0 + a.abs()), "{a} vs {b}");
            }
        }
        // Same inputs twice: bit-identical.
        assert_eq!(policy.predict(views).expect("again"), all);
    })
    .expect("probe");
}

#[test]
fn save_then_load_gives_bit_identical_outputs_and_damage_is_rejected() {
    let cfg = small(HeadKind::Waypoints);
    let (varmap, model) = fresh_model(&cfg, 11);
    let dir = tempfile::tempdir().expect("tmp");
    let ck = dir.path().join("ck");
    let weights = params::named_tensors(&varmap);
    let info = SaveInfo {
        model: &cfg,
        training: None,
        iteration: 0,
        datasets: &[],
        parent: None,
        round: None,
    };
    let manifest = checkpoint::save(&ck, &weights, None, &info).expect("save");
    // Saving is deterministic: the same weights give the same file hash.
    let again = checkpoint::save(&dir.path().join("ck2"), &weights, None, &info).expect("save");
    assert_eq!(manifest.weights_sha256, again.weights_sha256);
    assert_eq!(manifest.parameters, cfg.num_parameters());

    let original = IlPolicy::from_model(model, &InferenceOptions::default()).expect("policy");
    let loaded = IlPolicy::load(&ck, &InferenceOptions::default()).expect("load");
    let ws = windows(&TrainConfig::default(), 50);
    probe::with_views(&ws, 3, |views| {
        let a = original.predict(views).expect("a");
        let b = loaded.predict(views).expect("b");
        assert_eq!(
            a.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            b.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    })
    .expect("probe");

    // A flipped byte in the weights: hash mismatch.
    let wfile = ck.join(checkpoint::WEIGHTS_FILE);
    let mut bytes = std::fs::read(&wfile).expect("read");
    let at = bytes.len() - 7;
    bytes[at] ^= 0x40;
    std::fs::write(&wfile, &bytes).expect("write");
    match IlPolicy::load(&ck, &InferenceOptions::default()) {
        Err(Error::HashMismatch { path, .. }) => assert_eq!(path, wfile),
        other => panic!("expected a hash mismatch, got {other:?}"),
    }
    bytes[at] ^= 0x40;
    std::fs::write(&wfile, &bytes).expect("restore");
    assert!(IlPolicy::load(&ck, &InferenceOptions::default()).is_ok());

    // A caller expecting another architecture.
    let spline = small(HeadKind::Spline);
    match checkpoint::load(&ck, Some(&spline), &Device::Cpu) {
        Err(Error::Mismatch { reason, .. }) => assert!(reason.contains("architecture"), "{reason}"),
        other => panic!("expected a mismatch, got {other:?}"),
    }

    // A manifest edited to claim another architecture than the weights hold.
    let mpath = ck.join(checkpoint::MANIFEST_FILE);
    let text = std::fs::read_to_string(&mpath).expect("manifest");
    let mut m: checkpoint::Manifest = serde_json::from_str(&text).expect("json");
    m.model.mlp_hidden = 64;
    m.parameters = m.model.num_parameters();
    std::fs::write(&mpath, serde_json::to_string(&m).expect("json")).expect("write");
    match IlPolicy::load(&ck, &InferenceOptions::default()) {
        Err(Error::Weights { reason, .. }) => assert!(!reason.is_empty()),
        other => panic!("expected a weights error, got {other:?}"),
    }
    // Different normalisation constants.
    let mut m2: checkpoint::Manifest = serde_json::from_str(&text).expect("json");
    m2.normalisation.ego[0] = 2.0;
    std::fs::write(&mpath, serde_json::to_string(&m2).expect("json")).expect("write");
    match IlPolicy::load(&ck, &InferenceOptions::default()) {
        Err(Error::Mismatch { reason, .. }) => {
            assert!(reason.contains("normalisation"), "{reason}")
        }
        other => panic!("expected a mismatch, got {other:?}"),
    }
    // A truncated manifest.
    std::fs::write(&mpath, &text[..text.len() / 2]).expect("write");
    assert!(matches!(
        IlPolicy::load(&ck, &InferenceOptions::default()),
        Err(Error::Manifest { .. })
    ));
}

fn quick_cfg(iterations: u64) -> TrainConfig {
    TrainConfig {
        unroll_steps: 3,
        horizon: 10,
        gamma: 0.8,
        batch_size: 2,
        lr: 1e-3,
        lr_min: 1e-3,
        weight_decay: 0.0,
        seed: 5,
        iterations,
        checkpoint_every: 0,
        ..TrainConfig::default()
    }
}

#[test]
fn training_is_deterministic_and_resumes_exactly() {
    let cfg = quick_cfg(4);
    let ws = windows(&cfg, 20);
    let model = small(HeadKind::Spline);
    let mut a = Trainer::new(&model, &cfg, ws.clone(), vec![], &Device::Cpu).expect("a");
    let mut b = Trainer::new(&model, &cfg, ws.clone(), vec![], &Device::Cpu).expect("b");
    let la: Vec<f64> = (0..4).map(|_| a.step().expect("step").loss).collect();
    let lb: Vec<f64> = (0..2).map(|_| b.step().expect("step").loss).collect();
    assert_eq!(&la[..2], &lb[..]);
    let dir = tempfile::tempdir().expect("tmp");
    let m = b.save(dir.path()).expect("save");
    assert_eq!(m.iteration, 2);
    assert!(m.optimizer_sha256.is_some());
    let mut c = Trainer::resume(dir.path(), Some(&cfg), ws, vec![], &Device::Cpu).expect("resume");
    let lc: Vec<f64> = (0..2).map(|_| c.step().expect("step").loss).collect();
    assert_eq!(&la[2..], &lc[..], "resumed losses");
    let end_a = a.save(&dir.path().join("a")).expect("save");
    let end_c = c.save(&dir.path().join("c")).expect("save");
    assert_eq!(end_a.weights_sha256, end_c.weights_sha256);
    assert_eq!(end_c.parent.as_deref(), Some(m.version.as_str()));
}

#[test]
fn a_checkpoint_without_optimizer_state_loads_for_inference_and_fine_tuning() {
    let cfg = quick_cfg(1);
    let ws = windows(&cfg, 20);
    let mut t = Trainer::new(
        &small(HeadKind::Spline),
        &cfg,
        ws.clone(),
        vec![],
        &Device::Cpu,
    )
    .expect("trainer");
    t.step().expect("step");
    let dir = tempfile::tempdir().expect("tmp");
    t.save(dir.path()).expect("save");
    std::fs::remove_file(dir.path().join(checkpoint::OPTIMIZER_FILE)).expect("rm optimizer");
    // Inference and fine-tuning read the manifest and the weights only.
    IlPolicy::load(dir.path(), &InferenceOptions::default()).expect("inference loads");
    let weights = checkpoint::load_weights(dir.path(), None, &Device::Cpu).expect("weights");
    assert!(weights.optimizer.is_none());
    Trainer::fine_tune(dir.path(), &cfg, ws.clone(), vec![], &Device::Cpu).expect("fine-tune");
    // An exact resume needs the moments and says which file is missing.
    let Err(err) = checkpoint::load(dir.path(), None, &Device::Cpu) else {
        panic!("the moments are missing, yet the checkpoint loaded with them");
    };
    assert!(
        err.to_string().contains(checkpoint::OPTIMIZER_FILE),
        "{err}"
    );
}

fn ade(scenario: &Scenario, r: &Rollout) -> f64 {
    let n = r.ego.len() - 1;
    (1..=n)
        .map(|t| (r.ego[t].position() - scenario.logged_ego(t as isize).position()).norm())
        .sum::<f64>()
        / n as f64
}

fn mean_ade(ws: &[Scenario], policy: &dyn EgoPolicy) -> f64 {
    let mut inst: Vec<Instance<'_>> = ws.iter().map(Instance::log_replay).collect();
    let rs = rollout::unroll(&mut inst, policy).expect("unroll");
    ws.iter().zip(&rs).map(|(s, r)| ade(s, r)).sum::<f64>() / ws.len() as f64
}

#[test]
fn small_model_overfits_sample_windows_and_beats_constant_speed() {
    let cfg = TrainConfig {
        unroll_steps: 4,
        horizon: 14,
        gamma: 0.8,
        batch_size: 4,
        lr: 1e-3,
        lr_min: 1e-5,
        weight_decay: 0.0,
        seed: 1,
        iterations: 300,
        checkpoint_every: 0,
        ..TrainConfig::default()
    };
    // Four windows where the logged ego does something a constant-speed model cannot (the
    // largest constant-speed errors among windows every 10 frames): there is something to learn.
    let all = windows(&cfg, 10);
    let mut scored: Vec<(f64, usize)> = all
        .iter()
        .enumerate()
        .map(|(i, w)| (mean_ade(std::slice::from_ref(w), &ConstantSpeed), i))
        .collect();
    scored.sort_by(|a, b| b.0.total_cmp(&a.0));
    let ws: Vec<Scenario> = scored[..4].iter().map(|&(_, i)| all[i].clone()).collect();
    // Fewer elements keep the test fast: the 12 nearest agents and a 10-point route.
    let mut model = small(HeadKind::Spline);
    model.features.max_agents = 12;
    model.features.route_points = 10;
    let mut t = Trainer::new(&model, &cfg, ws.clone(), vec![], &Device::Cpu).expect("trainer");
    let first = t.step().expect("step").loss;
    let mut last = first;
    for i in 1..cfg.iterations {
        last = t.step().expect("step").loss;
        if i % 25 == 0 {
            eprintln!("iteration {i}: loss {last:.4}");
        }
    }
    eprintln!("overfit: training loss {first:.4} -> {last:.4}");
    assert!(last * 10.0 <= first, "loss {first} -> {last}");

    let dir = tempfile::tempdir().expect("tmp");
    t.save(dir.path()).expect("save");
    let policy = IlPolicy::load(dir.path(), &InferenceOptions::default()).expect("load");
    let il = mean_ade(&ws, &policy);
    let cv = mean_ade(&ws, &ConstantSpeed);
    eprintln!(
        "closed-loop ADE over {} steps: policy {il:.3} m, constant speed {cv:.3} m",
        cfg.window_steps()
    );
    assert!(il < cv, "policy {il} m vs constant speed {cv} m");
}
