//! A newcomer's first commands on a machine with nothing but the binary: the built `drfsearch`
//! copied to an empty folder (no checkout, no Lyft sample above it) and run there with no
//! environment variables at all, as an installed binary runs. `cycle` (on a small
//! configuration; the README's default is the same code on more windows) writes Table 2 and
//! the before/after GIF, `up --submit` searches and prints its batch, both on the embedded
//! synthetic default, as do the in-process commands, and a wrong `--data` fails before any
//! work with what was expected there.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod support;
use support::entries;

/// The binary, placed in a fresh empty folder (hard-linked where the file system allows: the
/// process sees only its new path, as a copy would, without writing 150 MB of debug binary).
fn fresh_folder() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("tempdir");
    let exe = dir.path().join("drfsearch");
    let built = env!("CARGO_BIN_EXE_drfsearch");
    if std::fs::hard_link(built, &exe).is_err() {
        std::fs::copy(built, &exe).expect("copying the binary");
    }
    (dir, exe)
}

/// Runs the copied binary in its folder with an empty environment.
fn run(exe: &Path, args: &[&str]) -> Output {
    Command::new(exe)
        .args(args)
        .current_dir(exe.parent().expect("folder"))
        .env_clear()
        .output()
        .expect("running drfsearch")
}

fn text(out: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn cycle_and_up_submit_run_in_an_empty_folder_without_environment() {
    let (dir, exe) = fresh_folder();
    let out = run(
        &exe,
        &[
            "cycle",
            "--synth-scenes",
            "4",
            "--scenes",
            "0-1",
            "--starts",
            "10",
            "--agents",
            "3",
            "--train-iterations",
            "6",
        ],
    );
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "cycle failed:\n{stdout}\n{stderr}");
    assert!(
        stderr.lines().next()
            == Some(
                "no Lyft sample found; using 4 synthetic scenes, seed 101; pass --data to use yours"
            ),
        "{stderr}"
    );
    assert!(stdout.contains("Table 2: "), "{stdout}");
    assert!(
        stderr.contains("(DAgger fine-tuning in the critical traffic, the DRF ego as the expert)")
            && stderr.contains("DAgger critical windows: "),
        "the cycle fine-tunes in DAgger mode by default and says so: {stderr}"
    );
    let cycle = dir.path().join("out/cycle");
    let gif = std::fs::read(cycle.join("before-after.gif")).expect("the GIF");
    assert!(gif.starts_with(b"GIF89a"));
    let table: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cycle.join("table2.json")).expect("table"))
            .expect("JSON");
    let rows: Vec<(&str, &str, &str, u64)> = table["rows"]
        .as_array()
        .expect("rows")
        .iter()
        .map(|r| {
            (
                r["windows"].as_str().unwrap_or_default(),
                r["scenario"].as_str().unwrap_or_default(),
                r["policy"].as_str().unwrap_or_default(),
                r["scenarios"].as_u64().unwrap_or_default(),
            )
        })
        .collect();
    // Two synthetic windows of two scenes, and no sample windows: there is no sample here.
    // The default split holds one scene out; the other is the round's one in-sample window.
    let mut expected = Vec::new();
    for (windows, scenarios) in [
        ("held-out", &["log-replay", "critical", "own-critical"][..]),
        ("in-sample", &["log-replay", "critical"]),
    ] {
        for scenario in scenarios {
            for policy in ["parent", "control", "child"] {
                expected.push((windows, *scenario, policy, 1));
            }
        }
    }
    assert_eq!(rows, expected);
    assert_eq!(table["round"]["held_out_windows"], 1);
    assert!(
        stdout.contains("child vs control on held-out critical windows"),
        "{stdout}"
    );
    assert!(stdout.contains("power: 1 paired windows"), "{stdout}");

    let out = run(&exe, &["up", "--submit"]);
    let (stdout, stderr) = text(&out);
    assert!(
        out.status.success(),
        "up --submit failed:\n{stdout}\n{stderr}"
    );
    assert!(
        stderr.starts_with(
            "no Lyft sample found; using 60 synthetic scenes, seed 101; pass --data to use yours\n"
        ),
        "{stderr}"
    );
    assert!(
        stdout.contains("Succeeded: policy replay, M = 6, 40 steps"),
        "{stdout}"
    );
    assert!(stdout.contains("Complete"), "{stdout}");
    assert!(dir.path().join("drfsearch-synth.zarr/.zgroup").is_file());
}

