//! Training rounds over real gRPC on loopback with a real SQLite file: a batch's
//! critical picks become one round, a trainer (here a plain gRPC client registered with role
//! TRAINER) leases it, publishes the child idempotently by round and completes it; the
//! coordinator re-validates the child (Table 2: `GetCycleTable`, the `cycle_table` and
//! `policy_lineage` views); stale and foreign completions are ignored, expired rounds are
//! leased again and fail after the last attempt; bad input is refused and writes nothing;
//! `SubmitBatch` unrolls listed combinations and log replays. Shards are completed by a fake
//! search worker whose results depend on the policy version (see [`fake_metrics`]).

use std::collections::{BTreeSet, HashMap};
use std::time::Duration;

use super::coordinator_grpc::support::*;
use drfsearch_coordinator::clock::ManualClock;
use drfsearch_coordinator::config::RoundTrigger;
use drfsearch_coordinator::reaper::reap_once;
use drfsearch_coordinator::{Config, RoundId, WorkerId};
use drfsearch_proto::v1 as pb;
use sha2::{Digest, Sha256};
use tonic::Code;
use tonic_types::StatusExt;

/// The retrained version the trainer publishes, and its weights.
const CHILD: &str = "il-v2";
const CHILD_WEIGHTS: &[u8] = b"fake retrained weights";
/// DRF agents per scene.
const M: u32 = 2;
/// The critical pick of a full 2^2 search under `fake_cost`: 100 - 3 % 5 = 97 at index 3.
const CRITICAL: u64 = 3;
const START_MS: i64 = 1_000_000;
const ROUND_LEASE: Duration = Duration::from_secs(60);

fn cfg() -> Config {
    Config {
        round_lease_duration: ROUND_LEASE,
        ..test_config()
    }
}

fn sha(weights: &[u8]) -> String {
    hex::encode(Sha256::digest(weights))
}

/// A batch of `scenes` inline scenes with M = [`M`], each window moved 1 km further along x
/// so that every scene's window is its own.
fn distinct_scenes(scenes: usize) -> pb::SubmitBatchRequest {
    let mut req = request(scenes, M, "");
    for (i, s) in req.scenes.iter_mut().enumerate() {
        let Some(pb::scene_input::Source::Inline(sc)) = &mut s.source else {
            unreachable!("support::request makes inline scenes");
        };
        let dx = 1000.0 * i as f64;
        for f in &mut sc.frames {
            if let Some(e) = &mut f.ego {
                e.x += dx;
            }
            for a in &mut f.agents {
                a.x += dx;
            }
        }
    }
    req
}

/// A classified collision with `track_id` at frame 3.
fn contact(track_id: u64, category: pb::CollisionCategory) -> pb::Contact {
    pb::Contact {
        track_id,
        frame: 3,
        category: category as i32,
        ego_speed: 5.0,
        track_speed: 5.0,
        off_corridor: false,
    }
}

/// What the fake search worker measures for combination `j` of `lease`. The searched
/// version (`il-v1`) is hit from behind (an intervention, not its fault) in every odd
/// combination and leaves the road (an intervention) in log replay; any other version drives
/// aggressively into the car ahead (an intervention, its fault) in odd combinations and is
/// clean in log replay. A lease without DRF agents is a log replay.
fn fake_metrics(lease: &pb::ShardLease, j: u64) -> pb::Metrics {
    let steps = lease_window(lease).map_or(0, |w| w.steps);
    let fail = |v: pb::Validator| pb::Failure {
        validator: v as i32,
        frame: 3,
    };
    let mut m = pb::Metrics {
        steps,
        displacement_error: vec![0.5; steps as usize + 1],
        driven_distance: 10.0,
        driven_distance_before_intervention: 10.0,
        ..Default::default()
    };
    let parent = lease.policy_version == POLICY;
    let log_replay = lease.agent_track_ids.is_empty();
    match (parent, log_replay) {
        (true, true) => {
            m.failures = vec![fail(pb::Validator::DistanceToReference)];
            m.intervention = Some(fail(pb::Validator::DistanceToReference));
            m.driven_distance_before_intervention = 3.0;
        }
        (true, false) if j % 2 == 1 => {
            m.collisions = vec![pb::CollisionEvent {
                kind: pb::CollisionKind::Rear as i32,
                frame: 3,
                track_id: lease.agent_track_ids[0],
            }];
            m.failures = vec![fail(pb::Validator::CollisionRear)];
            m.intervention = Some(fail(pb::Validator::CollisionRear));
            m.driven_distance_before_intervention = 3.0;
            m.contacts = vec![contact(
                lease.agent_track_ids[0],
                pb::CollisionCategory::ActiveRear,
            )];
        }
        (false, false) if j % 2 == 1 => {
            m.aggressive_driving = true;
            m.collisions = vec![pb::CollisionEvent {
                kind: pb::CollisionKind::Front as i32,
                frame: 3,
                track_id: lease.agent_track_ids[0],
            }];
            m.failures = vec![fail(pb::Validator::CollisionFront)];
            m.intervention = Some(fail(pb::Validator::CollisionFront));
            m.contacts = vec![contact(
                lease.agent_track_ids[0],
                pb::CollisionCategory::ActiveFront,
            )];
        }
        _ => {}
    }
    m
}

async fn report(h: &mut Harness, worker: &Worker, l: &pb::ShardLease) {
    let results = (l.combination_start..l.combination_end)
        .map(|j| pb::CombinationResult {
            index: j,
            terms: Some(pb::CostTerms {
                distance: fake_cost(j),
                accidents: 0,
            }),
            cost: fake_cost(j),
            metrics: Some(fake_metrics(l, j)),
        })
        .collect();
    let r = h
        .work
        .complete_shard(pb::CompleteShardRequest {
            worker_id: worker.id.clone(),
            worker_secret: worker.secret.clone(),
            shard_id: l.shard_id.clone(),
            attempt: l.attempt,
            outcome: Some(pb::complete_shard_request::Outcome::Results(
                pb::ShardResults {
                    results,
                    ..Default::default()
                },
            )),
        })
        .await
        .expect("complete shard")
        .into_inner();
    assert!(!r.duplicate && !r.discarded, "{r:?}");
}

/// The fake search worker: leases shards until none is left and reports every one; returns
/// the leases it got.
async fn drain(h: &mut Harness, worker: &Worker) -> Vec<pb::ShardLease> {
    let mut all = Vec::new();
    loop {
        let leases = poll(&mut h.work, worker, 16).await;
        if leases.is_empty() {
            return all;
        }
        for l in leases {
            report(h, worker, &l).await;
            all.push(l);
        }
    }
}

async fn register(h: &mut Harness, role: pb::WorkerRole, name: &str) -> Worker {
    Worker::of(
        h.work
            .register_worker(pb::RegisterWorkerRequest {
                protocol_version: drfsearch_proto::PROTOCOL_VERSION,
                role: role as i32,
                capacity: 1,
                name: name.into(),
            })
            .await
            .expect("register")
            .into_inner(),
    )
}

async fn trainer(h: &mut Harness, name: &str) -> Worker {
    register(h, pb::WorkerRole::Trainer, name).await
}

/// Submits `scenes` distinct scenes and completes every shard with the fake worker.
async fn searched(
    h: &mut Harness,
    scenes: usize,
) -> (pb::SubmitBatchResponse, Vec<pb::ShardLease>) {
    let b = h
        .search
        .submit_batch(distinct_scenes(scenes))
        .await
        .expect("submit")
        .into_inner();
    let w = register(h, pb::WorkerRole::Search, "search").await;
    let leases = drain(h, &w).await;
    assert_eq!(
        batch(h, &b.batch_id).await.0.status,
        pb::BatchStatus::Succeeded as i32
    );
    (b, leases)
}

async fn try_poll_round(
    h: &mut Harness,
    worker: &Worker,
    max_jobs: u32,
    active: Option<&pb::TrainingRound>,
) -> Result<pb::PollTrainingRoundResponse, tonic::Status> {
    h.work
        .poll_training_round(pb::PollTrainingRoundRequest {
            worker_id: worker.id.clone(),
            worker_secret: worker.secret.clone(),
            max_jobs,
            active: active.map(|r| pb::RoundRef {
                round_id: r.round_id.clone(),
                attempt: r.attempt,
            }),
        })
        .await
        .map(tonic::Response::into_inner)
}

