//! Exports checked by the formats' own tools, and read back pose for pose.
//!
//! Critical picks of the real sample and of a synthetic scene are searched, unrolled and
//! exported in both formats; then, each in a virtualenv the test makes under `target/`:
//! - the OpenSCENARIO files validate against the OpenSCENARIO 1.2 XSD and pass ASAM's Quality
//!   Checker OpenSCENARIO checks (`asam-qc-openscenarioxml`, which ships the XSDs);
//! - the ScenarioNet folder passes MetaDrive's `ScenarioDescription.sanity_check` (with
//!   `valid_check`), its summaries and its re-centring (`metadrive-simulator`, installed without
//!   the simulator's dependencies: the module needs numpy and scipy only);
//! - every pose read back by those tools (lxml and `pickle`/numpy) equals the unroll: the
//!   simulated or logged ego, the DRF agents at their unrolled states, every other agent as
//!   logged, bit for bit (both formats carry f64: the XML as shortest round-trip decimals).

use std::path::{Path, PathBuf};
use std::process::Command;

use drfsearch_export::{EgoTrajectory, Exported, Format, Provenance, write_exports, xosc};
use drfsearch_sim::TrackId;
use drfsearch_sim::rollout::{Rollout, ScriptedEgo};
use drfsearch_sim::scenario::{Scenario, ScenarioConfig};
use drfsearch_sim::scene::Scene;
use drfsearch_sim::search::windows::{WindowSpec, search_window};
use drfsearch_sim::search::{SearchConfig, SelectionConfig, unroll_combination};
use serde_json::Value;

/// One exported pick with the unroll it came from.
struct Case {
    scenario: Scenario,
    rollout: Rollout,
    exported: Exported,
}

/// The critical pick of the window from `start` (M = 3), unrolled against `policy` and
/// exported with `ego_trajectory`.
fn case(scene: &Scene, start: usize, policy: ScriptedEgo, ego_trajectory: EgoTrajectory) -> Case {
    let window = ScenarioConfig {
        start_frame: start,
        steps: 20,
        ..ScenarioConfig::default()
    };
    let cfg = SearchConfig {
        selection: SelectionConfig {
            agents: 3,
            radius: 80.0,
            allow_fewer: true,
            ..SelectionConfig::default()
        },
        ..SearchConfig::default()
    };
    let pick = search_window(&WindowSpec { scene, window }, &cfg, &policy)
        .expect("search")
        .pick()
        .expect("a searched window");
    let r = pick
        .resolve(scene, window.history, window.future, &cfg.selection)
        .expect("pick");
    let rollout = unroll_combination(&r.scenario, &r.agents, &cfg, &policy, pick.combination)
        .expect("unroll");
    let exported = Exported::new(
        &r.scenario,
        &rollout,
        Provenance {
            dataset: "test".into(),
            dataset_sha256: "0".repeat(64),
            scene: pick.scene,
            start_frame: pick.start_frame,
            steps: pick.steps,
            agents: r.agents.clone(),
            combination: pick.combination,
            policy: policy.to_string(),
            ego_trajectory,
            project_version: "0.1.0".into(),
            created: "2026-12-23T12:00:00Z".into(),
        },
    )
    .expect("export");
    Case {
        scenario: r.scenario,
        rollout,
        exported,
    }
}

fn cases() -> Vec<Case> {
    let sample = drfsearch_tests::sample_scene();
    let cfg = drfsearch_sim::synth::SynthConfig {
        num_scenes: 1,
        seed: 17,
        frames_per_scene: 60,
        ..Default::default()
    };
    let c = drfsearch_sim::synth::generate_scene(&cfg, 0).expect("synthetic scene");
    let synthetic =
        Scene::from_records(0, &c.scenes[0], &c.frames, &c.agents, 0).expect("synthetic scene");
    vec![
        case(
            &sample,
            120,
            ScriptedEgo::Advance(1.2),
            EgoTrajectory::Simulated,
        ),
        case(&sample, 40, ScriptedEgo::Replay, EgoTrajectory::Logged),
        case(
            &synthetic,
            10,
            ScriptedEgo::Advance(0.8),
            EgoTrajectory::Simulated,
        ),
    ]
}

/// Every entity's states as the unroll has them, independently of the exporter: the ego
/// (simulated or logged) and every agent at each step, the controlled ones simulated.
/// `(name, step, x, y, yaw)`.
fn unrolled(c: &Case) -> Vec<(String, usize, f64, f64, f64)> {
    let mut out = Vec::new();
    for t in 0..=c.scenario.steps {
        let ego = match c.exported.provenance.ego_trajectory {
            EgoTrajectory::Simulated => c.rollout.ego[t],
            EgoTrajectory::Logged => c.scenario.frame(t).ego,
        };
        out.push(("ego".to_string(), t, ego.x, ego.y, ego.yaw));
        c.rollout.for_each_agent(&c.scenario, t, |a, _| {
            out.push((a.track_id.to_string(), t, a.position.x, a.position.y, a.yaw));
        });
    }
    out
}

