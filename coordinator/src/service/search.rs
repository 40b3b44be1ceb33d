//! `drfsearch.v1.SearchService`: submit, watch, read and cancel batches; list policies and
//! training rounds, ask for a round, read a retrained version's Table 2.

use std::sync::Arc;

use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_server::SearchService;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};
use tracing::{info, instrument};

use super::views::{
    batch_summary, cycle_comparison, cycle_row, policy_info, round_info, scene_summary,
};
use crate::error::{Error, Result};
use crate::ids::{BatchId, ClientKey, PolicyVersion, SceneId};
use crate::state::Coordinator;
use crate::store::Store;
use crate::store::batches::ClientQuota;
use crate::submit;

/// The client-facing service.
#[derive(Debug, Clone)]
pub struct SearchApi {
    pub(crate) c: Arc<Coordinator>,
    pub(crate) shutdown: CancellationToken,
}

impl SearchApi {
    pub fn new(c: Arc<Coordinator>, shutdown: CancellationToken) -> Self {
        Self { c, shutdown }
    }

    /// SubmitBatch without the transport, for `client` (its unfinished combinations are
    /// capped by `Config::max_client_pending_combinations`).
    #[instrument(skip_all, fields(scenes = req.scenes.len()))]
    pub async fn submit(
        &self,
        client: ClientKey,
        req: pb::SubmitBatchRequest,
    ) -> Result<pb::SubmitBatchResponse> {
        // A retry with a known key answers without re-reading datasets.
        if let Some(key) = submit::idempotency_key(&req)?
            && let Some(found) = self
                .c
                .store
                .find_idempotent(&key, &submit::request_hash(&req))
                .await?
        {
            return Ok(submitted(found));
        }
        let cfg = self.c.config.clone();
        let roots = self.c.dataset_roots.clone();
        // Dropped with this future when the client goes away: validation stops at its next
        // scene instead of running to the end for nobody.
        let cancel = CancellationToken::new();
        let _stop_validation = cancel.clone().drop_guard();
        let new =
            tokio::task::spawn_blocking(move || submit::prepare_until(&req, &cfg, &roots, &cancel))
                .await
                .map_err(|e| Error::Internal(format!("validation task: {e}")))??;
        let quota = ClientQuota {
            client,
            max_pending_combinations: self.c.config.max_client_pending_combinations,
        };
        let inserted = self
            .c
            .store
            .insert_client_batch(&new, self.c.now(), &quota)
            .await?;
        if !inserted.deduplicated {
            info!(batch = %inserted.batch_id, scenes = inserted.scene_ids.len(),
                  combinations = inserted.total_combinations, "batch accepted");
            metrics::counter!("drfsearch_batches_submitted_total").increment(1);
        }
        self.c.work_arrived();
        Ok(submitted(inserted))
    }
}

fn submitted(b: crate::store::batches::InsertedBatch) -> pb::SubmitBatchResponse {
    pb::SubmitBatchResponse {
        batch_id: b.batch_id.0,
        deduplicated: b.deduplicated,
        scene_ids: b.scene_ids.iter().map(|s| s.to_string()).collect(),
        total_combinations: b.total_combinations,
    }
}

/// Why `version` has no Table 2: no round published it, and if rounds retrained it, which
/// children they published (the first few, in the order the rounds were made).
async fn not_a_child(store: &Store, version: PolicyVersion) -> Result<Error> {
    const NAMED: usize = 5;
    let children: Vec<String> = store
        .list_rounds(Some(&version))
        .await?
        .into_iter()
        .filter_map(|r| r.child.map(|c| c.0))
        .collect();
    Ok(match children.len() {
        0 => Error::NotFound {
            kind: "retrained policy version (no training round published it)",
            id: version.0,
        },
        n => Error::NotAChild {
            version: version.0,
            children: if n > NAMED {
                format!("{} and {} more", children[..NAMED].join(", "), n - NAMED)
            } else {
                children.join(", ")
            },
        },
    })
}

