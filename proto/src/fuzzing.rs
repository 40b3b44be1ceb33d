//! Properties of the wire-to-domain conversions on arbitrary bytes, shared by the cargo-fuzz
//! target `wire_convert` (`fuzz/`, nightly) and the bounded proptest tests of this crate
//! (`convert::tests_fuzz`), so both check the same thing.
//!
//! The bytes are decoded (prost) as each message the conversions take; a conversion returns
//! its value or field violations, never panics, and a value that converts encodes back (`From`)
//! to a message that converts to the same value, bit for bit.
//!
//! Not a public API: hidden from the docs, only for `fuzz/` and tests.

use drfsearch_sim::drf::DrfParams;
use drfsearch_sim::metrics::{Metrics, MetricsConfig};
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::search::CombinationResult;
use prost::Message;

use crate::convert::Violations;
use crate::convert::params::{apply_overrides, window_config};
use crate::v1 as pb;

/// Every violation names a field (or the message itself) and says what is wrong.
fn described(v: &Violations) {
    assert!(!v.is_empty(), "an error without violations");
    for f in &v.0 {
        assert!(
            !f.description.is_empty(),
            "violation of {} says nothing",
            f.field
        );
    }
    let _ = v.to_string();
}

/// `pb::Scenario` -> `Scenario` -> `pb::Scenario`: the same message, bit for bit.
pub fn scenario(data: &[u8]) {
    let Ok(m) = pb::Scenario::decode(data) else {
        return;
    };
    match Scenario::try_from(&m) {
        Ok(s) => {
            let back = pb::Scenario::from(&s);
            assert_eq!(
                back.encode_to_vec(),
                m.encode_to_vec(),
                "scenario round trip"
            );
        }
        Err(v) => described(&v),
    }
}

/// `pb::CombinationResult` -> `CombinationResult` -> wire -> the same value (compared as
/// encoded bytes, so that floats compare bit for bit).
pub fn combination_result(data: &[u8]) {
    let Ok(m) = pb::CombinationResult::decode(data) else {
        return;
    };
    match CombinationResult::try_from(&m) {
        Ok(r) => {
            let wire = pb::CombinationResult::from(&r);
            let again = CombinationResult::try_from(&wire).expect("an encoded result decodes");
            assert_eq!(
                pb::CombinationResult::from(&again).encode_to_vec(),
                wire.encode_to_vec(),
                "result round trip"
            );
            assert_eq!(again.metrics.collisions.len(), again.metrics.steps + 1);
        }
        Err(v) => described(&v),
    }
    if let Some(metrics) = &m.metrics
        && let Err(v) = Metrics::try_from(metrics)
    {
        described(&v);
    }
}

/// DRF parameters (a lease's, or a request's overrides over defaults) and validator
/// thresholds: decode, encode, decode again to the same values.
pub fn params(data: &[u8]) {
    if let Ok(m) = pb::DrfParams::decode(data) {
        let mut p = DrfParams::default();
        let _ = apply_overrides(&mut p, &m);
        match DrfParams::try_from(&m) {
            Ok(p) => {
                let wire = pb::DrfParams::from(&p);
                let again = DrfParams::try_from(&wire).expect("encoded parameters decode");
                assert_eq!(
                    pb::DrfParams::from(&again).encode_to_vec(),
                    wire.encode_to_vec(),
                    "DRF parameters round trip"
                );
            }
            Err(v) => described(&v),
        }
    }
    if let Ok(m) = pb::MetricsConfig::decode(data) {
        match MetricsConfig::try_from(&m) {
            Ok(c) => {
                let wire = pb::MetricsConfig::from(&c);
                let again = MetricsConfig::try_from(&wire).expect("encoded thresholds decode");
                assert_eq!(again, c, "validator thresholds round trip");
            }
            Err(v) => described(&v),
        }
    }
    if let Ok(s) = pb::SearchSettings::decode(data) {
        let _ = window_config(Some(&s));
    }
}

/// Every wire-to-domain conversion of this crate on the same bytes.
pub fn wire(data: &[u8]) {
    scenario(data);
    combination_result(data);
    params(data);
}

/// A 14-frame window (origin 0, 10 steps) of an ego at 10 m/s along +x with `agents` cars
/// ahead: the scenario of [`seed_messages`].
pub fn seed_scenario(agents: usize) -> pb::Scenario {
    let frames = (0..14u64)
        .map(|i| {
            let x = i as f64;
            pb::LoggedFrame {
                frame_index: i,
                timestamp_ns: i as i64 * 100_000_000,
                ego: Some(pb::Pose2 {
                    x,
                    y: 0.0,
                    yaw: 0.0,
                }),
                ego_speed: 10.0,
                agents: (0..agents)
                    .map(|k| pb::AgentState {
                        track_id: 100 + k as u64,
                        x: x + 10.0 * (k + 1) as f64,
                        y: 3.5 * (k % 2) as f64,
                        yaw: 0.0,
                        speed: 10.0,
                        length: 4.5,
                        width: 1.8,
                        class: pb::AgentClass::Car as i32,
                        p_car: 0.9,
                    })
                    .collect(),
            }
        })
        .collect();
    pb::Scenario {
        scene_index: 0,
        origin: 0,
        steps: 10,
        frames,
    }
}

