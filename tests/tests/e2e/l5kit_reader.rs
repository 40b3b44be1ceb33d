//! Augmented demonstrations are real Lyft-format data: l5kit's own `ChunkedDataset` (from PyPI,
//! without its torch dependencies, in a virtualenv the test makes under `target/`) opens what
//! `augment` writes, with the sample's dtypes, and sees the unrolled ego and agents at the
//! simulated positions, bit for bit.

use std::path::PathBuf;
use std::process::Command;

use drfsearch_sim::augment::{
    AugmentConfig, BehaviourSet, CriticalPick, DrfEgo, demonstrate_all, write_demonstrations,
};
use drfsearch_sim::search::SelectionConfig;
use drfsearch_sim::zarr::ZarrDataset;
use serde_json::Value;

fn l5kit_read(path: &std::path::Path) -> Value {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("python/l5kit_read.py");
    let python = drfsearch_tests::python_env(
        "l5kit",
        &[
            &["numpy<2.3", "zarr==2.18.7", "prettytable==3.16.0"],
            &["--no-deps", "l5kit==1.5.0"],
        ],
    );
    let out = Command::new(python)
        .arg(&script)
        .arg(path)
        .output()
        .expect("python3 must be on PATH");
    assert!(
        out.status.success(),
        "l5kit could not read {}:\n{}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the script prints JSON")
}

#[test]
fn l5kit_reads_augmented_demonstrations_as_written() {
    let sample = drfsearch_sim::testdata::require_lyft_sample();
    let source = ZarrDataset::open(&sample).expect("sample");
    let cfg = AugmentConfig {
        selection: SelectionConfig {
            radius: 80.0,
            ..SelectionConfig::default()
        },
        ..AugmentConfig::default()
    };
    let behaviour = BehaviourSet::builtin()
        .get("assertive-when-followed")
        .expect("builtin");
    let picks: Vec<CriticalPick> = [(40, 0b011), (120, 0b101)]
        .into_iter()
        .map(|(start_frame, combination)| CriticalPick {
            scene: 0,
            start_frame,
            steps: 30,
            agents: Vec::new(),
            m: Some(3),
            combination,
        })
        .collect();
    let demos = demonstrate_all(
        &source,
        &picks,
        &DrfEgo::new(behaviour.clone()).expect("valid"),
        &cfg,
    )
    .expect("demonstrations");
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("aug.zarr");
    write_demonstrations(&out, &source, &demos, &behaviour, &cfg, false).expect("write");

    let real = l5kit_read(&sample);
    let aug = l5kit_read(&out);
    assert_eq!(
        aug["dtypes"], real["dtypes"],
        "same record layout as the sample"
    );
    assert_eq!(
        aug["attrs"]["drfsearch_augmentation"]["behaviour"]["name"],
        "assertive-when-followed"
    );
    let accepted: Vec<_> = demos.iter().filter(|d| d.rejection.is_none()).collect();
    let scenes = aug["scenes"].as_array().expect("scenes");
    assert_eq!(scenes.len(), accepted.len());
    for (s, d) in scenes.iter().zip(accepted) {
        let h = cfg.history;
        assert_eq!(s["frames"], h + d.rollout.steps + 1);
        for t in 0..=d.rollout.steps {
            let e = &s["ego"][h + t];
            let want = d.rollout.ego[t];
            assert_eq!(
                (e[0].as_f64(), e[1].as_f64()),
                (Some(want.x), Some(want.y)),
                "ego at step {t}"
            );
            for (id, a) in d.rollout.controlled.iter().zip(d.rollout.controlled_at(t)) {
                let got = s["agents"][h + t]
                    .as_array()
                    .expect("agents")
                    .iter()
                    .find(|r| r[0].as_u64() == Some(id.0))
                    .expect("controlled agent");
                assert_eq!(
                    (got[1].as_f64(), got[2].as_f64()),
                    (Some(a.position.x), Some(a.position.y)),
                    "track {id} at step {t}"
                );
            }
        }
    }
}
