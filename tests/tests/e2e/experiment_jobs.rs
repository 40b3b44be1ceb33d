//! The experiment scripts' job control (experiments/jobs.sh): a background job that fails is
//! never lost, whether `throttle` reaps it while making room or `wait_all` does at the end.

use std::path::Path;
use std::process::Command;

/// Runs `body` in bash with experiments/jobs.sh sourced and `JOBS=1`; returns its exit code.
fn with_jobs(body: &str) -> i32 {
    let jobs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/jobs.sh");
    let script = format!(
        "set -euo pipefail\nJOBS=1\nsource '{}'\n{body}",
        jobs.display()
    );
    let out = Command::new("bash")
        .arg("-c")
        .arg(&script)
        .output()
        .expect("bash runs");
    out.status.code().expect("bash exits")
}

#[test]
fn a_job_that_failed_while_throttling_fails_wait_all() {
    // One slot: starting the second job waits for the first, which fails.
    let rc = with_jobs("(sleep 0.1; exit 3) & track\nthrottle\ntrue & track\nwait_all");
    assert_ne!(rc, 0, "the failed first job must fail wait_all");
}

#[test]
fn wait_all_fails_for_a_job_it_reaps_and_passes_when_all_succeed() {
    assert_ne!(with_jobs("(exit 2) & track\nwait_all"), 0);
    assert_eq!(
        with_jobs("true & track\nthrottle\ntrue & track\nwait_all"),
        0
    );
}

/// A job that failed and ended well before wait_all (gone from bash's job table by then) still
/// fails it: walking `jobs -p` lost it every time.
#[test]
fn a_job_that_failed_before_wait_all_fails_it() {
    assert_ne!(with_jobs("(exit 2) & track\nsleep 0.2\nwait_all"), 0);
    assert_eq!(with_jobs("(exit 0) & track\nsleep 0.2\nwait_all"), 0);
}
