//! Exact state sharing ([`Sharing::Exact`]) changes no bit of any result: the exhaustive search
//! and the raw unrolls are compared with sharing off, for scripted and replay egos, on
//! synthetic windows and on the real sample. (The IL egos are checked in the `e2e` tests,
//! which link the policy.) Each test also checks that sharing did happen, so that it cannot
//! pass by planning every combination anyway.

use super::*;
use crate::drf::DrfTraffic;
use crate::rollout::{Progress, Rollout, ScriptedEgo, Worlds, unroll_with};
use crate::scenario::ScenarioConfig;
use crate::scene::Scene;
use crate::search::cost::CostTerms;
use crate::synth::{SynthConfig, generate_scene};
use crate::zarr::ZarrDataset;

fn synth_scene(index: usize) -> Scene {
    let cfg = SynthConfig {
        num_scenes: 6,
        seed: 11,
        frames_per_scene: 90,
        ..SynthConfig::default()
    };
    let c = generate_scene(&cfg, index).expect("synth scene");
    Scene::from_records(index, &c.scenes[0], &c.frames, &c.agents, 0).expect("scene")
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
            allow_fewer: true,
            radius: 80.0,
            ..SelectionConfig::default()
        },
        batch,
        sharing,
        ..SearchConfig::default()
    }
}

/// Every bit of two outcomes: `Debug` prints each float in its shortest round-trip form, so
/// equal strings mean equal bits (`==` would accept -0.0 for 0.0).
fn bits(o: &SearchOutcome) -> String {
    format!("{o:?}")
}

fn rollout_bits(r: &[Rollout]) -> Vec<u64> {
    let mut v = Vec::new();
    for r in r {
        for p in &r.ego {
            v.extend([p.x.to_bits(), p.y.to_bits(), p.yaw.to_bits()]);
        }
        for a in &r.controlled_states {
            v.extend([
                a.position.x.to_bits(),
                a.position.y.to_bits(),
                a.yaw.to_bits(),
                a.speed.to_bits(),
            ]);
        }
    }
    v
}

/// Searches `sc` with sharing off and on and returns the two profiles after checking the
/// outcomes are the same bits.
fn compare(
    sc: &Scenario,
    ego: &dyn EgoPolicy,
    agents: usize,
    batch: usize,
) -> (SearchProfile, SearchProfile) {
    let (plain, off) =
        exhaustive_profiled(sc, ego, &config(agents, batch, Sharing::Off), 1).expect("plain");
    let (shared, on) =
        exhaustive_profiled(sc, ego, &config(agents, batch, Sharing::Exact), 1).expect("shared");
    assert_eq!(
        bits(&plain),
        bits(&shared),
        "scene {} frame {} ego {}",
        sc.scene_index,
        sc.start_frame,
        ego.name()
    );
    assert_eq!(off.unroll.worlds_stepped, off.unroll.instance_steps);
    assert_eq!(on.unroll.instance_steps, off.unroll.instance_steps);
    assert!(on.unroll.worlds_stepped <= off.unroll.worlds_stepped);
    // And both are what each combination gives unrolled and scored alone.
    let cfg = config(agents, batch, Sharing::Exact);
    for r in &shared.results {
        let alone = unroll_combination(sc, &shared.agents, &cfg, ego, r.index).expect("alone");
        let metrics = crate::metrics::evaluate(sc, &alone, &cfg.metrics);
        assert_eq!(
            format!("{metrics:?}"),
            format!("{:?}", r.metrics),
            "combination {}",
            r.index
        );
        assert_eq!(
            CostTerms::of(&alone, &metrics).cost(&cfg.weights).to_bits(),
            r.cost.to_bits()
        );
    }
    (off, on)
}

#[test]
fn sharing_changes_no_bit_on_synthetic_windows() {
    let egos: [&dyn EgoPolicy; 3] = [
        &ScriptedEgo::Replay,
        &ScriptedEgo::Advance(1.2),
        &ScriptedEgo::Stop,
    ];
    let (mut stepped, mut total, mut windows) = (0, 0, 0);
    for index in 0..3 {
        let scene = synth_scene(index);
        for start in [5, 40] {
            let sc = window(&scene, start, 30);
            for ego in egos {
                // Batches of 5 do not divide 2^4: sharing must hold across batch edges too.
                let (_, on) = compare(&sc, ego, 4, 5);
                stepped += on.unroll.worlds_stepped;
                total += on.unroll.instance_steps;
                windows += 1;
            }
        }
    }
    assert_eq!(windows, 18);
    assert!(
        stepped < total,
        "no world was shared in {windows} windows: {stepped} of {total}"
    );
}

#[test]
fn sharing_changes_no_bit_on_the_sample() {
    let path = crate::testdata::require_lyft_sample();
    let scene = ZarrDataset::open(&path)
        .and_then(|d| d.load_scene(0))
        .expect("sample scene");
    let sc = window(&scene, 100, 25);
    for ego in [
        &ScriptedEgo::Replay as &dyn EgoPolicy,
        &ScriptedEgo::Advance(0.8),
    ] {
        let (off, on) = compare(&sc, ego, 6, 64);
        assert!(
            on.unroll.worlds_stepped < off.unroll.worlds_stepped,
            "{}: {} of {} worlds",
            ego.name(),
            on.unroll.worlds_stepped,
            off.unroll.worlds_stepped
        );
    }
}