/// `result` at indices 0 and 1 as one shard's columns, every series kept.
fn seed_columns(result: &pb::CombinationResult) -> pb::ShardColumns {
    let decoded = CombinationResult::try_from(result).expect("the seed result decodes");
    let second = CombinationResult {
        index: 1,
        ..decoded.clone()
    };
    crate::convert::columns::to_columns(
        &[decoded, second],
        crate::convert::columns::SeriesKept::All,
    )
}

/// Valid encodings of every message the fuzzed conversions and validations take, to start
/// fuzzing from (`write_fuzz_seed_corpus` tests) and for the proptest tests to break.
pub fn seed_messages() -> Vec<Vec<u8>> {
    let scenario = seed_scenario(3);
    let result = pb::CombinationResult {
        index: 0,
        terms: Some(pb::CostTerms {
            distance: 99.0,
            accidents: 1,
        }),
        cost: 98.0,
        metrics: Some(pb::Metrics {
            steps: 10,
            collisions: vec![pb::CollisionEvent {
                kind: pb::CollisionKind::Rear as i32,
                frame: 3,
                track_id: 101,
            }],
            displacement_error: vec![0.5; 11],
            distance_to_reference: vec![0.25; 8],
            speed_difference: vec![-0.1; 11],
            failures: vec![pb::Failure {
                validator: pb::Validator::CollisionRear as i32,
                frame: 3,
            }],
            intervention: None,
            driven_distance: 100.0,
            driven_distance_before_intervention: 100.0,
            ego_risk: vec![1.0; 11],
            aggressive_driving: false,
            contacts: vec![pb::Contact {
                track_id: 101,
                frame: 3,
                category: pb::CollisionCategory::StoppedEgo as i32,
                ego_speed: 0.0,
                track_speed: 6.0,
                off_corridor: false,
            }],
        }),
    };
    let params = pb::DrfParams::from(&DrfParams::default());
    let metrics = pb::MetricsConfig::from(&MetricsConfig::default());
    let settings = pb::SearchSettings {
        agents: 2,
        steps: 10,
        metrics: Some(metrics),
        ..Default::default()
    };
    let submit = pb::SubmitBatchRequest {
        scenes: vec![pb::SceneInput {
            source: Some(pb::scene_input::Source::Inline(scenario.clone())),
            combinations: vec![0, 3],
            ..Default::default()
        }],
        settings: Some(settings.clone()),
        policy_version: "replay".into(),
        idempotency_key: "key-1".into(),
        label: "fuzz".into(),
        cycle: None,
    };
    let lease = pb::ShardLease {
        shard_id: "1".into(),
        attempt: 1,
        batch_id: "6f1c8a52-8b1e-4c39-9a57-3f2e1d0c9b8a".into(),
        scene_id: "1".into(),
        scenario: Some(scenario.encode_to_vec().into()),
        agent_track_ids: vec![100, 101],
        aggressive: Some(params.clone()),
        cautious: Some(params.clone()),
        cost_weights: Some(pb::CostWeights {
            distance: Some(1.0),
            accidents: Some(1000.0),
        }),
        metrics: Some(metrics),
        policy_version: "replay".into(),
        policy_sha256: "00".repeat(32),
        combination_start: 0,
        combination_end: 4,
        ..Default::default()
    };
    let poll = pb::PollWorkRequest {
        worker_id: "6f1c8a52-8b1e-4c39-9a57-3f2e1d0c9b8a".into(),
        cached_scenes: vec![pb::SceneRef {
            batch_id: "6f1c8a52-8b1e-4c39-9a57-3f2e1d0c9b8a".into(),
            scene_id: "2".into(),
        }],
        ..Default::default()
    };
    vec![
        scenario.encode_to_vec(),
        result.encode_to_vec(),
        pb::ShardResults {
            results: vec![
                result.clone(),
                pb::CombinationResult {
                    index: 1,
                    ..result.clone()
                },
            ],
            ..Default::default()
        }
        .encode_to_vec(),
        params.encode_to_vec(),
        metrics.encode_to_vec(),
        settings.encode_to_vec(),
        submit.encode_to_vec(),
        lease.encode_to_vec(),
        poll.encode_to_vec(),
        // The two results of the shard above as columns, as workers send them.
        pb::ShardResults {
            columns: Some(seed_columns(&result)),
            ..Default::default()
        }
        .encode_to_vec(),
    ]
}
