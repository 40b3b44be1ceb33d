//! `drfsearch chaos`, light: the real binary runs a coordinator (default `--max-attempts`) and
//! four worker processes on loopback over 30 windows of the sample (M = 6) while workers are
//! killed, frozen and drained (one kill and one freeze at fixed fractions of the batch, others at
//! random times) and the coordinator is killed and stopped, then checks every
//! shard done within its attempts and every result stored and bit-identical to the in-process
//! search. The full run (200 scenes, three restarts, two rolling drains) is docs/OPERATIONS.md's
//! command.

use std::path::Path;
use std::process::{Command, Output};

use drfsearch_sim::testdata::require_lyft_sample;

/// `drfsearch chaos` on the sample with `args`, its folder in `dir`.
fn chaos(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_drfsearch"))
        .arg("chaos")
        .arg("--data")
        .arg(require_lyft_sample())
        .args(args)
        .arg("--dir")
        .arg(dir)
        .env_remove("DRFSEARCH_DATA")
        .output()
        .expect("running drfsearch chaos")
}

/// A run's stdout and stderr, once it has passed (else both, in the failure).
fn passed(out: &Output) -> (String, String) {
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        out.status.success(),
        "chaos failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    (stdout, stderr)
}

#[test]
fn a_batch_survives_killed_frozen_workers_and_coordinator_restarts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = chaos(
        dir.path(),
        &[
            "--start",
            "0-29",
            "--agents",
            "6",
            "--allow-fewer",
            "--steps",
            "30",
            "--restarts",
            "2",
            "--rolling-drains",
            "1",
            "--kill-every-s",
            "1.5",
            "--chaos-lease-s",
            "3",
            "--chaos-shard-size",
            "8",
            "--timeout-s",
            "300",
            "--seed",
            "7",
        ],
    );
    let (stdout, stderr) = passed(&out);
    assert!(stdout.contains("lost 0, unexpected 0"), "{stdout}");
    assert!(
        stdout.contains("rolling drains: 1 (4 workers drained)"),
        "{stdout}"
    );
    assert!(
        stdout.contains("rows miss or exceed their range 0, rows naming another shard 0"),
        "{stdout}"
    );
    assert!(
        stdout.contains("coordinator restarts (SIGKILL, SIGTERM in turn): 2"),
        "{stdout}"
    );
    // A worker killed and one frozen while the batch runs, whatever the random blows' clock
    // (a fast machine can finish the light batch before the first of them).
    for blow in ["SIGKILL worker", "SIGSTOP worker"] {
        assert!(
            stderr
                .lines()
                .filter(|l| l.contains(blow))
                .any(|l| work_left(l).expect("done/total combinations")),
            "no `{blow}` while work was left:\n{stderr}"
        );
    }
    let dealt = |what: &str| -> u32 {
        let (_, rest) = stdout.split_once(what).expect(what);
        let n = rest
            .trim_start()
            .split(|c: char| !c.is_ascii_digit())
            .next();
        n.and_then(|n| n.parse().ok()).expect(what)
    };
    assert!(dealt("worker kills (SIGKILL):") >= 1, "{stdout}");
    assert!(
        dealt("worker freezes (SIGSTOP past the lease):") >= 1,
        "{stdout}"
    );
    let checked = stdout
        .lines()
        .find_map(|l| l.trim().strip_prefix("results checked: "))
        .expect("a results line");
    let (got, rest) = checked.split_once(" of ").expect("N of M");
    let want = rest.split_once(',').expect("M,").0;
    assert_eq!(got, want, "{stdout}");
    assert!(got.parse::<u64>().expect("a count") > 0);
}

/// Whether an event line's `done/total combinations` has combinations left.
fn work_left(line: &str) -> Option<bool> {
    let counts = line.split_whitespace().find(|w| w.contains('/'))?;
    let (done, total) = counts.split_once('/')?;
    Some(done.parse::<u64>().ok()? < total.parse::<u64>().ok()?)
}

/// With no batch flags, `chaos` runs the light check on the sample: 30 windows of scene 0 at
/// the default 40 steps and M = 6, searched with fewer agents where a window has fewer (a few of
/// the sample's have five vehicles in range all along), every result checked.
#[test]
fn with_no_batch_flags_the_light_check_runs_on_the_sample() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = chaos(
        dir.path(),
        &[
            "--worker-processes",
            "2",
            "--restarts",
            "1",
            "--rolling-drains",
            "1",
        ],
    );
    let (stdout, stderr) = passed(&out);
    assert!(stderr.contains("chaos: 30 scenes"), "{stderr}");
    assert!(stdout.contains("lost 0, unexpected 0"), "{stdout}");
}

/// One window is too short a batch for the default restarts and drains: refused before any
/// process starts, with the light run's flags as the hint.
#[test]
fn a_batch_too_short_for_its_restarts_is_refused_before_it_starts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = chaos(dir.path(), &["--start", "10"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("too few for 3 coordinator restarts and 2 rolling drains")
            && stderr.contains("--start 0-29"),
        "{stderr}"
    );
    assert_eq!(
        std::fs::read_dir(dir.path())
            .expect("the run's folder")
            .count(),
        0,
        "nothing was started"
    );
}
