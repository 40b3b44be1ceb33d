//! The trainer's half of WorkService: leasing training rounds, extending them, and their
//! completion or failure. A completed round's re-validation batches are submitted here, right
//! after the outcome is stored ([`crate::cycle::revalidate`]).

use std::time::Duration;

use drfsearch_proto::v1 as pb;
use tracing::{info, warn};

use super::lease::template;
use super::work::WorkApi;
use crate::error::{Error, Result};
use crate::ids::{JobId, PolicyVersion, RoundId, WorkerId};
use crate::store::rounds::{JobOutcome, Published, Reported, RoundLease, RoundStatus};
use crate::store::workers::Role;

fn round_id(field: &str, s: &str) -> Result<RoundId> {
    RoundId::parse(s).map_err(|e| Error::invalid(field, e.to_string()))
}

impl WorkApi {
    /// Only workers registered as trainers train (and only with their registration's secret).
    async fn trainer(&self, raw: &str, secret: &str) -> Result<WorkerId> {
        let worker = self.c.authenticate_worker(raw, secret).await?;
        let role = self.c.store.worker_role(&worker).await?;
        if role != Role::Trainer {
            return Err(Error::PermissionDenied(format!(
                "this worker registered as a {} worker; only trainers (role TRAINER) poll \
                 training rounds",
                role.as_str()
            )));
        }
        Ok(worker)
    }

    /// PollTrainingRound without the transport.
    pub async fn poll_round(
        &self,
        r: pb::PollTrainingRoundRequest,
    ) -> Result<pb::PollTrainingRoundResponse> {
        let worker = self.trainer(&r.worker_id, &r.worker_secret).await?;
        if r.max_jobs == 0 {
            return Err(Error::invalid("max_jobs", "must be at least 1"));
        }
        let now = self.c.now();
        self.c.store.touch_worker(&worker, now).await?;
        let lease_ms = self.c.config.round_lease_ms();
        let poll_after_ms = (lease_ms as u64 / 3).max(1);
        if let Some(active) = &r.active {
            let id = round_id("active.round_id", &active.round_id)?;
            let held = self
                .c
                .store
                .extend_round(&worker, &id, active.attempt, now, lease_ms)
                .await?;
            if !held {
                warn!(round = %id, attempt = active.attempt, "round revoked from its trainer");
            }
            return Ok(pb::PollTrainingRoundResponse {
                round: None,
                revoked: !held,
                poll_after_ms,
            });
        }
        let Some(lease) = self
            .c
            .store
            .lease_round(
                &worker,
                r.max_jobs,
                self.c.config.round_trigger,
                now,
                lease_ms,
            )
            .await?
        else {
            return Ok(pb::PollTrainingRoundResponse {
                round: None,
                revoked: false,
                poll_after_ms: self.c.config.idle_poll_interval.as_millis() as u64,
            });
        };
        metrics::counter!("drfsearch_rounds_leased_total").increment(1);
        info!(
            round = %lease.id, attempt = lease.attempt, parent = %lease.parent,
            jobs = lease.jobs.len(), "training round leased"
        );
        Ok(pb::PollTrainingRoundResponse {
            round: Some(self.round_to_pb(lease).await?),
            revoked: false,
            poll_after_ms,
        })
    }

    async fn round_to_pb(&self, l: RoundLease) -> Result<pb::TrainingRound> {
        let mut jobs = Vec::with_capacity(l.jobs.len());
        for j in &l.jobs {
            let t = template(&self.c, j.scene).await?;
            jobs.push(pb::TrainingJob {
                job_id: j.id.0.clone(),
                batch_id: j.batch.0.clone(),
                scene_id: j.scene.to_string(),
                dataset: j.dataset_path.as_ref().map(|p| pb::DatasetSceneRef {
                    dataset_path: p.clone(),
                    scene_index: j.scene_index as u32,
                    start_frame: j.start_frame as u32,
                }),
                scenario: Some(t.scenario.clone()),
                agent_track_ids: t.agents.clone(),
                combination_index: j.combination,
                aggressive: Some(t.aggressive.clone()),
                cautious: Some(t.cautious.clone()),
                metrics: Some(t.metrics),
                cost: j.cost,
            });
        }
        Ok(pb::TrainingRound {
            round_id: l.id.0,
            attempt: l.attempt,
            deadline_unix_ms: l.deadline_ms,
            parent_version: l.parent.0,
            parent_sha256: l.parent_sha256,
            generation: l.generation,
            jobs,
            published_version: l.published.map(|p| p.0).unwrap_or_default(),
            cycle: l.cycle,
            held_out: l
                .held_out
                .into_iter()
                .map(|(dataset_path, scene_index)| pb::HeldOutScene {
                    dataset_path,
                    scene_index: scene_index as u32,
                })
                .collect(),
            published_control: l.published_control.map(|p| p.0).unwrap_or_default(),
        })
    }