fn python(env: &str, requirements: &[&[&str]], script: &str, args: &[&Path]) -> Value {
    let python = drfsearch_tests::python_env(env, requirements);
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("python")
        .join(script);
    let out = Command::new(python)
        .arg(&script)
        .args(args)
        .output()
        .expect("python3 must be on PATH");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{} failed: {}\n{}",
        script.display(),
        stdout.chars().take(4000).collect::<String>(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the script prints JSON")
}

#[test]
fn exports_pass_the_formats_own_checkers_and_read_back_pose_for_pose() {
    let cases = cases();
    let exports: Vec<Exported> = cases.iter().map(|c| c.exported.clone()).collect();
    let dir = tempfile::tempdir().expect("tmp");

    let xosc_dir = dir.path().join("xosc");
    let index = write_exports(&xosc_dir, Format::Xosc, &exports, false).expect("xosc");
    let files: Vec<PathBuf> = index.files.iter().map(|f| xosc_dir.join(&f.file)).collect();
    let paths: Vec<&Path> = files.iter().map(PathBuf::as_path).collect();
    let xosc_report = python(
        "asam-qc-openscenario",
        &[&["asam-qc-openscenarioxml==1.0.0", "xmlschema==4.3.2"]],
        "check_xosc.py",
        &paths,
    );
    for (c, path) in cases.iter().zip(&files) {
        let r = &xosc_report[path.to_str().expect("utf-8")];
        assert_eq!(
            r["schema_errors"],
            Value::Array(vec![]),
            "{}",
            path.display()
        );
        assert_eq!(
            r["failed_checkers"],
            Value::Array(vec![]),
            "{}",
            path.display()
        );
        let completed = r["checkers"]
            .as_object()
            .expect("checkers")
            .values()
            .filter(|v| v["status"] == "completed")
            .count();
        assert!(
            completed >= 15,
            "{}: {completed} checks completed",
            path.display()
        );
        let trajectories = r["trajectories"].as_object().expect("trajectories");
        let mut compared = 0;
        for (name, step, x, y, yaw) in unrolled(c) {
            let entity = if name == "ego" {
                "ego".to_string()
            } else {
                format!("agent_{name}")
            };
            let Some(vertices) = trajectories.get(&entity).and_then(Value::as_array) else {
                // An agent in a single frame has no trajectory (a polyline needs two vertices).
                continue;
            };
            let time = c.exported.time(step);
            let v = vertices
                .iter()
                .find(|v| v[0].as_f64() == Some(time))
                .unwrap_or_else(|| panic!("{entity} has no vertex at {time} s"));
            let got = [v[1].as_f64(), v[2].as_f64(), v[3].as_f64()];
            assert_eq!(
                got,
                [Some(x), Some(y), Some(yaw)],
                "{entity} at step {step}"
            );
            compared += 1;
        }
        assert!(compared > 100, "{compared} poses compared");
    }

    let sn_dir = dir.path().join("scenarionet");
    let index = write_exports(&sn_dir, Format::Scenarionet, &exports, false).expect("scenarionet");
    let report = python(
        "metadrive-scenario",
        &[
            &["numpy==2.2.6", "scipy==1.15.3"],
            &["--no-deps", "metadrive-simulator==0.4.3"],
        ],
        "check_scenarionet.py",
        &[&sn_dir],
    );
    for (c, f) in cases.iter().zip(&index.files) {
        let r = &report[&f.file];
        let frames = c.scenario.steps + 1;
        assert_eq!(r["length"].as_u64(), Some(frames as u64));
        assert_eq!(r["sdc_type"], "VEHICLE");
        assert_eq!(r["metadata"]["sdc_id"], "ego");
        assert_eq!(r["metadata"]["ts"]["shape"], serde_json::json!([frames]));
        let p = &c.exported.provenance;
        let meta = &r["metadata"]["drfsearch"];
        assert_eq!(meta["combination"].as_u64(), Some(p.combination));
        let agents: Vec<String> = p.agents.iter().map(TrackId::to_string).collect();
        assert_eq!(meta["agents"], serde_json::json!(agents));
        assert_eq!(
            r["metadata"]["objects_of_interest"],
            serde_json::json!(agents)
        );
        let tracks = r["tracks"].as_object().expect("tracks");
        assert_eq!(tracks.len(), c.exported.entities.len());
        let mut present = std::collections::BTreeMap::<String, usize>::new();
        for (name, step, x, y, yaw) in unrolled(c) {
            let state = &tracks[&name]["state"];
            assert_eq!(state["position"]["dtype"], "float64");
            let pos = &state["position"]["data"][step];
            assert_eq!(
                [pos[0].as_f64(), pos[1].as_f64(), pos[2].as_f64()],
                [Some(x), Some(y), Some(0.0)],
                "{name} at step {step}"
            );
            assert_eq!(state["heading"]["data"][step].as_f64(), Some(yaw));
            assert_eq!(state["valid"]["data"][step], true);
            *present.entry(name).or_default() += 1;
        }
        // Every frame not in the unroll is invalid, and all of it zero.
        for (name, t) in tracks {
            let valid = t["state"]["valid"]["data"].as_array().expect("valid");
            let n = valid.iter().filter(|v| **v == true).count();
            assert_eq!(n, present.get(name).copied().unwrap_or(0), "{name}");
        }
    }
    // The OpenSCENARIO reader of this crate agrees with lxml on the same file.
    let xml = std::fs::read_to_string(&files[0]).expect("xosc");
    let back = xosc::read_trajectories(&xml).expect("read");
    let lxml = xosc_report[files[0].to_str().expect("utf-8")]["trajectories"]
        .as_object()
        .expect("trajectories");
    assert_eq!(back.trajectories.len(), lxml.len());
    for (name, vertices) in &back.trajectories {
        let theirs: Vec<[f64; 4]> = lxml[name]
            .as_array()
            .expect("vertices")
            .iter()
            .map(|v| std::array::from_fn(|i| v[i].as_f64().expect("number")))
            .collect();
        let ours: Vec<[f64; 4]> = vertices.iter().map(|v| [v.time, v.x, v.y, v.h]).collect();
        assert_eq!(ours, theirs, "{name}");
    }
}
