//! What every task of a worker shares: the configuration, the gRPC client (cheap to clone: one
//! HTTP/2 connection), the current worker id (it changes if the worker must register again) and
//! the policy cache.

use std::sync::RwLock;

use drfsearch_proto::client::Channel;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;

use super::config::WorkerConfig;
use super::ids::WorkerId;
use super::policy_cache::PolicyCache;

#[derive(Debug)]
pub struct Context {
    pub config: WorkerConfig,
    pub client: WorkServiceClient<Channel>,
    pub cache: PolicyCache,
    worker_id: RwLock<WorkerId>,
}

impl Context {
    pub fn new(config: WorkerConfig, client: WorkServiceClient<Channel>) -> Self {
        let cache = PolicyCache::new(config.policy_cache_dir.clone(), config.threads);
        Self {
            config,
            client,
            cache,
            worker_id: RwLock::new(WorkerId::default()),
        }
    }

    pub fn worker_id(&self) -> WorkerId {
        self.worker_id
            .read()
            .map(|g| g.clone())
            .unwrap_or_else(|e| e.into_inner().clone())
    }

    pub fn set_worker_id(&self, id: WorkerId) {
        match self.worker_id.write() {
            Ok(mut g) => *g = id,
            Err(e) => *e.into_inner() = id,
        }
    }
}
