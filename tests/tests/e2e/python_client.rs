//! The wire contract used from outside Rust: a Python client generated from `proto/` with
//! grpcio-tools (from PyPI, in a virtualenv the test makes under `target/`) submits a batch to a real coordinator with
//! real workers, retries the submit with the same idempotency key, watches it to the end and
//! reads every combination result; they must equal the in-process search.

use std::path::PathBuf;
use std::process::Command;

use drfsearch_sim::rollout::ScriptedEgo;
use drfsearch_sim::search::{SearchConfig, SelectionConfig, exhaustive};
use drfsearch_tests::sample_scenario;

use super::distributed::{RunningCoordinator, config, start_worker};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_generated_python_client_submits_and_reads_results() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let script = root.join("tests/python/client.py");
    let proto = root.join("proto/proto");
    // grpcio-tools (from PyPI) in a virtualenv of the test's own under target/.
    let python = drfsearch_tests::python_env("grpc", &[&["grpcio-tools==1.86.0"]]);

    let dir = tempfile::tempdir().expect("tempdir");
    let coord = RunningCoordinator::start(
        &dir.path().join("py.db"),
        config(4),
        "127.0.0.1:0".parse().expect("addr"),
    )
    .await;
    let workers: Vec<_> = (0..2)
        .map(|i| start_worker(coord.addr, &format!("py-{i}"), 2, dir.path()))
        .collect();

    let dataset = drfsearch_sim::testdata::require_lyft_sample();
    let addr = coord.addr.to_string();
    let output = tokio::task::spawn_blocking(move || {
        Command::new(&python)
            .arg(&script)
            .arg(&proto)
            .arg(&addr)
            .arg("replay")
            .arg(&dataset)
            .arg("10")
            .output()
            .expect("run the python client")
    })
    .await
    .expect("join");
    assert!(
        output.status.success(),
        "python client failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let reply: serde_json::Value =
        serde_json::from_slice(&output.stdout).expect("the client prints JSON");

    // The same search in process: M = 4, radius 60 m, 20 steps from frame 10, log-replay ego.
    let cfg = SearchConfig {
        selection: SelectionConfig {
            agents: 4,
            radius: 60.0,
            max_agents: 8,
            ..SelectionConfig::default()
        },
        ..SearchConfig::default()
    };
    let expected = exhaustive(&sample_scenario(10, 20), &ScriptedEgo::Replay, &cfg, 1)
        .expect("in-process search");

    assert_eq!(reply["status"], "BATCH_STATUS_SUCCEEDED", "{reply}");
    let results = reply["results"].as_array().expect("results");
    assert_eq!(results.len(), expected.results.len());
    for (got, want) in results.iter().zip(&expected.results) {
        assert_eq!(got["index"].as_u64(), Some(want.index));
        assert_eq!(
            got["cost"].as_f64(),
            Some(want.cost),
            "combination {}",
            want.index
        );
        assert_eq!(got["accidents"].as_u64(), Some(want.terms.accidents as u64));
    }
    assert_eq!(reply["critical"].as_u64(), Some(expected.critical));

    for (token, handle) in workers {
        token.cancel();
        handle.await.expect("worker");
    }
    coord.stop().await;
}