async fn poll_round(
    h: &mut Harness,
    trainer: &Worker,
    active: Option<&pb::TrainingRound>,
) -> pb::PollTrainingRoundResponse {
    try_poll_round(h, trainer, 100, active)
        .await
        .expect("poll round")
}

/// Leases a round; panics when none is available.
async fn lease(h: &mut Harness, trainer: &Worker) -> pb::TrainingRound {
    let r = poll_round(h, trainer, None).await;
    assert!(!r.revoked);
    r.round.expect("a round is available")
}

/// Publishes `version` as `round`'s child, as `trainer` at the round's attempt.
async fn publish(
    h: &mut Harness,
    version: &str,
    weights: &[u8],
    trainer: &Worker,
    round: &pb::TrainingRound,
) -> Result<pb::PublishPolicyResponse, tonic::Status> {
    h.work
        .publish_policy(pb::PublishPolicyRequest {
            version: version.into(),
            manifest_json: format!(r#"{{"kind":"test","parent":"{POLICY}"}}"#),
            weights_sha256: sha(weights),
            weights: weights.to_vec(),
            parent_version: POLICY.into(),
            round_id: round.round_id.clone(),
            worker_id: trainer.id.clone(),
            worker_secret: trainer.secret.clone(),
            attempt: round.attempt,
            control: false,
        })
        .await
        .map(tonic::Response::into_inner)
}

/// One outcome per job: every job accepted but the last, rejected with a reason.
fn outcomes(round: &pb::TrainingRound) -> Vec<pb::JobOutcome> {
    let n = round.jobs.len();
    round
        .jobs
        .iter()
        .enumerate()
        .map(|(i, j)| pb::JobOutcome {
            job_id: j.job_id.clone(),
            accepted: i + 1 < n,
            rejection: if i + 1 < n {
                String::new()
            } else {
                "the demonstration collides with track 100".into()
            },
        })
        .collect()
}

async fn complete_round(
    h: &mut Harness,
    trainer: &Worker,
    round: &pb::TrainingRound,
    attempt: u32,
    child: &str,
) -> pb::CompleteTrainingRoundResponse {
    h.work
        .complete_training_round(pb::CompleteTrainingRoundRequest {
            worker_id: trainer.id.clone(),
            worker_secret: trainer.secret.clone(),
            round_id: round.round_id.clone(),
            attempt,
            outcome: Some(pb::complete_training_round_request::Outcome::Result(
                pb::RoundResult {
                    published_version: child.into(),
                    jobs: outcomes(round),
                    control_version: String::new(),
                },
            )),
        })
        .await
        .expect("complete round")
        .into_inner()
}

async fn fail_round(
    h: &mut Harness,
    trainer: &Worker,
    round: &pb::TrainingRound,
    attempt: u32,
    retryable: bool,
    reason: &str,
) -> pb::CompleteTrainingRoundResponse {
    h.work
        .complete_training_round(pb::CompleteTrainingRoundRequest {
            worker_id: trainer.id.clone(),
            worker_secret: trainer.secret.clone(),
            round_id: round.round_id.clone(),
            attempt,
            outcome: Some(pb::complete_training_round_request::Outcome::Failure(
                pb::ShardFailure {
                    retryable,
                    reason: reason.into(),
                },
            )),
        })
        .await
        .expect("fail round")
        .into_inner()
}

async fn rounds(h: &mut Harness) -> Vec<pb::TrainingRoundInfo> {
    h.search
        .list_training_rounds(pb::ListTrainingRoundsRequest::default())
        .await
        .expect("list rounds")
        .into_inner()
        .rounds
}

async fn the_round(h: &mut Harness) -> pb::TrainingRoundInfo {
    let mut all = rounds(h).await;
    assert_eq!(all.len(), 1, "{all:?}");
    all.remove(0)
}

async fn batch(h: &mut Harness, id: &str) -> (pb::BatchSummary, Vec<pb::SceneSummary>) {
    let got = h
        .search
        .get_batch(pb::GetBatchRequest {
            batch_id: id.into(),
        })
        .await
        .expect("get batch")
        .into_inner();
    (got.batch.expect("summary"), got.scenes)
}

async fn list_batches(h: &mut Harness) -> Vec<String> {
    h.search
        .list_batches(pb::ListBatchesRequest::default())
        .await
        .expect("list batches")
        .into_inner()
        .batches
        .into_iter()
        .map(|b| b.batch_id)
        .collect()
}

async fn policies(h: &mut Harness) -> Vec<pb::PolicyInfo> {
    h.search
        .list_policies(pb::ListPoliciesRequest {
            with_manifests: true,
            ..Default::default()
        })
        .await
        .expect("list policies")
        .into_inner()
        .policies
}

async fn cycle_table(h: &mut Harness, version: &str) -> pb::GetCycleTableResponse {
    h.search
        .get_cycle_table(pb::GetCycleTableRequest {
            policy_version: version.into(),
        })
        .await
        .expect("cycle table")
        .into_inner()
}

/// The fields named by an InvalidArgument's details.
fn fields(err: &tonic::Status) -> Vec<String> {
    err.get_details_bad_request()
        .map(|b| b.field_violations.into_iter().map(|f| f.field).collect())
        .unwrap_or_default()
}

/// (id, status, accepted, rejection, last_error) of an augmentation job.
type JobRow = (String, String, Option<bool>, Option<String>, Option<String>);

/// Every augmentation job, by id.
async fn jobs(h: &Harness) -> Vec<JobRow> {
    sqlx::query_as(
        "SELECT id, status, accepted, rejection, last_error FROM augmentation_jobs ORDER BY id",
    )
    .fetch_all(h.coordinator.store.pool())
    .await
    .expect("jobs")
}

/// The ids of the scenes each validation scene of `batch` re-runs, in position order.
async fn validates(h: &Harness, batch: &str) -> Vec<Option<String>> {
    sqlx::query_scalar("SELECT validates_job FROM scenes WHERE batch_id = ? ORDER BY position")
        .bind(batch)
        .fetch_all(h.coordinator.store.pool())
        .await
        .expect("validation scenes")
}

#[tokio::test]
async fn a_finished_batch_becomes_one_round_with_every_critical_scenario() {
    let dir = tempfile::tempdir().expect("tempdir");
    let clock = ManualClock::new(START_MS);
    let mut h = start(&dir.path().join("r.db"), cfg(), Some(clock.clone())).await;
    let b = h
        .search
        .submit_batch(distinct_scenes(3))
        .await
        .expect("submit")
        .into_inner();
    let w = register(&mut h, pb::WorkerRole::Search, "search").await;
    let t = trainer(&mut h, "trainer").await;
    // 3 scenes x 2^2 combinations in shards of 2: hold back the last shard of the last scene.
    let mut leases = poll(&mut h.work, &w, 16).await;
    assert_eq!(leases.len(), 6);
    let position = |l: &pb::ShardLease| b.scene_ids.iter().position(|s| *s == l.scene_id);
    leases.sort_by_key(|l| (position(l), l.combination_start));
    let last = leases.pop().expect("a lease");
    for l in &leases {
        report(&mut h, &w, l).await;
    }
    assert_eq!(
        h.count("augmentation_jobs").await,
        2,
        "the two complete scenes queued their jobs"
    );
    let early = poll_round(&mut h, &t, None).await;
    assert!(
        early.round.is_none() && !early.revoked,
        "no round before the batch finished: {early:?}"
    );
    assert!(early.poll_after_ms > 0);
    assert_eq!(h.count("training_rounds").await, 0);
    // The last scene completes a second later: its job is the newest.
    clock.advance(Duration::from_secs(1));
    report(&mut h, &w, &last).await;
    let (summary, scenes) = batch(&mut h, &b.batch_id).await;
    assert_eq!(summary.status, pb::BatchStatus::Succeeded as i32);

    let round = lease(&mut h, &t).await;
    assert_eq!(round.attempt, 1);
    assert_eq!(round.parent_version, POLICY);
    assert_eq!(round.parent_sha256, sha(WEIGHTS));
    assert_eq!(round.generation, 1);
    assert_eq!(round.published_version, "");
    assert_eq!(
        round.deadline_unix_ms,
        START_MS + 1000 + ROUND_LEASE.as_millis() as i64
    );
    assert_eq!(round.jobs.len(), 3, "one round with every job");
    assert_eq!(
        round.jobs[2].scene_id, b.scene_ids[2],
        "jobs oldest first: the last scene's job is the newest"
    );
    let got: BTreeSet<&str> = round.jobs.iter().map(|j| j.scene_id.as_str()).collect();
    assert_eq!(got, b.scene_ids.iter().map(String::as_str).collect());
    let shard_of: HashMap<&str, &pb::ShardLease> = leases
        .iter()
        .chain([&last])
        .map(|l| (l.scene_id.as_str(), l))
        .collect();
    for j in &round.jobs {
        let scene = scenes
            .iter()
            .find(|s| s.scene_id == j.scene_id)
            .expect("the job's scene");
        let pick = scene.critical.as_ref().expect("critical pick");
        let searched = shard_of[j.scene_id.as_str()];
        assert_eq!(j.job_id, pick.augmentation_job_id);
        assert_eq!(j.batch_id, b.batch_id);
        assert_eq!(j.dataset, None, "an inline scene has no dataset reference");
        assert_eq!(j.combination_index, CRITICAL);
        assert_eq!(j.combination_index, pick.index);
        assert_eq!(j.cost, fake_cost(CRITICAL));
        assert_eq!(j.agent_track_ids, [100, 101]);
        assert_eq!(j.agent_track_ids, scene.agent_track_ids);
        assert_eq!(
            j.scenario, searched.scenario,
            "the window the search unrolled"
        );
        assert_eq!(j.aggressive, searched.aggressive);
        assert_eq!(j.cautious, searched.cautious);
        assert_eq!(j.metrics, searched.metrics);
        assert!(j.aggressive.is_some() && j.cautious.is_some() && j.metrics.is_some());
    }
    // Every job is in that round: nothing is left for another trainer.
    let t2 = trainer(&mut h, "other trainer").await;
    assert!(poll_round(&mut h, &t2, None).await.round.is_none());
    let info = the_round(&mut h).await;
    assert_eq!(info.round_id, round.round_id);
    assert_eq!(info.status, pb::RoundStatus::Leased as i32);
    assert_eq!(
        (info.parent_version.as_str(), info.child_version.as_str()),
        (POLICY, "")
    );
    assert_eq!((info.jobs, info.attempts, info.generation), (3, 1, 1));
    h.stop().await;
}

#[tokio::test]
async fn max_jobs_caps_a_round_and_the_rest_makes_the_next_one() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), cfg(), None).await;
    searched(&mut h, 3).await;
    let t = trainer(&mut h, "trainer").await;
    let first = try_poll_round(&mut h, &t, 2, None)
        .await
        .expect("poll")
        .round
        .expect("round");
    assert_eq!(first.jobs.len(), 2);
    let second = try_poll_round(&mut h, &t, 2, None)
        .await
        .expect("poll")
        .round
        .expect("round");
    assert_eq!(second.jobs.len(), 1);
    assert_ne!(first.round_id, second.round_id);
    let all: BTreeSet<&str> = first
        .jobs
        .iter()
        .chain(&second.jobs)
        .map(|j| j.job_id.as_str())
        .collect();
    assert_eq!(all.len(), 3, "no job in two rounds");
    assert_eq!(rounds(&mut h).await.len(), 2);
    h.stop().await;
}