    /// CompleteTrainingRound without the transport.
    pub async fn complete_round(
        &self,
        r: pb::CompleteTrainingRoundRequest,
    ) -> Result<pb::CompleteTrainingRoundResponse> {
        let worker = self.trainer(&r.worker_id, &r.worker_secret).await?;
        let id = round_id("round_id", &r.round_id)?;
        let now = self.c.now();
        let stale = |what: &'static str| {
            let _span =
                tracing::warn_span!("complete_round", round = %id, attempt = r.attempt, worker = %worker)
                    .entered();
            super::work::stale_report("round", what);
            Ok(pb::CompleteTrainingRoundResponse {
                stale: true,
                batch_ids: Vec::new(),
            })
        };
        match r.outcome {
            None => Err(Error::invalid(
                "outcome",
                "set `result`, `failure` or `hand_back`",
            )),
            Some(pb::complete_training_round_request::Outcome::HandBack(h)) => {
                let reason: String = h.reason.chars().take(2000).collect();
                let reported = self
                    .c
                    .store
                    .hand_back_round(&worker, &id, r.attempt, &reason, now)
                    .await?;
                if reported == Reported::Stale {
                    return stale("hand_back");
                }
                info!(round = %id, reason = %reason, "training round handed back");
                metrics::counter!("drfsearch_rounds_handed_back_total").increment(1);
                Ok(pb::CompleteTrainingRoundResponse {
                    stale: false,
                    batch_ids: Vec::new(),
                })
            }
            Some(pb::complete_training_round_request::Outcome::Failure(f)) => {
                let reason = super::work::printable(&f.reason, 2000);
                let (reported, status) = self
                    .c
                    .store
                    .fail_round(
                        &worker,
                        &id,
                        r.attempt,
                        f.retryable,
                        &reason,
                        self.c.config.max_attempts,
                        now,
                    )
                    .await?;
                if reported == Reported::Stale {
                    return stale("failure");
                }
                if status == RoundStatus::Failed {
                    metrics::counter!("drfsearch_rounds_failed_total").increment(1);
                    warn!(round = %id, reason = %reason, "training round failed");
                } else {
                    info!(round = %id, reason = %reason, "training round handed back");
                }
                Ok(pb::CompleteTrainingRoundResponse {
                    stale: false,
                    batch_ids: Vec::new(),
                })
            }
            Some(pb::complete_training_round_request::Outcome::Result(res)) => {
                let child = PolicyVersion::parse(&res.published_version)
                    .map_err(|e| Error::invalid("result.published_version", e.to_string()))?;
                let control = if res.control_version.is_empty() {
                    None
                } else {
                    Some(
                        PolicyVersion::parse(&res.control_version)
                            .map_err(|e| Error::invalid("result.control_version", e.to_string()))?,
                    )
                };
                let outcomes = res
                    .jobs
                    .iter()
                    .enumerate()
                    .map(|(i, o)| {
                        Ok(JobOutcome {
                            job: JobId::parse(&o.job_id).map_err(|e| {
                                Error::invalid(format!("result.jobs[{i}].job_id"), e.to_string())
                            })?,
                            accepted: o.accepted,
                            rejection: (!o.accepted)
                                .then(|| super::work::printable(&o.rejection, 2000)),
                        })
                    })
                    .collect::<Result<Vec<_>>>()?;
                let published = Published {
                    child: &child,
                    control: control.as_ref(),
                };
                let checked = self
                    .c
                    .store
                    .check_round_result(&worker, &id, r.attempt, published, &outcomes)
                    .await?;
                if checked == Reported::Stale {
                    return stale("results");
                }
                // The batches first (idempotent by round), then the outcome: a round reads
                // `done` only once its re-validation exists.
                let batches =
                    crate::cycle::revalidate(&self.c, &id, &child, control.as_ref()).await?;
                let reported = self
                    .c
                    .store
                    .complete_round(&worker, &id, r.attempt, published, &outcomes, now)
                    .await?;
                if reported == Reported::Stale {
                    return stale("results");
                }
                metrics::counter!("drfsearch_rounds_completed_total").increment(1);
                if let Some(row) = self.c.store.round_of_child(&child).await? {
                    let secs = (now - row.created_ms).max(0) as f64 / 1e3;
                    metrics::histogram!("drfsearch_round_duration_seconds").record(secs);
                    info!(
                        round = %id, child = %child, accepted = row.accepted,
                        rejected = row.rejected, duration = ?Duration::from_secs_f64(secs),
                        "training round completed"
                    );
                }
                self.c.notify();
                Ok(pb::CompleteTrainingRoundResponse {
                    stale: false,
                    batch_ids: batches.into_iter().map(|b| b.0).collect(),
                })
            }
        }
    }
}
