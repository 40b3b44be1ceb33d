//! Augmentation end to end on disk: demonstrations of the real sample and of synthetic scenes
//! are written, read back bit for bit, and bad input leaves nothing behind.

use std::path::Path;

use super::*;
use crate::search::SelectionConfig;
use crate::synth::{SynthConfig, generate};
use crate::testdata::require_lyft_sample;
use crate::zarr::{WriteOptions, ZarrDataset, write_dataset};

fn synth_dataset(dir: &Path, scenes: usize) -> ZarrDataset {
    let cfg = SynthConfig {
        num_scenes: scenes,
        seed: 11,
        frames_per_scene: 80,
        ..SynthConfig::default()
    };
    let path = dir.join("synth.zarr");
    write_dataset(
        &path,
        &generate(&cfg).expect("synth"),
        &WriteOptions::default(),
    )
    .expect("write");
    ZarrDataset::open(&path).expect("open")
}

fn ego(name: &str) -> DrfEgo {
    DrfEgo::new(BehaviourSet::builtin().get(name).expect("builtin")).expect("valid")
}

fn cfg() -> AugmentConfig {
    AugmentConfig {
        selection: SelectionConfig {
            radius: 80.0,
            allow_fewer: true,
            ..SelectionConfig::default()
        },
        ..AugmentConfig::default()
    }
}

/// Every ego pose and every agent's position of each written scene equals the unroll bit for
/// bit (agent yaw to its f32 rounding, the format's type); history frames equal the source.
fn assert_round_trip(out: &Path, source: &ZarrDataset, demos: &[Demonstration]) {
    let written = ZarrDataset::open(out).expect("reads back");
    let accepted: Vec<&Demonstration> = demos.iter().filter(|d| d.rejection.is_none()).collect();
    assert_eq!(written.num_scenes(), accepted.len());
    for (k, d) in accepted.iter().enumerate() {
        let scene = written.load_scene(k).expect("scene");
        let src = source.load_scene(d.pick.scene).expect("source scene");
        let h = cfg().history;
        assert_eq!(scene.frames.len(), h + d.rollout.steps + 1);
        for i in 0..h {
            let logged = &src.frames[d.pick.start_frame - h + i];
            assert_eq!(scene.frames[i].ego, logged.ego, "history frame {i}");
            assert_eq!(scene.frames[i].agents.len(), logged.agents.len());
        }
        for t in 0..=d.rollout.steps {
            let f = &scene.frames[h + t];
            let e = d.rollout.ego[t];
            assert_eq!(
                (f.ego.x.to_bits(), f.ego.y.to_bits(), f.ego.yaw.to_bits()),
                (e.x.to_bits(), e.y.to_bits(), e.yaw.to_bits()),
                "scene {k} step {t}: ego {:?} vs {e:?}",
                f.ego
            );
            for (id, s) in d.rollout.controlled.iter().zip(d.rollout.controlled_at(t)) {
                let a = f
                    .agents
                    .iter()
                    .find(|a| a.track_id == *id)
                    .expect("controlled agent written");
                assert_eq!(a.position, s.position, "scene {k} step {t} track {id}");
                assert_eq!(a.yaw, s.yaw as f32 as f64, "scene {k} step {t} track {id}");
            }
            // Log-replayed agents keep their logged positions.
            let logged = &src.frames[d.pick.start_frame + t];
            for a in f
                .agents
                .iter()
                .filter(|a| !d.rollout.controlled.contains(&a.track_id))
            {
                let l = logged
                    .agents
                    .iter()
                    .find(|l| l.track_id == a.track_id)
                    .expect("logged agent");
                assert_eq!((a.position, a.yaw), (l.position, l.yaw));
            }
        }
    }
}