#[tokio::test]
async fn publishing_a_rounds_child_is_idempotent_by_round() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), cfg(), None).await;
    searched(&mut h, 2).await;
    let t = trainer(&mut h, "trainer").await;
    let round = lease(&mut h, &t).await;

    let err = publish(
        &mut h,
        CHILD,
        CHILD_WEIGHTS,
        &t,
        &pb::TrainingRound {
            round_id: RoundId::random().0,
            ..round.clone()
        },
    )
    .await
    .expect_err("unknown round");
    assert_eq!(err.code(), Code::NotFound, "{err:?}");
    // A version of another lineage is not this round's parent.
    h.work
        .publish_policy(pb::PublishPolicyRequest {
            version: "other".into(),
            manifest_json: "{}".into(),
            weights_sha256: sha(b"other"),
            weights: b"other".to_vec(),
            parent_version: String::new(),
            ..Default::default()
        })
        .await
        .expect("publish an unrelated version");
    let mut wrong = pb::PublishPolicyRequest {
        version: CHILD.into(),
        manifest_json: "{}".into(),
        weights_sha256: sha(CHILD_WEIGHTS),
        weights: CHILD_WEIGHTS.to_vec(),
        parent_version: "other".into(),
        round_id: round.round_id.clone(),
        worker_id: t.id.clone(),
        worker_secret: t.secret.clone(),
        attempt: round.attempt,
        control: false,
    };
    let err = h
        .work
        .publish_policy(wrong.clone())
        .await
        .expect_err("wrong parent");
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert_eq!(fields(&err), ["parent_version"]);
    wrong.parent_version = POLICY.into();
    wrong.weights_sha256 = "00".repeat(32);
    let err = h
        .work
        .publish_policy(wrong)
        .await
        .expect_err("hash mismatch");
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert_eq!(
        h.count("policies").await,
        2,
        "nothing written for the round"
    );

    // Only the lease holder at its attempt publishes: another worker, or the holder naming
    // another attempt, is ignored and nothing is written.
    let someone_else = trainer(&mut h, "someone-else").await;
    for (who, attempt) in [(&someone_else, round.attempt), (&t, round.attempt + 1)] {
        let stale = publish(
            &mut h,
            CHILD,
            CHILD_WEIGHTS,
            who,
            &pb::TrainingRound {
                attempt,
                ..round.clone()
            },
        )
        .await
        .expect("a stale publish is answered");
        assert!(stale.stale && stale.version.is_empty(), "{stale:?}");
    }
    assert_eq!(h.count("policies").await, 2, "nothing written when stale");
    let first = publish(&mut h, CHILD, CHILD_WEIGHTS, &t, &round)
        .await
        .expect("publish the child");
    assert_eq!(
        (first.version.as_str(), first.already_published),
        (CHILD, false)
    );
    // A trainer that died after publishing retries, even under another name with other
    // weights: it gets the first version back and nothing is written.
    let again = publish(&mut h, "il-v2b", b"other weights", &t, &round)
        .await
        .expect("publish again");
    assert_eq!(
        (again.version.as_str(), again.already_published),
        (CHILD, true)
    );
    let same = publish(&mut h, CHILD, CHILD_WEIGHTS, &t, &round)
        .await
        .expect("publish the same again");
    assert_eq!(
        (same.version.as_str(), same.already_published),
        (CHILD, true)
    );
    let all = policies(&mut h).await;
    let names: BTreeSet<&str> = all.iter().map(|p| p.version.as_str()).collect();
    assert_eq!(names, BTreeSet::from([POLICY, CHILD, "other"]));
    let child = all.iter().find(|p| p.version == CHILD).expect("child");
    assert_eq!(child.parent_version, POLICY);
    assert_eq!(child.round_id, round.round_id);
    assert_eq!(child.weights_sha256, sha(CHILD_WEIGHTS));
    assert_eq!(
        all.iter().filter(|p| p.round_id == round.round_id).count(),
        1
    );
    // Publishing alone does not finish the round: the trainer still completes it.
    let info = the_round(&mut h).await;
    assert_eq!(info.status, pb::RoundStatus::Leased as i32);
    h.stop().await;
}

