//! `bench_up::run` on three windows of the sample with one and two embedded workers: every run
//! is checked bit for bit against the in-process search inside `run` (an error otherwise), a
//! scene leased whole steps exactly the in-process search's worlds, and each run is reported
//! (two in-process searches at once among them).

use drfsearch_coordinator::{Config, PolicyVersion};
use drfsearch_harness::bench_up::{BenchUpConfig, Event, run};
use drfsearch_harness::embedded::Setup;
use drfsearch_proto::v1 as pb;
use drfsearch_sim::testdata::require_lyft_sample;
use drfsearch_worker::service::{WorkerConfig, builtin_policies};

/// An embedded set-up on the sample, `worker_counts` timed once each.
fn config(worker_counts: Vec<u32>, side_by_side: bool) -> BenchUpConfig {
    let sample = require_lyft_sample();
    let setup = Setup {
        config: Config {
            dataset_roots: vec![sample],
            ..Config::default()
        },
        policies: builtin_policies()
            .into_iter()
            .map(|(v, p)| (PolicyVersion::parse(v).expect("a built-in version"), p))
            .collect(),
    };
    BenchUpConfig {
        worker_counts,
        repeat: 1,
        worker: WorkerConfig {
            policy_cache_dir: tempfile::tempdir().expect("tempdir").keep(),
            ..WorkerConfig::default()
        },
        setup,
        side_by_side,
    }
}

/// Three windows of the sample at M = 4, 20 steps, the replayed ego.
fn request(keep_series: Option<u32>) -> pb::SubmitBatchRequest {
    let sample = require_lyft_sample();
    let scenes = [10, 40, 70]
        .map(|start| pb::SceneInput {
            source: Some(pb::scene_input::Source::Dataset(pb::DatasetSceneRef {
                dataset_path: sample.to_string_lossy().into_owned(),
                scene_index: 0,
                start_frame: start,
            })),
            ..Default::default()
        })
        .to_vec();
    pb::SubmitBatchRequest {
        scenes,
        settings: Some(pb::SearchSettings {
            agents: 4,
            radius_m: 60.0,
            allow_fewer: true,
            steps: 20,
            keep_series,
            ..Default::default()
        }),
        policy_version: "replay".into(),
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_and_two_workers_match_the_in_process_search_and_its_worlds() {
    let cfg = config(vec![1, 2], true);
    let request = request(None);
    let mut events = Vec::new();
    let report = run(&cfg, &request, |e| events.push(e.clone()))
        .await
        .expect("bench-up");
    assert_eq!(report.scenes, 3);
    assert!(report.combinations >= 3, "{report:?}");
    assert_eq!(
        report.timed.iter().map(|t| t.workers).collect::<Vec<_>>(),
        [1, 2]
    );
    for t in &report.timed {
        assert_eq!(t.worlds_stepped, report.worlds_stepped, "{t:?}");
        assert_eq!(t.combination_steps, report.combination_steps, "{t:?}");
        assert!(t.best > 0.0);
    }
    let in_process = events
        .iter()
        .filter(|e| matches!(e, Event::InProcess { .. }))
        .count();
    let pairs = events
        .iter()
        .filter(
            |e| matches!(e, Event::SideBySide { seconds, .. } if seconds.iter().all(|s| *s > 0.0)),
        )
        .count();
    assert_eq!((events.len(), in_process, pairs), (4, 1, 1), "{events:?}");
    assert!(report.side_by_side.is_some_and(|s| s > 0.0), "{report:?}");
    let printed = report.to_string();
    assert!(
        printed.contains("up --workers 2:")
            && printed.contains("the same worlds as in process")
            && printed.contains("two in-process searches at once"),
        "{printed}"
    );
}

/// A batch that keeps the series of only its most critical combinations stores no others: the
/// in-process search it is checked against keeps the same ones (its other results the same
/// bits), so the check passes, here with one series kept of each scene's combinations.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_keeping_few_series_matches_the_in_process_search_keeping_the_same() {
    let cfg = config(vec![1], false);
    let report = run(&cfg, &request(Some(1)), |_| {})
        .await
        .expect("bench-up with one series kept per scene");
    assert_eq!(report.scenes, 3);
    assert!(report.combinations > report.scenes, "{report:?}");
}
