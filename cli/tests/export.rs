//! `drfsearch export` end to end through the binary: `critical`'s picks of a synthetic dataset
//! exported in both formats with their index, and bad input refused with an error that names
//! the flag or file, with nothing written. (The formats' own checkers and the pose-by-pose
//! round trip are in the e2e suite, `export_formats`.)

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod support;
use support::entries;

fn drfsearch(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_drfsearch"))
        .args(args)
        .current_dir(cwd)
        .env_remove("DRFSEARCH_DATA")
        .env_remove("DRFSEARCH_LYFT_SAMPLE")
        .output()
        .expect("running drfsearch")
}

fn ok(out: Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        out.status.success(),
        "{}\n{stderr}",
        String::from_utf8_lossy(&out.stdout)
    );
    stderr
}

fn fails(out: Output) -> String {
    assert!(
        !out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// A synthetic dataset and `critical`'s picks of it (M = 3, two windows).
fn picks(dir: &Path) -> (PathBuf, PathBuf) {
    let data = dir.join("synth.zarr");
    ok(drfsearch(
        &[
            "synth",
            "--scenes",
            "2",
            "--seed",
            "5",
            "--out",
            "synth.zarr",
        ],
        dir,
    ));
    ok(drfsearch(
        &[
            "critical",
            "--data",
            "synth.zarr",
            "--agents",
            "3",
            "--allow-fewer",
            "--starts",
            "10",
            "--steps",
            "20",
            "--out",
            "picks.json",
        ],
        dir,
    ));
    (data, dir.join("picks.json"))
}

#[test]
fn critical_picks_export_to_both_formats_with_an_index() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path();
    let (_, picks) = picks(dir);
    let doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&picks).expect("picks")).expect("json");
    assert_eq!(doc["policy"], "replay");
    assert_eq!(doc["dataset"]["sha256"].as_str().map(str::len), Some(64));
    let n = doc["picks"].as_array().expect("picks").len();
    assert!(n >= 1, "{doc}");

    // The dataset comes from the picks file: no --data needed.
    ok(drfsearch(
        &[
            "export",
            "--picks",
            "picks.json",
            "--format",
            "xosc",
            "--out",
            "xosc",
        ],
        dir,
    ));
    let index: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("xosc/index.json")).expect("index"))
            .expect("json");
    assert_eq!(index["format"], "xosc");
    let files = index["files"].as_array().expect("files");
    assert_eq!(files.len(), n);
    for f in files {
        let name = f["file"].as_str().expect("file");
        let xml = std::fs::read_to_string(dir.join("xosc").join(name)).expect("xosc");
        assert!(
            xml.contains("<FileHeader revMajor=\"1\" revMinor=\"2\""),
            "{name}"
        );
        assert_eq!(f["provenance"]["ego_trajectory"], "simulated");
    }

    ok(drfsearch(
        &[
            "export",
            "--picks",
            "picks.json",
            "--only",
            "0",
            "--format",
            "scenarionet",
            "--ego-trajectory",
            "logged",
            "--out",
            "sn",
        ],
        dir,
    ));
    let names = entries(&dir.join("sn"));
    assert_eq!(names.len(), 4, "{names:?}");
    assert!(names.contains(&"dataset_summary.pkl".to_string()));
    assert!(names.contains(&"dataset_mapping.pkl".to_string()));
    assert!(
        names
            .iter()
            .any(|n| n.starts_with("sd_drfsearch_") && n.ends_with(".pkl"))
    );
}

#[test]
fn bad_input_names_the_flag_or_file_and_writes_nothing() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path();
    let (_, picks) = picks(dir);
    let before = entries(dir);
    let export = |extra: &[&str]| {
        let mut args = vec!["export", "--out", "out"];
        args.extend_from_slice(extra);
        drfsearch(&args, dir)
    };

    let e = fails(export(&["--picks", "picks.json", "--format", "opendrive"]));
    assert!(
        e.contains("--format")
            && e.contains("unknown format `opendrive`: expected xosc or scenarionet"),
        "{e}"
    );

    // A combination out of range for the pick's three agents.
    let mut doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&picks).expect("picks")).expect("json");
    let agents = doc["picks"][0]["agents"].as_array().expect("agents").len();
    doc["picks"][0]["combination"] = (1u64 << agents).into();
    std::fs::write(dir.join("bad-combination.json"), doc.to_string()).expect("write");
    let e = fails(export(&[
        "--picks",
        "bad-combination.json",
        "--format",
        "xosc",
    ]));
    assert!(
        e.contains("bad-combination.json: pick 0")
            && e.contains(&format!(
                "combination {} is not below 2^{agents} = {}",
                1u64 << agents,
                1u64 << agents
            )),
        "{e}"
    );

    // Another dataset than the one the picks were searched on.
    ok(drfsearch(
        &[
            "synth",
            "--scenes",
            "2",
            "--seed",
            "6",
            "--out",
            "other.zarr",
        ],
        dir,
    ));
    let e = fails(export(&[
        "--picks",
        "picks.json",
        "--data",
        "other.zarr",
        "--format",
        "xosc",
    ]));
    assert!(
        e.contains("--data other.zarr: not the dataset the picks name"),
        "{e}"
    );

    // Another policy than the one the picks were searched against.
    let e = fails(export(&[
        "--picks",
        "picks.json",
        "--ego",
        "stop",
        "--format",
        "xosc",
    ]));
    assert!(e.contains("searched against `replay`"), "{e}");

    // An existing output is kept.
    std::fs::create_dir(dir.join("out")).expect("mkdir");
    std::fs::write(dir.join("out/mine.txt"), "keep me").expect("write");
    let e = fails(export(&["--picks", "picks.json", "--format", "xosc"]));
    assert!(
        e.contains("out: exists (pass --overwrite to replace it)"),
        "{e}"
    );
    assert_eq!(entries(&dir.join("out")), ["mine.txt"]);
    std::fs::remove_dir_all(dir.join("out")).expect("rm");

    let mut after = entries(dir);
    after.retain(|n| n != "bad-combination.json" && n != "other.zarr");
    assert_eq!(after, before, "nothing written");
}