/// The commands that read a scenario or a dataset in process (and `bench-up` and `chaos`,
/// whose services serve it) run on the synthetic default too, say so in their first line, and
/// leave nothing in the folder but what they were asked to write; `chaos` counts its batch
/// before it writes anything and refuses one too short, saying what to pass.
#[test]
fn the_in_process_commands_run_on_the_synthetic_default_and_leave_nothing_behind() {
    let (dir, exe) = fresh_folder();
    let notice =
        "no Lyft sample found; using 60 synthetic scenes, seed 101; pass --data to use yours";
    for (args, says) in [
        (
            &["search", "--agents", "3"][..],
            "combinations with an accident: ",
        ),
        (&["simulate", "--steps", "10"], "max ego risk"),
        (&["inspect", "--scenes", "2"], "pedestrian"),
        (&["render", "--out", "frame.png", "--steps", "5"], ""),
        (
            &["bench-up", "--agents", "3", "--worker-counts", "1"],
            "results: every run bit-identical to the in-process search",
        ),
        (
            &["chaos", "--worker-processes", "2"],
            "lost 0, unexpected 0",
        ),
    ] {
        let out = run(&exe, args);
        let (stdout, stderr) = text(&out);
        assert!(out.status.success(), "{args:?} failed:\n{stdout}\n{stderr}");
        assert_eq!(stderr.lines().next(), Some(notice), "{args:?}: {stderr}");
        assert!(stdout.contains(says), "{args:?}: {stdout}");
    }
    let png = std::fs::read(dir.path().join("frame.png")).expect("the frame");
    assert!(png.starts_with(b"\x89PNG"));

    let out = run(&exe, &["chaos", "--start", "10"]);
    let (_, stderr) = text(&out);
    assert!(!out.status.success());
    assert!(
        stderr.contains("1 window(s) of at most 4 shards are too few")
            && stderr.contains("pass more windows, e.g. `--start 0-29"),
        "{stderr}"
    );
    assert_eq!(
        entries(dir.path()),
        ["drfsearch", "frame.png"],
        "nothing else written"
    );
}

/// The README's data commands chain with their defaults: every window `critical` searches by
/// default leaves `augment` the history it writes before a demonstration, so each pick becomes
/// a demonstration or a counted rejection, never an error that stops the run.
#[test]
fn critical_picks_become_demonstrations_with_the_defaults_of_both() {
    let (dir, exe) = fresh_folder();
    let steps = [
        &["synth", "--scenes", "2", "--out", "synth.zarr"][..],
        &[
            "critical",
            "--data",
            "synth.zarr",
            "--agents",
            "3",
            "--allow-fewer",
            "--out",
            "picks.json",
        ],
        &[
            "augment",
            "--data",
            "synth.zarr",
            "--picks",
            "picks.json",
            "--out",
            "aug.zarr",
            "--json",
        ],
    ];
    let mut last = String::new();
    for args in steps {
        let out = run(&exe, args);
        let (stdout, stderr) = text(&out);
        assert!(out.status.success(), "{args:?} failed:\n{stdout}\n{stderr}");
        last = stdout;
    }
    let picks: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("picks.json")).expect("picks"))
            .expect("JSON");
    let picks = picks["picks"].as_array().expect("a list of picks").len();
    assert!(picks >= 8, "two scenes give several windows each: {picks}");
    let summary: serde_json::Value = serde_json::from_str(&last).expect("augment's JSON");
    let (accepted, rejected) = (
        summary["summary"]["accepted"].as_u64().expect("accepted"),
        summary["rejected"].as_array().expect("rejected").len() as u64,
    );
    assert_eq!(summary["summary"]["picks"].as_u64(), Some(picks as u64));
    assert_eq!(accepted + rejected, picks as u64, "{summary}");
    assert!(accepted > 0, "{summary}");
    assert!(dir.path().join("aug.zarr/.zgroup").is_file());
}

/// A path that is not a dataset, and cycle settings that cannot run, fail at once, naming the
/// flag and what was expected, and leave nothing behind.
#[test]
fn a_wrong_dataset_fails_before_any_work() {
    let (dir, exe) = fresh_folder();
    std::fs::write(dir.path().join("README.md"), "# not a dataset").expect("write");
    for args in [
        &["cycle", "--data", "README.md"][..],
        &["up", "--submit", "--data", "README.md"],
    ] {
        let out = run(&exe, args);
        let (_, stderr) = text(&out);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(
            stderr.contains("--data README.md")
                && stderr.contains("README.md: not a Lyft zarr dataset (no .zgroup)"),
            "{args:?}: {stderr}"
        );
        assert!(!stderr.contains("Not a directory"), "{stderr}");
    }
    // Cycle settings that cannot run: the flag named, nothing written.
    for (args, says) in [
        (
            &["cycle", "--scenes", "0-1", "--validation-fraction", "1"][..],
            "--validation-fraction 1 holds out all 2 distinct scenes searched",
        ),
        (
            &["cycle", "--validation-fraction", "1.5"],
            "invalid value '1.5' for '--validation-fraction <VALIDATION_FRACTION>'",
        ),
        (
            &["cycle", "--generations", "0"],
            "invalid value '0' for '--generations <GENERATIONS>'",
        ),
        (
            &["cycle", "--fine-tuning", "replay"],
            "invalid value 'replay' for '--fine-tuning <FINE_TUNING>': unknown fine-tuning mode \
             `replay`: expected `dagger` or `demonstrations`",
        ),
    ] {
        let out = run(&exe, args);
        let (_, stderr) = text(&out);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(stderr.contains(says), "{args:?}: {stderr}");
    }
    let out = run(&exe, &["up", "--submit", "--data", "missing.zarr"]);
    let (_, stderr) = text(&out);
    assert!(
        stderr.contains("missing.zarr: not a Lyft zarr dataset (no such file or folder)"),
        "{stderr}"
    );
    assert_eq!(
        entries(dir.path()),
        ["README.md", "drfsearch"],
        "nothing written"
    );
}