fn batch_id(s: &str) -> Result<BatchId> {
    BatchId::parse(s).map_err(|e| Error::invalid("batch_id", e.to_string()))
}

#[tonic::async_trait]
impl SearchService for SearchApi {
    async fn submit_batch(
        &self,
        request: Request<pb::SubmitBatchRequest>,
    ) -> Result<Response<pb::SubmitBatchResponse>, Status> {
        // The same client as the per-client limits in front of this service see.
        let client = ClientKey::of_authorization(
            request
                .metadata()
                .get("authorization")
                .map_or(&[][..], |v| v.as_bytes()),
        );
        Ok(Response::new(
            self.submit(client, request.into_inner()).await?,
        ))
    }

    type WatchBatchStream = ReceiverStream<Result<pb::BatchEvent, Status>>;

    #[instrument(skip_all, fields(batch = %request.get_ref().batch_id))]
    async fn watch_batch(
        &self,
        request: Request<pb::WatchBatchRequest>,
    ) -> Result<Response<Self::WatchBatchStream>, Status> {
        let id = batch_id(&request.get_ref().batch_id)?;
        self.c.store.batch(&id).await?;
        let (tx, rx) = mpsc::channel(16);
        tokio::spawn(super::watch::run(
            self.c.clone(),
            id,
            tx,
            self.shutdown.child_token(),
        ));
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn get_batch(
        &self,
        request: Request<pb::GetBatchRequest>,
    ) -> Result<Response<pb::GetBatchResponse>, Status> {
        let id = batch_id(&request.get_ref().batch_id)?;
        let b = self.c.store.batch(&id).await?;
        let scenes = self.c.store.scenes(&id).await?;
        let settings = self.c.store.batch_settings(&id).await?;
        Ok(Response::new(pb::GetBatchResponse {
            batch: Some(batch_summary(&b)),
            scenes: scenes.iter().map(scene_summary).collect(),
            settings: Some(settings),
        }))
    }

    async fn list_batches(
        &self,
        request: Request<pb::ListBatchesRequest>,
    ) -> Result<Response<pb::ListBatchesResponse>, Status> {
        let r = request.into_inner();
        let size = match r.page_size {
            0 => 50,
            n => n.min(500),
        };
        let after = if r.page_token.is_empty() {
            None
        } else {
            let (ms, id) = r
                .page_token
                .split_once(':')
                .and_then(|(ms, id)| Some((ms.parse::<i64>().ok()?, id.to_string())))
                .ok_or_else(|| Error::invalid("page_token", "not a token from ListBatches"))?;
            Some((ms, id))
        };
        let rows = self.c.store.list_batches(size, after).await?;
        let next = if rows.len() == size as usize {
            rows.last()
                .map(|b| format!("{}:{}", b.created_ms, b.id))
                .unwrap_or_default()
        } else {
            String::new()
        };
        Ok(Response::new(pb::ListBatchesResponse {
            batches: rows.iter().map(batch_summary).collect(),
            next_page_token: next,
        }))
    }

    #[instrument(skip_all, fields(batch = %request.get_ref().batch_id))]
    async fn cancel_batch(
        &self,
        request: Request<pb::CancelBatchRequest>,
    ) -> Result<Response<pb::CancelBatchResponse>, Status> {
        let id = batch_id(&request.get_ref().batch_id)?;
        self.c.store.cancel_batch(&id, self.c.now()).await?;
        self.c.feeds.ended(&id);
        self.c.notify();
        info!("batch cancelled");
        let b = self.c.store.batch(&id).await?;
        Ok(Response::new(pb::CancelBatchResponse {
            batch: Some(batch_summary(&b)),
        }))
    }

    async fn get_scene_results(
        &self,
        request: Request<pb::GetSceneResultsRequest>,
    ) -> Result<Response<pb::GetSceneResultsResponse>, Status> {
        let r = request.into_inner();
        let id =
            SceneId::parse(&r.scene_id).map_err(|e| Error::invalid("scene_id", e.to_string()))?;
        let limit = match r.limit {
            0 => 256,
            n => n.min(4096),
        };
        let scene = self.c.store.scene(id).await?;
        let results = self
            .c
            .store
            .scene_results(id, r.start_index, limit, r.omit_series)
            .await?;
        let next = if results.len() == limit as usize {
            results.last().map(|x| x.index + 1)
        } else {
            None
        };
        Ok(Response::new(pb::GetSceneResultsResponse {
            scene: Some(scene_summary(&scene)),
            results,
            next_start_index: next,
        }))
    }

    async fn list_policies(
        &self,
        request: Request<pb::ListPoliciesRequest>,
    ) -> Result<Response<pb::ListPoliciesResponse>, Status> {
        let r = request.into_inner();
        let most = if r.with_manifests { 64 } else { 1000 };
        let size = match r.page_size {
            0 => 100,
            n => n,
        }
        .min(most);
        let after = if r.page_token.is_empty() {
            None
        } else {
            let (ms, version) = r
                .page_token
                .split_once(':')
                .and_then(|(ms, v)| Some((ms.parse::<i64>().ok()?, v.to_string())))
                .ok_or_else(|| Error::invalid("page_token", "not a token from ListPolicies"))?;
            Some((ms, version))
        };
        let rows = self
            .c
            .store
            .policies_page(after, size, r.with_manifests)
            .await?;
        let next = if rows.len() == size as usize {
            rows.last()
                .map(|p| format!("{}:{}", p.created_ms, p.version))
                .unwrap_or_default()
        } else {
            String::new()
        };
        Ok(Response::new(pb::ListPoliciesResponse {
            policies: rows.iter().map(policy_info).collect(),
            next_page_token: next,
        }))
    }

    async fn request_training_round(
        &self,
        request: Request<pb::RequestTrainingRoundRequest>,
    ) -> Result<Response<pb::RequestTrainingRoundResponse>, Status> {
        let v = PolicyVersion::parse(&request.get_ref().policy_version)
            .map_err(|e| Error::invalid("policy_version", e.to_string()))?;
        let pending = self.c.store.request_round(&v, self.c.now()).await?;
        info!(policy = %v, pending, "training round requested");
        Ok(Response::new(pb::RequestTrainingRoundResponse {
            pending_jobs: pending,
        }))
    }

    async fn list_training_rounds(
        &self,
        request: Request<pb::ListTrainingRoundsRequest>,
    ) -> Result<Response<pb::ListTrainingRoundsResponse>, Status> {
        let parent = match request.get_ref().parent_version.as_str() {
            "" => None,
            p => Some(
                PolicyVersion::parse(p)
                    .map_err(|e| Error::invalid("parent_version", e.to_string()))?,
            ),
        };
        let rounds = self.c.store.list_rounds(parent.as_ref()).await?;
        Ok(Response::new(pb::ListTrainingRoundsResponse {
            rounds: rounds.iter().map(round_info).collect(),
        }))
    }

    async fn get_cycle_table(
        &self,
        request: Request<pb::GetCycleTableRequest>,
    ) -> Result<Response<pb::GetCycleTableResponse>, Status> {
        let v = PolicyVersion::parse(&request.get_ref().policy_version)
            .map_err(|e| Error::invalid("policy_version", e.to_string()))?;
        let Some(round) = self.c.store.round_of_child(&v).await? else {
            return Err(not_a_child(&self.c.store, v).await?.into());
        };
        let rows = self.c.store.cycle_table(&round.id).await?;
        let comparisons = self.c.store.cycle_comparisons(&round.id).await?;
        let incomplete = self.c.store.round_validation_pending(&round.id).await? > 0
            || round.validation_batches.is_empty();
        Ok(Response::new(pb::GetCycleTableResponse {
            round: Some(round_info(&round)),
            rows: rows.iter().map(cycle_row).collect(),
            incomplete,
            comparisons: comparisons.iter().map(cycle_comparison).collect(),
        }))
    }
}