#[tokio::test]
async fn a_completed_round_is_revalidated_and_fills_table_2() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), cfg(), None).await;
    let (b, searched_leases) = searched(&mut h, 3).await;
    let window: HashMap<&str, &Option<prost::bytes::Bytes>> = searched_leases
        .iter()
        .map(|l| (l.scene_id.as_str(), &l.scenario))
        .collect();
    let t = trainer(&mut h, "trainer").await;
    let round = lease(&mut h, &t).await;
    assert_eq!(round.jobs.len(), 3);
    publish(&mut h, CHILD, CHILD_WEIGHTS, &t, &round)
        .await
        .expect("publish");

    // A completion must name each job once and the version published for the round.
    let mut bad = pb::CompleteTrainingRoundRequest {
        worker_id: t.id.clone(),
        worker_secret: t.secret.clone(),
        round_id: round.round_id.clone(),
        attempt: 1,
        outcome: Some(pb::complete_training_round_request::Outcome::Result(
            pb::RoundResult {
                published_version: CHILD.into(),
                jobs: outcomes(&round)[..2].to_vec(),
                control_version: String::new(),
            },
        )),
    };
    let err = h
        .work
        .complete_training_round(bad.clone())
        .await
        .expect_err("a job missing");
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert_eq!(fields(&err), ["result.jobs"]);
    bad.outcome = Some(pb::complete_training_round_request::Outcome::Result(
        pb::RoundResult {
            published_version: "other".into(),
            jobs: outcomes(&round),
            control_version: String::new(),
        },
    ));
    let err = h
        .work
        .complete_training_round(bad)
        .await
        .expect_err("not the published version");
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert_eq!(fields(&err), ["result.published_version"]);
    assert_eq!(h.count("batches").await, 1, "nothing submitted yet");

    let done = complete_round(&mut h, &t, &round, 1, CHILD).await;
    assert!(!done.stale);
    assert_eq!(done.batch_ids.len(), 3, "{done:?}");
    let again = complete_round(&mut h, &t, &round, 1, CHILD).await;
    assert!(again.stale, "a finished round is nobody's");
    assert!(again.batch_ids.is_empty());
    assert_eq!(h.count("batches").await, 4);

    let info = the_round(&mut h).await;
    assert_eq!(info.round_id, round.round_id);
    assert_eq!(info.status, pb::RoundStatus::Done as i32);
    assert_eq!(info.child_version, CHILD);
    assert_eq!(
        (info.jobs, info.accepted, info.rejected, info.attempts),
        (3, 2, 1, 1)
    );
    assert_eq!(info.last_error, "");
    let validation: BTreeSet<&str> = info
        .validation_batch_ids
        .iter()
        .map(String::as_str)
        .collect();
    assert_eq!(
        validation,
        BTreeSet::from([done.batch_ids[0].as_str(), done.batch_ids[1].as_str()])
    );
    assert_eq!(info.search_batch_id, done.batch_ids[2]);
    let by_parent = h
        .search
        .list_training_rounds(pb::ListTrainingRoundsRequest {
            parent_version: CHILD.into(),
        })
        .await
        .expect("list by parent")
        .into_inner();
    assert!(
        by_parent.rounds.is_empty(),
        "no round retrains the child yet"
    );
    let stored = jobs(&h).await;
    let rejected = &outcomes(&round)[2].job_id;
    for (id, status, accepted, rejection, _) in &stored {
        assert_eq!(status, "done");
        if id == rejected {
            assert_eq!(*accepted, Some(false));
            assert_eq!(
                rejection.as_deref(),
                Some("the demonstration collides with track 100")
            );
        } else {
            assert_eq!((*accepted, rejection.as_deref()), (Some(true), None));
        }
    }

    // The child's validation batch: per job, its critical scenario and its log replay.
    let job_ids: Vec<Option<String>> = round.jobs.iter().map(|j| Some(j.job_id.clone())).collect();
    let (child_val, scenes) = batch(&mut h, &done.batch_ids[0]).await;
    assert_eq!(child_val.policy_version, CHILD);
    assert_eq!(child_val.agents, M);
    assert_eq!(scenes.len(), 6);
    assert_eq!(
        child_val.progress.as_ref().map(|p| p.total_combinations),
        Some(6)
    );
    for (j, pair) in round.jobs.iter().zip(scenes.chunks(2)) {
        let (critical, replay) = (&pair[0], &pair[1]);
        assert_eq!(critical.combinations, [j.combination_index]);
        assert!(!critical.log_replay);
        assert_eq!(critical.agent_track_ids, j.agent_track_ids);
        assert_eq!(critical.total_combinations, 1);
        assert!(replay.log_replay);
        assert!(replay.combinations.is_empty());
        assert!(replay.agent_track_ids.is_empty());
        assert_eq!(replay.total_combinations, 1);
    }
    let doubled: Vec<Option<String>> = job_ids
        .iter()
        .flat_map(|j| [j.clone(), j.clone()])
        .collect();
    assert_eq!(validates(&h, &done.batch_ids[0]).await, doubled);
    // The parent's: the log replays (its critical row is the searched result).
    let (parent_val, scenes) = batch(&mut h, &done.batch_ids[1]).await;
    assert_eq!(parent_val.policy_version, POLICY);
    assert_eq!(scenes.len(), 3);
    for s in &scenes {
        assert!(s.log_replay && s.combinations.is_empty() && s.agent_track_ids.is_empty());
        assert_eq!(s.total_combinations, 1);
    }
    assert_eq!(validates(&h, &done.batch_ids[1]).await, job_ids);
    // The child's fresh search: every combination of the same scenes.
    let (search, scenes) = batch(&mut h, &done.batch_ids[2]).await;
    assert_eq!(search.policy_version, CHILD);
    assert_eq!(scenes.len(), 3);
    for s in &scenes {
        assert!(!s.log_replay && s.combinations.is_empty());
        assert_eq!(s.agent_track_ids, [100, 101]);
        assert_eq!(s.total_combinations, 4);
    }
    let (purpose, augment, round_of): (String, bool, Option<String>) =
        sqlx::query_as("SELECT purpose, augment, round_id FROM batches WHERE id = ?")
            .bind(&done.batch_ids[2])
            .fetch_one(h.coordinator.store.pool())
            .await
            .expect("search batch row");
    assert_eq!(purpose, "search");
    assert!(
        !augment,
        "max_generations = 1: the child's search queues no jobs"
    );
    assert_eq!(round_of.as_deref(), Some(round.round_id.as_str()));

    let early = cycle_table(&mut h, CHILD).await;
    assert!(early.incomplete, "nothing validated yet");
    let err = h
        .search
        .get_cycle_table(pb::GetCycleTableRequest {
            policy_version: POLICY.into(),
        })
        .await
        .expect_err("the searched version was published by no round");
    assert_eq!(err.code(), Code::NotFound, "{err:?}");
    assert!(
        err.message().contains(&format!(
            "`{POLICY}` was published by no training round: it is the parent of {CHILD}"
        )),
        "asking for a parent's table names its children: {err:?}"
    );

    // Re-validate with the fake worker; every window is the searched one, bit for bit.
    let w = register(&mut h, pb::WorkerRole::Search, "validator").await;
    let leases = drain(&mut h, &w).await;
    assert_eq!(
        leases.len(),
        6 + 3 + 6,
        "validation (1 shard a scene) and search shards"
    );
    let scene_job: HashMap<String, String> = sqlx::query_as(
        "SELECT CAST(s.id AS TEXT), CAST(j.scene_id AS TEXT) FROM scenes s
         JOIN augmentation_jobs j ON j.id = s.validates_job",
    )
    .fetch_all(h.coordinator.store.pool())
    .await
    .expect("validation scene -> searched scene")
    .into_iter()
    .collect();
    assert_eq!(scene_job.len(), 9);
    for l in &leases {
        if let Some(searched_scene) = scene_job.get(&l.scene_id) {
            assert_eq!(&l.scenario, window[searched_scene.as_str()]);
        }
        if l.policy_version == CHILD {
            assert_eq!(l.policy_sha256, sha(CHILD_WEIGHTS));
        }
    }
    for id in &done.batch_ids {
        let (s, _) = batch(&mut h, id).await;
        assert_eq!(s.status, pb::BatchStatus::Succeeded as i32);
    }
    assert_eq!(
        h.count("augmentation_jobs").await,
        3,
        "no job from the child's batches"
    );
    assert!(poll_round(&mut h, &t, None).await.round.is_none());

    let table = cycle_table(&mut h, CHILD).await;
    assert!(!table.incomplete);
    let tr = table.round.as_ref().expect("round");
    assert_eq!(
        (tr.round_id.as_str(), tr.status),
        (round.round_id.as_str(), pb::RoundStatus::Done as i32)
    );
    let row = |policy: &str, version: &str, scenario: &str, counts: [u32; 8]| pb::CycleTableRow {
        policy: policy.into(),
        policy_version: version.into(),
        scenario: scenario.into(),
        scenarios: 3,
        collision_front: counts[0],
        collision_rear: counts[1],
        collision_side: counts[2],
        off_road: counts[3],
        aggressive_driving: counts[4],
        interventions: counts[5],
        classified: 3,
        at_fault: counts[6],
        at_fault_collisions: counts[6],
        categories: Some(pb::CategoryCounts {
            active_rear: counts[7],
            active_front: counts[6],
            ..Default::default()
        }),
        windows: "in-sample".into(),
        // Every scenario of a row fails alike, so at fault or off-road is the larger.
        at_fault_or_off_road: counts[3].max(counts[6]),
    };
    // See fake_metrics: the searched version leaves the road in log replay and is hit from
    // behind in the critical (odd) combination (not its fault); the child drives aggressively
    // into the car ahead (its fault).
    let expected = vec![
        row("parent", POLICY, "log-replay", [0, 0, 0, 3, 0, 3, 0, 0]),
        row("child", CHILD, "log-replay", [0, 0, 0, 0, 0, 0, 0, 0]),
        row("parent", POLICY, "critical", [0, 3, 0, 0, 0, 3, 0, 3]),
        row("child", CHILD, "critical", [3, 0, 0, 0, 3, 3, 3, 0]),
    ];
    assert_eq!(table.rows, expected);

    // The dashboards' views say the same.
    type ViewRow = (
        String,
        String,
        String,
        String,
        String,
        String,
        i64,
        i64,
        i64,
        i64,
        i64,
        i64,
        i64,
        i64,
        i64,
        i64,
    );
    let view: Vec<ViewRow> = sqlx::query_as(
        "SELECT round_id, parent_version, child_version, scenario, policy, policy_version,
                scenarios, collision_front, collision_rear, collision_side, off_road,
                aggressive_driving, interventions, at_fault, active_front, active_rear
         FROM cycle_table WHERE child_version = ? ORDER BY scenario DESC, policy DESC",
    )
    .bind(CHILD)
    .fetch_all(h.coordinator.store.pool())
    .await
    .expect("cycle_table view");
    let from_view: Vec<pb::CycleTableRow> = view
        .iter()
        .map(|v| {
            assert_eq!(
                (v.0.as_str(), v.1.as_str(), v.2.as_str()),
                (round.round_id.as_str(), POLICY, CHILD)
            );
            pb::CycleTableRow {
                scenario: v.3.clone(),
                policy: v.4.clone(),
                policy_version: v.5.clone(),
                scenarios: v.6 as u32,
                collision_front: v.7 as u32,
                collision_rear: v.8 as u32,
                collision_side: v.9 as u32,
                off_road: v.10 as u32,
                aggressive_driving: v.11 as u32,
                interventions: v.12 as u32,
                classified: 3,
                at_fault: v.13 as u32,
                at_fault_collisions: v.13 as u32,
                categories: Some(pb::CategoryCounts {
                    active_front: v.14 as u32,
                    active_rear: v.15 as u32,
                    ..Default::default()
                }),
                windows: "in-sample".into(),
                at_fault_or_off_road: (v.10 as u32).max(v.13 as u32),
            }
        })
        .collect();
    assert_eq!(from_view, expected);
    type Lineage = (
        String,
        Option<String>,
        Option<String>,
        Option<i64>,
        i64,
        i64,
        i64,
    );
    let lineage: Vec<Lineage> = sqlx::query_as(
        "SELECT version, parent_version, round_id, generation, jobs_consumed,
                demonstrations_accepted, demonstrations_rejected
         FROM policy_lineage ORDER BY created_ms, version",
    )
    .fetch_all(h.coordinator.store.pool())
    .await
    .expect("policy_lineage view");
    assert_eq!(
        lineage,
        [
            (POLICY.into(), None, None, None, 0, 0, 0),
            (
                CHILD.into(),
                Some(POLICY.into()),
                Some(round.round_id.clone()),
                Some(1),
                3,
                2,
                1
            ),
        ]
    );
    assert_eq!(b.scene_ids.len(), 3);
    h.stop().await;
}