/// A batch that mixes scenarios, log replays and DRF traffic over different tracks unrolls to
/// the same bits with and without sharing, and only instances of one scenario with the same
/// tracks share.
#[test]
fn unrolls_of_mixed_batches_are_the_same_bits() {
    let (a, b) = (synth_scene(0), synth_scene(1));
    let (sa, sb) = (window(&a, 10, 20), window(&b, 10, 20));
    let cfg = config(3, 64, Sharing::Exact);
    let ta = select_agents(&sa, &cfg.selection).expect("agents a");
    let tb = select_agents(&sb, &cfg.selection).expect("agents b");
    assert!(!ta.is_empty() && !tb.is_empty());
    let build = || {
        let mut v = vec![Instance::log_replay(&sa), Instance::log_replay(&sb)];
        for j in 0..1u64 << ta.len() {
            v.push(Instance::new(
                &sa,
                DrfTraffic::new(&sa, &ta, &cfg.palette.assign(j, ta.len())).expect("drf a"),
            ));
        }
        v.push(Instance::log_replay(&sa));
        for j in 0..1u64 << tb.len() {
            v.push(Instance::new(
                &sb,
                DrfTraffic::new(&sb, &tb, &cfg.palette.assign(j, tb.len())).expect("drf b"),
            ));
        }
        // One track fewer: a different set of controlled tracks, never grouped with the rest.
        v.push(Instance::new(
            &sa,
            DrfTraffic::new(&sa, &ta[1..], &cfg.palette.assign(0, ta.len() - 1)).expect("drf"),
        ));
        v
    };
    let ego = ScriptedEgo::Advance(1.0);
    let plain = unroll_with(&mut build(), &ego, Sharing::Off).expect("plain");
    let shared = unroll_with(&mut build(), &ego, Sharing::Exact).expect("shared");
    let n = plain.rollouts.len();
    assert_eq!(plain.worlds, Worlds::alone(n, 21));
    assert_eq!(shared.worlds.count(0), 5);
    let (off, on) = (plain.profile, shared.profile);
    let (plain, shared) = (plain.rollouts, shared.rollouts);
    assert_eq!(plain.len(), shared.len());
    assert_eq!(rollout_bits(&plain), rollout_bits(&shared));
    for (p, s) in plain.iter().zip(&shared) {
        assert_eq!(p, s);
    }
    assert_eq!(off.worlds_stepped, off.instance_steps);
    assert_eq!(on.instance_steps, off.instance_steps);
    // At step 0 the worlds are: the two log replays of `sa` (one group), the log replay of
    // `sb`, the DRF traffic of `sa`, of `sb`, and the odd one: 5 groups.
    assert!(on.worlds_stepped >= 5 * 20 && on.worlds_stepped < off.worlds_stepped);
}

/// 64 agents would index 2^64 combinations: an error naming the count, never a shift that
/// overflows (a panic in debug builds, a wrong range in release).
#[test]
fn more_than_63_agents_is_an_error_not_an_overflow() {
    let w = window(&synth_scene(0), 10, 5);
    let agents: Vec<TrackId> = (1..=64).map(TrackId).collect();
    let cfg = config(1, 1, Sharing::Exact);
    let err = run_shard(&w, &agents, &cfg, &ScriptedEgo::Replay, 0..1).expect_err("64 agents");
    assert!(
        matches!(err, SearchError::TooManyAgents { agents: 64 }),
        "{err}"
    );
    let err = unroll_combination(&w, &agents, &cfg, &ScriptedEgo::Replay, 0).expect_err("64");
    assert!(matches!(err, SearchError::TooManyAgents { agents: 64 }));
    assert_eq!(combination_count(63).expect("63 agents"), 1 << 63);
}

/// A watched shard counts every combination step into its progress (what a worker's
/// heartbeats report) and gives the same bits as an unwatched one; a cancelled one stops
/// before its next step instead of running to the end.
#[test]
fn watched_shards_count_their_steps_and_stop_when_cancelled() {
    let scene = synth_scene(0);
    let sc = window(&scene, 5, 30);
    let cfg = config(4, 5, Sharing::Exact);
    let agents = select_agents(&sc, &cfg.selection).expect("agents");
    let combos = 1u64 << agents.len();
    let ego = ScriptedEgo::Advance(1.2);
    let progress = Progress::new();
    let (watched, profile) =
        run_shard_watched(&sc, &agents, &cfg, &ego, 0..combos, &progress).expect("watched");
    let (plain, _) = run_shard_profiled(&sc, &agents, &cfg, &ego, 0..combos).expect("plain");
    assert_eq!(format!("{watched:?}"), format!("{plain:?}"));
    assert_eq!(progress.instance_steps(), combos * 30);
    assert_eq!(progress.instance_steps(), profile.unroll.instance_steps);

    let cancelled = Progress::new();
    cancelled.cancel();
    let err =
        run_shard_watched(&sc, &agents, &cfg, &ego, 0..combos, &cancelled).expect_err("cancelled");
    assert!(
        matches!(
            err,
            SearchError::Rollout(RolloutError::Cancelled { step: 0 })
        ),
        "{err}"
    );
    assert_eq!(cancelled.instance_steps(), 0);
}
