//! The Prometheus endpoint (`drfsearch_coordinator::telemetry`, used by `drfsearch coordinator
//! --metrics-listen`; `drfsearch worker --metrics-listen` installs the same exporter through
//! `drfsearch_worker::telemetry`): after a batch searched by a
//! coordinator and a worker in this process, `/metrics` serves both sides' series. The
//! recorder is process-global, so tests running meanwhile can only add to the counters: the
//! checks are lower bounds from this test's own batch. Only this test installs the recorder.

use std::net::SocketAddr;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};

use super::distributed::{
    RunningCoordinator, config, loopback, request, start_worker, stop_workers, submit,
    wait_finished,
};

/// The body of `GET /metrics` (plain HTTP/1.0: the exporter's text format needs no client).
async fn scrape(addr: SocketAddr) -> String {
    let mut s = tokio::net::TcpStream::connect(addr)
        .await
        .expect("connect to the metrics endpoint");
    s.write_all(b"GET /metrics HTTP/1.0\r\nHost: localhost\r\n\r\n")
        .await
        .expect("request");
    let mut text = String::new();
    s.read_to_string(&mut text).await.expect("response");
    assert!(
        text.starts_with("HTTP/1.0 200") || text.starts_with("HTTP/1.1 200"),
        "{text}"
    );
    text
}

/// The sum of a series' samples over its label sets (0 when it is absent).
fn value(text: &str, name: &str) -> f64 {
    text.lines()
        .filter(|l| {
            l.strip_prefix(name)
                .is_some_and(|rest| rest.starts_with(' ') || rest.starts_with('{'))
        })
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_metrics_endpoint_serves_coordinator_and_worker_series() {
    let addr = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
        l.local_addr().expect("port")
    };
    drfsearch_coordinator::telemetry::install_prometheus(addr).expect("exporter");

    let dir = tempfile::tempdir().expect("tempdir");
    // M = 4: 16 combinations in 4 shards of one scene, so the worker (capacity 1, prefetch 1)
    // gets its first two leases with the window and a later one without it.
    // Leases long enough that a loaded machine (the whole suite runs in this process) cannot
    // let one expire: an expired lease's shard is revoked, not reported, and the counts below
    // are exact for this batch.
    let cfg = drfsearch_coordinator::Config {
        lease_duration: Duration::from_secs(30),
        ..config(4)
    };
    let c = RunningCoordinator::start(&dir.path().join("r.db"), cfg, loopback()).await;
    let worker = start_worker(c.addr, "metrics", 1, dir.path());
    let mut client = c.client().await;
    let batch = submit(&mut client, request("replay", &[10], 4, "metrics")).await;
    let b = wait_finished(&mut client, &batch, Duration::from_secs(60)).await;
    assert_eq!(
        b.batch.map(|s| s.status()),
        Some(drfsearch_proto::v1::BatchStatus::Succeeded)
    );
    // The reaper sets the gauges on its next tick (every 100 ms here), and a worker counts a
    // shard as reported when the coordinator's reply reaches it, which can be after the batch
    // is already complete: scrape until every series reaches its bound (at most 10 s).
    let expected = [
        ("drfsearch_batches_submitted_total", 1.0),
        ("drfsearch_leases_granted_total", 4.0),
        ("drfsearch_results_persisted_total", 16.0),
        ("drfsearch_scenes_completed_total", 1.0),
        ("drfsearch_workers_live", 1.0),
        ("drfsearch_poll_seconds_count", 4.0),
        ("drfsearch_worker_rollouts_total", 16.0),
        ("drfsearch_worker_shards_reported_total", 4.0),
        ("drfsearch_worker_shard_seconds_count", 4.0),
        ("drfsearch_worker_scenario_windows_decoded_total", 1.0),
        ("drfsearch_worker_scenario_cache_hits_total", 1.0),
        ("drfsearch_batches{status=\"succeeded\"}", 1.0),
    ];
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    let text = loop {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let text = scrape(addr).await;
        let done = expected
            .iter()
            .all(|(name, at_least)| value(&text, name) >= *at_least);
        if done || tokio::time::Instant::now() >= deadline {
            break text;
        }
    };
    for (name, at_least) in expected {
        let v = value(&text, name);
        assert!(
            v >= at_least,
            "{name} = {v}, expected at least {at_least}\n{text}"
        );
    }
    assert!(
        text.contains("drfsearch_queue_depth_shards"),
        "queue depth gauge missing\n{text}"
    );
    // drfsearch_batches{status}: every status is a series, 0 when no batch has it; this
    // database's counts are exact (the scrape above may carry another test's coordinator's).
    for status in ["pending", "running", "succeeded", "failed", "cancelled"] {
        let series = format!("drfsearch_batches{{status=\"{status}\"}} ");
        assert!(
            text.lines().any(|l| l.starts_with(&series)),
            "{series}missing\n{text}"
        );
    }
    let counts = c
        .coordinator()
        .store
        .batch_counts()
        .await
        .expect("batch counts");
    let counts: Vec<(&str, u64)> = counts.iter().map(|(s, n)| (s.as_str(), *n)).collect();
    assert_eq!(
        counts,
        [
            ("pending", 0),
            ("running", 0),
            ("succeeded", 1),
            ("failed", 0),
            ("cancelled", 0)
        ]
    );
    stop_workers(vec![worker]).await;
    c.stop().await;
}