#[test]
fn sample_demonstrations_read_back_bit_for_bit() {
    let source = ZarrDataset::open(require_lyft_sample()).expect("sample");
    let picks: Vec<CriticalPick> = [(100, 0b0101), (60, 0b1111), (150, 0)]
        .into_iter()
        .map(|(start, combination)| CriticalPick {
            scene: 0,
            start_frame: start,
            steps: 40,
            agents: Vec::new(),
            m: Some(4),
            combination,
        })
        .collect();
    let ego = ego("assertive-when-followed");
    let demos = demonstrate_all(&source, &picks, &ego, &cfg()).expect("demos");
    assert!(demos.iter().any(|d| d.rejection.is_none()), "{demos:?}");
    // The critical traffic is unrolled in the very window the search cut (its history and
    // future included), whatever history the written scenes keep.
    let scene = source.load_scene(0).expect("scene");
    for d in &demos {
        let searched = crate::scenario::Scenario::from_scene(
            &scene,
            &crate::scenario::ScenarioConfig {
                start_frame: d.pick.start_frame,
                steps: d.pick.steps,
                ..Default::default()
            },
        )
        .expect("window");
        assert_eq!(d.resolved.scenario, searched);
    }
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("aug.zarr");
    let behaviour = BehaviourSet::builtin()
        .get("assertive-when-followed")
        .expect("builtin");
    let prov =
        write_demonstrations(&out, &source, &demos, &behaviour, &cfg(), false).expect("write");
    assert_round_trip(&out, &source, &demos);
    // Provenance reads back, and names the source, picks and behaviour.
    let read = Provenance::read(&ZarrDataset::open(&out).expect("open"))
        .expect("attrs")
        .expect("provenance");
    assert_eq!(read, prov);
    assert_eq!(read.behaviour.name, "assertive-when-followed");
    assert_eq!(read.scenes[0].start_frame, 100);
    assert_eq!(read.scenes[0].combination, 0b0101);
    assert_eq!(read.scenes[0].agents.len(), 4);
    assert!(read.source_dataset.contains("single_scene.zarr"));
    // Writing again without overwrite fails and leaves the first output alone.
    let again = write_demonstrations(&out, &source, &demos, &behaviour, &cfg(), false);
    assert!(again.expect_err("exists").to_string().contains("exists"));
    assert_round_trip(&out, &source, &demos);
    // No temporary folder is left beside it.
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .expect("ls")
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains("partial"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn synthetic_demonstrations_round_trip_and_rejections_are_counted_not_written() {
    let dir = tempfile::tempdir().expect("tmp");
    let source = synth_dataset(dir.path(), 4);
    let picks: Vec<CriticalPick> = (0..4)
        .flat_map(|scene| {
            [(12, 0), (20, 7)].map(|(start, combination)| CriticalPick {
                scene,
                start_frame: start,
                steps: 40,
                agents: Vec::new(),
                m: Some(3),
                combination,
            })
        })
        .collect();
    let demos =
        demonstrate_all(&source, &picks, &ego("assertive-when-followed"), &cfg()).expect("demos");
    let out = dir.path().join("aug.zarr");
    let behaviour = BehaviourSet::builtin()
        .get("assertive-when-followed")
        .expect("builtin");
    write_demonstrations(&out, &source, &demos, &behaviour, &cfg(), false).expect("write");
    assert_round_trip(&out, &source, &demos);
    // With the rule required, exactly the demonstrations where it never applied are dropped.
    let strict = AugmentConfig {
        require_rule: true,
        ..cfg()
    };
    let only_rule =
        demonstrate_all(&source, &picks, &ego("assertive-when-followed"), &strict).expect("demos");
    for (a, b) in demos.iter().zip(&only_rule) {
        let want = a
            .rejection
            .or((a.followed_steps == 0).then_some(Rejection::RuleInactive));
        assert_eq!(b.rejection, want);
        assert_eq!(a.rollout, b.rollout);
    }
    // A reckless ego (it tolerates any risk and wants 25 m/s) runs into the traffic ahead or
    // past the end of its logged route: those demonstrations are rejected with their reason
    // and never written.
    let mut set = BehaviourSet::builtin();
    set.merge_toml(
        "[behaviours.reckless]\npreset = \"drf-only\"\n\
         drf = { risk_threshold = 1e12, desired_speed = { mode = \"fixed\", speed = 25.0 } }\n",
        "test",
    )
    .expect("valid");
    let reckless = set.get("reckless").expect("added");
    let demos = demonstrate_all(
        &source,
        &picks,
        &DrfEgo::new(reckless.clone()).expect("valid"),
        &cfg(),
    )
    .expect("demos");
    let summary = AugmentSummary::of(&demos);
    assert!(summary.accepted < summary.picks, "{summary:?}");
    for d in &demos {
        assert_eq!(d.rejection, Rejection::of(&d.metrics));
        match d.rejection {
            Some(Rejection::OffRoad) => assert!(
                d.metrics.max_distance_to_reference() > cfg().metrics.max_distance_to_reference
            ),
            Some(Rejection::RuleInactive) => unreachable!("require_rule is off"),
            Some(_) => assert!(d.metrics.first_any_collision().is_some()),
            None => {}
        }
    }
    let out2 = dir.path().join("reckless.zarr");
    if summary.accepted > 0 {
        let prov =
            write_demonstrations(&out2, &source, &demos, &reckless, &cfg(), false).expect("write");
        assert_eq!(prov.scenes.len(), summary.accepted);
        assert_eq!(prov.rejected, summary.rejected);
        assert_round_trip(&out2, &source, &demos);
    } else {
        let e = write_demonstrations(&out2, &source, &demos, &reckless, &cfg(), false)
            .expect_err("nothing accepted");
        assert!(e.to_string().contains("no demonstration"), "{e}");
        assert!(!out2.exists());
    }
}

#[test]
fn bad_picks_name_the_field_and_write_nothing() {
    let dir = tempfile::tempdir().expect("tmp");
    let source = synth_dataset(dir.path(), 1);
    let ego = ego("assertive-when-followed");
    let pick = |start_frame: usize, combination: u64| CriticalPick {
        scene: 0,
        start_frame,
        steps: 20,
        agents: Vec::new(),
        m: Some(2),
        combination,
    };
    let err = |picks: &[CriticalPick]| {
        demonstrate_all(&source, picks, &ego, &cfg())
            .expect_err("bad pick")
            .to_string()
    };
    let e = err(&[pick(12, 0), pick(12, 4)]);
    assert!(e.contains("combination 4") && e.contains("2^2"), "{e}");
    let e = err(&[pick(5, 0)]);
    assert!(
        e.contains("start_frame 5") && e.contains("10 are needed"),
        "{e}"
    );
    let e = err(&[pick(70, 0)]);
    assert!(e.contains("frame"), "{e}");
    let e = err(&[CriticalPick {
        scene: 3,
        ..pick(12, 0)
    }]);
    assert!(e.contains("scene"), "{e}");
    let e = err(&[CriticalPick {
        agents: vec![crate::TrackId(999_999)],
        ..pick(12, 0)
    }]);
    assert!(e.contains("999999"), "{e}");
    // Each part of an error's chain is said once (anyhow's `{:#}` prints all of them).
    let e = demonstrate_all(&source, &[pick(70, 0)], &ego, &cfg()).expect_err("past the end");
    let chain = crate::testdata::error_chain(&e);
    assert!(chain[0].starts_with("pick scene 0 frame 70: "), "{chain:?}");
    crate::testdata::assert_chain_says_once(&e, "pick scene 0 frame 70");
    let mut set = BehaviourSet::builtin();
    let e = set
        .merge_toml("[behaviours.x\n", "extra.toml")
        .expect_err("bad TOML");
    crate::testdata::assert_chain_says_once(&e, "extra.toml");
    let chain = crate::testdata::error_chain(&e);
    assert!(chain[0].contains("is not valid TOML: "), "{chain:?}");
    // A missing dataset is an error naming it.
    let e = ZarrDataset::open(dir.path().join("nope.zarr")).expect_err("missing");
    assert!(e.to_string().contains("nope.zarr"), "{e}");
    // Nothing was written anywhere.
    let entries: Vec<_> = std::fs::read_dir(dir.path())
        .expect("ls")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name())
        .collect();
    assert_eq!(entries, vec![std::ffi::OsString::from("synth.zarr")]);
}