#[tokio::test]
async fn a_stale_trainers_completion_is_ignored_and_one_child_exists() {
    let dir = tempfile::tempdir().expect("tempdir");
    let clock = ManualClock::new(START_MS);
    let mut h = start(&dir.path().join("r.db"), cfg(), Some(clock.clone())).await;
    searched(&mut h, 2).await;
    let a = trainer(&mut h, "a").await;
    let b = trainer(&mut h, "b").await;
    let ra = lease(&mut h, &a).await;
    assert_eq!(ra.attempt, 1);
    // A heartbeat naming the round extends its lease past the first deadline.
    clock.advance(Duration::from_secs(40));
    let hb = poll_round(&mut h, &a, Some(&ra)).await;
    assert!(!hb.revoked && hb.round.is_none(), "{hb:?}");
    clock.advance(Duration::from_secs(40));
    reap_once(&h.coordinator).await.expect("reap");
    assert_eq!(
        the_round(&mut h).await.status,
        pb::RoundStatus::Leased as i32
    );
    // A publishes, then dies before completing.
    publish(&mut h, CHILD, CHILD_WEIGHTS, &a, &ra)
        .await
        .expect("publish");
    clock.advance(ROUND_LEASE + Duration::from_secs(1));
    reap_once(&h.coordinator).await.expect("reap");
    let info = the_round(&mut h).await;
    assert_eq!(info.status, pb::RoundStatus::Pending as i32);
    assert_eq!(info.attempts, 1);
    assert_eq!(info.last_error, "lease expired");

    let rb = lease(&mut h, &b).await;
    assert_eq!(rb.round_id, ra.round_id, "the same round, whole");
    assert_eq!(rb.attempt, 2);
    assert_eq!(rb.published_version, CHILD, "the earlier attempt's child");
    let ids = |r: &pb::TrainingRound| r.jobs.iter().map(|j| j.job_id.clone()).collect::<Vec<_>>();
    assert_eq!(ids(&rb), ids(&ra));
    assert_eq!(
        rb.deadline_unix_ms,
        clock_now(&h) + ROUND_LEASE.as_millis() as i64
    );

    // A is revoked; its completion and its failure report are stale and change nothing.
    let revoked = poll_round(&mut h, &a, Some(&ra)).await;
    assert!(revoked.revoked && revoked.round.is_none(), "{revoked:?}");
    let stale = complete_round(&mut h, &a, &ra, 1, CHILD).await;
    assert!(stale.stale && stale.batch_ids.is_empty(), "{stale:?}");
    let stale = fail_round(&mut h, &a, &ra, 1, false, "late failure").await;
    assert!(stale.stale);
    // Foreign: the holder at another attempt, another trainer at the right one.
    assert!(complete_round(&mut h, &b, &rb, 1, CHILD).await.stale);
    let c = trainer(&mut h, "c").await;
    assert!(complete_round(&mut h, &c, &rb, 2, CHILD).await.stale);
    assert!(
        fail_round(&mut h, &c, &rb, 2, false, "not mine")
            .await
            .stale
    );
    let info = the_round(&mut h).await;
    assert_eq!(info.status, pb::RoundStatus::Leased as i32);
    assert_eq!((info.attempts, info.accepted, info.rejected), (2, 0, 0));
    assert_eq!(info.child_version, "");
    assert_eq!(info.last_error, "lease expired");
    assert_eq!(h.count("batches").await, 1, "no re-validation yet");
    assert!(
        jobs(&h)
            .await
            .iter()
            .all(|j| j.1 == "leased" && j.2.is_none())
    );
    // B's heartbeat is heard.
    assert!(!poll_round(&mut h, &b, Some(&rb)).await.revoked);

    // B publishes again (idempotent) and completes.
    let again = publish(&mut h, "il-v2-b", b"b's weights", &b, &rb)
        .await
        .expect("publish");
    assert_eq!(
        (again.version.as_str(), again.already_published),
        (CHILD, true)
    );
    let done = complete_round(&mut h, &b, &rb, 2, CHILD).await;
    assert!(!done.stale);
    assert_eq!(done.batch_ids.len(), 3);
    let info = the_round(&mut h).await;
    assert_eq!(info.status, pb::RoundStatus::Done as i32);
    assert_eq!((info.child_version.as_str(), info.attempts), (CHILD, 2));
    assert_eq!((info.accepted, info.rejected), (1, 1));
    let children: Vec<String> = policies(&mut h)
        .await
        .into_iter()
        .filter(|p| p.parent_version == POLICY)
        .map(|p| p.version)
        .collect();
    assert_eq!(children, [CHILD], "exactly one child version");
    assert_eq!(h.count("policies").await, 2);
    // A, late again, is still stale.
    assert!(complete_round(&mut h, &a, &ra, 1, CHILD).await.stale);
    h.stop().await;
}

fn clock_now(h: &Harness) -> i64 {
    h.coordinator.now()
}

#[tokio::test]
async fn a_round_whose_lease_keeps_expiring_fails_with_its_last_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    let clock = ManualClock::new(START_MS);
    let cfg = cfg();
    assert_eq!(cfg.max_attempts, 2);
    let mut h = start(&dir.path().join("r.db"), cfg, Some(clock.clone())).await;
    searched(&mut h, 2).await;
    let t = trainer(&mut h, "trainer").await;
    let first = lease(&mut h, &t).await;
    clock.advance(ROUND_LEASE + Duration::from_secs(1));
    reap_once(&h.coordinator).await.expect("reap");
    assert_eq!(
        the_round(&mut h).await.status,
        pb::RoundStatus::Pending as i32
    );
    let second = lease(&mut h, &t).await;
    assert_eq!(
        (second.round_id.as_str(), second.attempt),
        (first.round_id.as_str(), 2)
    );
    clock.advance(ROUND_LEASE + Duration::from_secs(1));
    reap_once(&h.coordinator).await.expect("reap");
    let info = the_round(&mut h).await;
    assert_eq!(info.status, pb::RoundStatus::Failed as i32);
    assert_eq!(info.attempts, 2);
    assert_eq!(info.last_error, "lease expired");
    let stored = jobs(&h).await;
    assert_eq!(stored.len(), 2);
    for (_, status, accepted, _, last_error) in &stored {
        assert_eq!(status, "failed");
        assert_eq!(*accepted, None);
        assert_eq!(last_error.as_deref(), Some("lease expired"));
    }
    assert!(
        poll_round(&mut h, &t, None).await.round.is_none(),
        "a failed round is not leased again"
    );
    assert!(poll_round(&mut h, &t, Some(&second)).await.revoked);
    assert!(complete_round(&mut h, &t, &second, 2, CHILD).await.stale);
    let err = publish(&mut h, CHILD, CHILD_WEIGHTS, &t, &first)
        .await
        .expect_err("a failed round publishes nothing");
    assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
    let err = h
        .search
        .request_training_round(pb::RequestTrainingRoundRequest {
            policy_version: POLICY.into(),
        })
        .await
        .expect_err("no pending job left");
    assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
    assert_eq!(h.count("policies").await, 1);
    h.stop().await;
}

#[tokio::test]
async fn trainer_rpcs_refuse_search_workers_and_bad_arguments() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), cfg(), None).await;
    searched(&mut h, 1).await;
    let w = register(&mut h, pb::WorkerRole::Search, "search").await;
    let err = try_poll_round(&mut h, &w, 10, None)
        .await
        .expect_err("a search worker polls rounds");
    assert_eq!(err.code(), Code::PermissionDenied, "{err:?}");
    assert!(
        err.message().contains("TRAINER") && err.message().contains("search"),
        "the message names the roles: {}",
        err.message()
    );
    let round_ref = pb::TrainingRound {
        round_id: RoundId::random().0,
        attempt: 1,
        ..Default::default()
    };
    let err = h
        .work
        .complete_training_round(pb::CompleteTrainingRoundRequest {
            worker_id: w.id.clone(),
            worker_secret: w.secret.clone(),
            round_id: round_ref.round_id.clone(),
            attempt: 1,
            outcome: Some(pb::complete_training_round_request::Outcome::Failure(
                pb::ShardFailure {
                    retryable: true,
                    reason: "x".into(),
                },
            )),
        })
        .await
        .expect_err("a search worker completes a round");
    assert_eq!(err.code(), Code::PermissionDenied, "{err:?}");

    let t = trainer(&mut h, "trainer").await;
    let err = try_poll_round(&mut h, &t, 0, None)
        .await
        .expect_err("max_jobs = 0");
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert_eq!(fields(&err), ["max_jobs"]);
    let unknown = Worker {
        id: WorkerId::random().0,
        secret: String::new(),
    };
    let err = try_poll_round(&mut h, &unknown, 10, None)
        .await
        .expect_err("unknown worker");
    assert_eq!(err.code(), Code::NotFound, "{err:?}");
    let err = try_poll_round(
        &mut h,
        &t,
        10,
        Some(&pb::TrainingRound {
            round_id: "not a round".into(),
            ..Default::default()
        }),
    )
    .await
    .expect_err("malformed active round");
    assert_eq!(fields(&err), ["active.round_id"]);
    let err = h
        .work
        .complete_training_round(pb::CompleteTrainingRoundRequest {
            worker_id: t.id.clone(),
            worker_secret: t.secret.clone(),
            round_id: round_ref.round_id.clone(),
            attempt: 1,
            outcome: None,
        })
        .await
        .expect_err("no outcome");
    assert_eq!(fields(&err), ["outcome"]);
    for (version, code) in [
        ("il-v9", Code::NotFound),
        ("bad version!", Code::InvalidArgument),
    ] {
        let err = h
            .search
            .request_training_round(pb::RequestTrainingRoundRequest {
                policy_version: version.into(),
            })
            .await
            .expect_err(version);
        assert_eq!(err.code(), code, "{version}: {err:?}");
    }
    assert_eq!(h.count("training_rounds").await, 0, "nothing written");
    assert_eq!(h.count("round_requests").await, 0);
    h.stop().await;
}

#[tokio::test]
async fn bad_combination_lists_are_rejected_and_write_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), cfg(), None).await;
    let with = |scene: usize, combinations: &[u64], log_replay: bool| {
        let mut r = distinct_scenes(2);
        r.scenes[scene].combinations = combinations.to_vec();
        r.scenes[scene].log_replay = log_replay;
        r
    };
    let cases = [
        (
            "an index >= 2^M",
            with(0, &[1, 4], false),
            "scenes[0].combinations[1]",
        ),
        (
            "2^M itself, later scene",
            with(1, &[3, 0, 4], false),
            "scenes[1].combinations[2]",
        ),
        (
            "a duplicate",
            with(0, &[2, 0, 2], false),
            "scenes[0].combinations",
        ),
        (
            "a list with log replay",
            with(0, &[0], true),
            "scenes[0].combinations",
        ),
    ];
    for (what, req, field) in cases {
        let err = h.search.submit_batch(req).await.expect_err(what);
        assert_eq!(err.code(), Code::InvalidArgument, "{what}: {err:?}");
        assert_eq!(fields(&err), [field], "{what}");
    }
    assert!(list_batches(&mut h).await.is_empty());
    for table in ["batches", "scenes", "shards"] {
        assert_eq!(h.count(table).await, 0, "{table} was written");
    }
    h.stop().await;
}

#[tokio::test]
async fn on_demand_rounds_wait_for_a_request() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = Config {
        round_trigger: RoundTrigger::OnDemand,
        ..cfg()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, None).await;
    searched(&mut h, 2).await;
    let t = trainer(&mut h, "trainer").await;
    assert!(
        poll_round(&mut h, &t, None).await.round.is_none(),
        "not asked yet"
    );
    assert_eq!(h.count("training_rounds").await, 0);
    let asked = h
        .search
        .request_training_round(pb::RequestTrainingRoundRequest {
            policy_version: POLICY.into(),
        })
        .await
        .expect("request a round")
        .into_inner();
    assert_eq!(asked.pending_jobs, 2);
    let round = lease(&mut h, &t).await;
    assert_eq!(round.jobs.len(), 2);
    assert_eq!(round.parent_version, POLICY);
    let err = h
        .search
        .request_training_round(pb::RequestTrainingRoundRequest {
            policy_version: POLICY.into(),
        })
        .await
        .expect_err("every job is in the round");
    assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
    assert_eq!(
        h.count("round_requests").await,
        0,
        "the request was consumed"
    );
    h.stop().await;
}

#[tokio::test]
async fn a_pending_jobs_trigger_forms_a_round_before_the_batch_finishes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = Config {
        round_trigger: RoundTrigger::Pending(2),
        ..cfg()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, None).await;
    let b = h
        .search
        .submit_batch(distinct_scenes(3))
        .await
        .expect("submit")
        .into_inner();
    let w = register(&mut h, pb::WorkerRole::Search, "search").await;
    let t = trainer(&mut h, "trainer").await;
    let mut leases = poll(&mut h.work, &w, 16).await;
    let position = |l: &pb::ShardLease| b.scene_ids.iter().position(|s| *s == l.scene_id);
    leases.sort_by_key(|l| (position(l), l.combination_start));
    for l in &leases[..2] {
        report(&mut h, &w, l).await;
    }
    assert_eq!(h.count("augmentation_jobs").await, 1);
    assert!(
        poll_round(&mut h, &t, None).await.round.is_none(),
        "one job is not two"
    );
    for l in &leases[2..4] {
        report(&mut h, &w, l).await;
    }
    let round = lease(&mut h, &t).await;
    assert_eq!(round.jobs.len(), 2, "two pending jobs make a round");
    let (summary, _) = batch(&mut h, &b.batch_id).await;
    assert_ne!(
        summary.status,
        pb::BatchStatus::Succeeded as i32,
        "the batch is still running"
    );
    h.stop().await;
}

#[tokio::test]
async fn a_failure_report_hands_the_round_back_or_fails_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = Config {
        max_attempts: 3,
        ..cfg()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, None).await;
    searched(&mut h, 2).await;
    let t = trainer(&mut h, "trainer").await;
    let first = lease(&mut h, &t).await;
    let r = fail_round(
        &mut h,
        &t,
        &first,
        1,
        true,
        "SIGTERM: handing the round back",
    )
    .await;
    assert!(!r.stale && r.batch_ids.is_empty());
    let info = the_round(&mut h).await;
    assert_eq!(info.status, pb::RoundStatus::Pending as i32);
    assert_eq!(info.last_error, "SIGTERM: handing the round back");
    assert!(jobs(&h).await.iter().all(|j| j.1 != "failed"));
    let second = lease(&mut h, &t).await;
    assert_eq!(
        (second.round_id.as_str(), second.attempt),
        (first.round_id.as_str(), 2)
    );
    assert!(
        fail_round(&mut h, &t, &first, 1, false, "stale")
            .await
            .stale
    );
    let r = fail_round(
        &mut h,
        &t,
        &second,
        2,
        false,
        "the parent's weights do not load",
    )
    .await;
    assert!(!r.stale);
    let info = the_round(&mut h).await;
    assert_eq!(info.status, pb::RoundStatus::Failed as i32);
    assert_eq!(
        info.attempts, 2,
        "not retryable: failed before the last attempt"
    );
    assert_eq!(info.last_error, "the parent's weights do not load");
    for (_, status, _, _, last_error) in jobs(&h).await {
        assert_eq!(status, "failed");
        assert_eq!(
            last_error.as_deref(),
            Some("the parent's weights do not load")
        );
    }
    assert!(poll_round(&mut h, &t, None).await.round.is_none());
    h.stop().await;
}

#[tokio::test]
async fn explicit_combination_lists_and_log_replay_scenes_unroll_only_what_they_name() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), cfg(), None).await;
    let mut req = request(2, 3, "");
    req.scenes[0].combinations = vec![6, 1, 2, 5];
    req.scenes[1].log_replay = true;
    let b = h
        .search
        .submit_batch(req)
        .await
        .expect("submit")
        .into_inner();
    assert_eq!(b.total_combinations, 4 + 1);
    let (summary, scenes) = batch(&mut h, &b.batch_id).await;
    let progress = summary.progress.expect("progress");
    assert_eq!(progress.total_combinations, 5);
    // Runs [1, 3) and [5, 7) in shards of 2, and the log replay's one unroll.
    assert_eq!(progress.total_shards, 3);
    assert_eq!(scenes[0].combinations, [1, 2, 5, 6], "stored ascending");
    assert_eq!(scenes[0].total_combinations, 4);
    assert_eq!(scenes[0].agent_track_ids, [100, 101, 102]);
    assert!(!scenes[0].log_replay);
    assert!(scenes[1].log_replay);
    assert!(scenes[1].combinations.is_empty());
    assert_eq!(scenes[1].total_combinations, 1);
    assert!(scenes[1].agent_track_ids.is_empty(), "no DRF agents");

    let w = register(&mut h, pb::WorkerRole::Search, "search").await;
    let leases = drain(&mut h, &w).await;
    let mut ranges: Vec<(usize, u64, u64, usize)> = leases
        .iter()
        .map(|l| {
            let pos = b
                .scene_ids
                .iter()
                .position(|s| *s == l.scene_id)
                .expect("scene");
            (
                pos,
                l.combination_start,
                l.combination_end,
                l.agent_track_ids.len(),
            )
        })
        .collect();
    ranges.sort_unstable();
    assert_eq!(ranges, [(0, 1, 3, 3), (0, 5, 7, 3), (1, 0, 1, 0)]);
    assert_eq!(h.count("combination_results").await, 5);
    let (summary, scenes) = batch(&mut h, &b.batch_id).await;
    assert_eq!(summary.status, pb::BatchStatus::Succeeded as i32);
    let pick = scenes[0].critical.as_ref().expect("critical pick");
    assert_eq!(
        (pick.index, pick.cost),
        (2, fake_cost(2)),
        "the argmin over the listed combinations only"
    );
    assert!(!pick.augmentation_job_id.is_empty());
    let replay = scenes[1]
        .critical
        .as_ref()
        .expect("the log replay's result");
    assert_eq!(replay.index, 0);
    assert_eq!(
        replay.augmentation_job_id, "",
        "a log replay is no critical scenario: no augmentation job"
    );
    assert_eq!(h.count("augmentation_jobs").await, 1);
    h.stop().await;
}

#[tokio::test]
async fn the_childs_search_feeds_the_next_generation_up_to_max_generations() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = Config {
        max_generations: 2,
        ..cfg()
    };
    let mut h = start(&dir.path().join("r.db"), cfg, None).await;
    searched(&mut h, 1).await;
    let t = trainer(&mut h, "trainer").await;
    let w = register(&mut h, pb::WorkerRole::Search, "search").await;
    let first = lease(&mut h, &t).await;
    assert_eq!(first.generation, 1);
    publish(&mut h, CHILD, CHILD_WEIGHTS, &t, &first)
        .await
        .expect("publish");
    let done = complete_round(&mut h, &t, &first, 1, CHILD).await;
    let augment: bool = sqlx::query_scalar("SELECT augment FROM batches WHERE id = ?")
        .bind(&done.batch_ids[2])
        .fetch_one(h.coordinator.store.pool())
        .await
        .expect("augment");
    assert!(augment, "generation 1 < 2: the child's search queues jobs");
    drain(&mut h, &w).await;

    let second = lease(&mut h, &t).await;
    assert_eq!(second.generation, 2);
    assert_eq!(second.parent_version, CHILD);
    assert_eq!(second.parent_sha256, sha(CHILD_WEIGHTS));
    assert_eq!(second.jobs.len(), 1);
    assert_eq!(second.jobs[0].batch_id, done.batch_ids[2]);
    let grandchild = b"fake weights, generation 2";
    h.work
        .publish_policy(pb::PublishPolicyRequest {
            version: "il-v3".into(),
            manifest_json: "{}".into(),
            weights_sha256: sha(grandchild),
            weights: grandchild.to_vec(),
            parent_version: CHILD.into(),
            round_id: second.round_id.clone(),
            worker_id: t.id.clone(),
            worker_secret: t.secret.clone(),
            attempt: second.attempt,
            control: false,
        })
        .await
        .expect("publish generation 2");
    let done = complete_round(&mut h, &t, &second, 1, "il-v3").await;
    assert_eq!(done.batch_ids.len(), 3);
    let augment: bool = sqlx::query_scalar("SELECT augment FROM batches WHERE id = ?")
        .bind(&done.batch_ids[2])
        .fetch_one(h.coordinator.store.pool())
        .await
        .expect("augment");
    assert!(!augment, "generation 2 is the last");
    drain(&mut h, &w).await;
    assert!(poll_round(&mut h, &t, None).await.round.is_none());
    let table = cycle_table(&mut h, "il-v3").await;
    assert!(!table.incomplete);
    assert_eq!(table.rows.len(), 4);
    let versions: Vec<(&str, &str)> = table
        .rows
        .iter()
        .map(|r| (r.policy.as_str(), r.policy_version.as_str()))
        .collect();
    assert_eq!(
        versions,
        [
            ("parent", CHILD),
            ("child", "il-v3"),
            ("parent", CHILD),
            ("child", "il-v3")
        ]
    );
    let generation: Option<i64> =
        sqlx::query_scalar("SELECT generation FROM policy_lineage WHERE version = 'il-v3'")
            .fetch_one(h.coordinator.store.pool())
            .await
            .expect("lineage");
    assert_eq!(generation, Some(2));
    h.stop().await;
}

/// `scenes` distinct scenes, each its own scene of the (inline) log, with a held-out split.
fn split_scenes(scenes: usize, cycle: pb::CycleSettings) -> pb::SubmitBatchRequest {
    let mut req = distinct_scenes(scenes);
    for (i, s) in req.scenes.iter_mut().enumerate() {
        if let Some(pb::scene_input::Source::Inline(sc)) = &mut s.source {
            sc.scene_index = i as u64;
        }
    }
    req.cycle = Some(cycle);
    req
}

/// Held-out scenes are searched but never trained on: no augmentation job is queued for them,
/// the store refuses one whatever writes it, and a scene never changes sides. The round must
/// train its control; child and control are re-validated on the held-out windows and compared
/// window by window.
#[tokio::test]
async fn a_round_that_trains_on_validation_scenes_is_impossible() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), cfg(), None).await;
    let cycle = pb::CycleSettings {
        validation_fraction: 0.5,
        validation_seed: 3,
        control: true,
        ..Default::default()
    };
    let b = h
        .search
        .submit_batch(split_scenes(4, cycle))
        .await
        .expect("submit")
        .into_inner();
    let w = register(&mut h, pb::WorkerRole::Search, "search").await;
    drain(&mut h, &w).await;
    let held: Vec<i64> =
        sqlx::query_scalar("SELECT id FROM scenes WHERE batch_id = ? AND holdout = 1")
            .bind(&b.batch_id)
            .fetch_all(h.coordinator.store.pool())
            .await
            .expect("held-out scenes");
    assert_eq!(held.len(), 2, "half of 4 scenes");
    let picked: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM critical_picks p JOIN scenes s ON s.id = p.scene_id
         WHERE s.batch_id = ? AND s.holdout = 1",
    )
    .bind(&b.batch_id)
    .fetch_one(h.coordinator.store.pool())
    .await
    .expect("picks");
    assert_eq!(picked, 2, "held-out windows are searched");
    assert_eq!(
        h.count("augmentation_jobs").await,
        2,
        "the training scenes' jobs only"
    );

    // Whatever writes it, a held-out scene never becomes an augmentation job...
    let err = sqlx::query(
        "INSERT INTO augmentation_jobs (id, scene_id, combination, policy_version, status,
             created_ms, updated_ms) VALUES ('forced', ?, 3, ?, 'pending', 0, 0)",
    )
    .bind(held[0])
    .bind(POLICY)
    .execute(h.coordinator.store.pool())
    .await
    .expect_err("a job on a held-out scene");
    assert!(
        err.to_string()
            .contains("a held-out validation scene never becomes an augmentation job"),
        "{err}"
    );
    // ...and no scene changes sides after it is stored.
    let err = sqlx::query("UPDATE scenes SET holdout = 0 WHERE id = ?")
        .bind(held[0])
        .execute(h.coordinator.store.pool())
        .await
        .expect_err("moving a held-out scene to training");
    assert!(err.to_string().contains("never changes"), "{err}");

    let t = trainer(&mut h, "trainer").await;
    let round = lease(&mut h, &t).await;
    assert_eq!(round.jobs.len(), 2);
    for j in &round.jobs {
        assert!(!held.iter().any(|s| s.to_string() == j.scene_id), "{j:?}");
    }
    assert!(round.cycle.as_ref().is_some_and(|c| c.control));
    publish(&mut h, CHILD, CHILD_WEIGHTS, &t, &round)
        .await
        .expect("publish the child");
    let err = h
        .work
        .complete_training_round(child_result(&t, &round, ""))
        .await
        .expect_err("no control");
    assert_eq!(fields(&err), ["result.control_version"], "{err:?}");
    let control = b"fake control weights";
    h.work
        .publish_policy(pb::PublishPolicyRequest {
            version: "il-control".into(),
            manifest_json: format!(r#"{{"kind":"test","parent":"{POLICY}"}}"#),
            weights_sha256: sha(control),
            weights: control.to_vec(),
            parent_version: POLICY.into(),
            round_id: round.round_id.clone(),
            worker_id: t.id.clone(),
            worker_secret: t.secret.clone(),
            attempt: round.attempt,
            control: true,
        })
        .await
        .expect("publish the control");
    let done = h
        .work
        .complete_training_round(child_result(&t, &round, "il-control"))
        .await
        .expect("complete with the control")
        .into_inner();
    assert_eq!(
        done.batch_ids.len(),
        5,
        "validation of child, parent and control; searches of child and control: {done:?}"
    );
    drain(&mut h, &w).await;
    assert_eq!(
        h.count("augmentation_jobs").await,
        2,
        "generation 1 is the last: the child's search queues nothing"
    );

    let table = cycle_table(&mut h, CHILD).await;
    assert!(!table.incomplete);
    let info = table.round.as_ref().expect("round");
    assert_eq!(
        (info.control_version.as_str(), info.held_out_windows),
        ("il-control", 2)
    );
    let kinds: BTreeSet<(&str, &str, &str, u32)> = table
        .rows
        .iter()
        .map(|r| {
            (
                r.windows.as_str(),
                r.scenario.as_str(),
                r.policy.as_str(),
                r.scenarios,
            )
        })
        .collect();
    for scenario in ["log-replay", "critical", "own-critical"] {
        for policy in ["parent", "control", "child"] {
            assert!(
                kinds.contains(&("held-out", scenario, policy, 2)),
                "held-out {scenario} {policy}: {kinds:?}"
            );
        }
    }
    // See fake_metrics: every version but the searched one drives into the car ahead (its
    // fault) in the critical combination, so child and control fail alike and the child fails
    // where the parent was hit from behind.
    let cmp = |b: &str| {
        table
            .comparisons
            .iter()
            .find(|c| c.windows == "held-out" && c.scenario == "critical" && c.b == b)
            .unwrap_or_else(|| panic!("child vs {b}: {:?}", table.comparisons))
    };
    let at_fault = |c: &pb::CycleComparison| {
        let d = c
            .columns
            .iter()
            .find(|d| d.column == "at_fault")
            .expect("at_fault");
        (c.paired, d.a_only, d.b_only)
    };
    assert_eq!(at_fault(cmp("control")), (2, 0, 0));
    assert_eq!(at_fault(cmp("parent")), (2, 2, 0));
    h.stop().await;
}

/// A split that leaves no scene on one side, and generations below 1, are refused naming the
/// field, and nothing is written.
#[tokio::test]
async fn a_split_without_scenes_on_one_side_is_refused_and_writes_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut h = start(&dir.path().join("r.db"), cfg(), None).await;
    let cases = [
        (
            pb::CycleSettings {
                validation_fraction: 1.0,
                ..Default::default()
            },
            "cycle.validation_fraction",
        ),
        (
            pb::CycleSettings {
                validation_fraction: 0.5,
                generations: Some(0),
                ..Default::default()
            },
            "cycle.generations",
        ),
        (
            pb::CycleSettings {
                validation_datasets: vec!["/nowhere/val.zarr".into()],
                ..Default::default()
            },
            "cycle.validation_datasets[0]",
        ),
    ];
    for (cycle, field) in cases {
        let err = h
            .search
            .submit_batch(split_scenes(3, cycle))
            .await
            .expect_err(field);
        assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
        assert_eq!(fields(&err), [field], "{err:?}");
    }
    assert_eq!(h.count("batches").await, 0);
    assert_eq!(h.count("scenes").await, 0);
    h.stop().await;
}

/// The trainer's report that `round` published `CHILD` and the control `control` (none when
/// empty), every job accepted.
fn child_result(
    trainer: &Worker,
    round: &pb::TrainingRound,
    control: &str,
) -> pb::CompleteTrainingRoundRequest {
    pb::CompleteTrainingRoundRequest {
        worker_id: trainer.id.clone(),
        worker_secret: trainer.secret.clone(),
        round_id: round.round_id.clone(),
        attempt: round.attempt,
        outcome: Some(pb::complete_training_round_request::Outcome::Result(
            pb::RoundResult {
                published_version: CHILD.into(),
                jobs: outcomes(round),
                control_version: control.to_string(),
            },
        )),
    }
}
