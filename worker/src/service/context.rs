//! What every task of a worker shares: the configuration, the gRPC client (cheap to clone: one
//! HTTP/2 connection), the lifecycle session (the current registration, whose worker id and
//! secret change if the worker must register again, and the shutdown token) and the policy
//! cache.

use drfsearch_proto::client::Channel;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use tokio_util::sync::CancellationToken;

use super::config::WorkerConfig;
use super::ids::WorkerId;
use super::policy_cache::PolicyCache;
use crate::lifecycle::{Identity, Session, WorkerSecret};

#[derive(Debug)]
pub struct Context {
    pub config: WorkerConfig,
    pub client: WorkServiceClient<Channel>,
    pub cache: PolicyCache,
    pub session: Session,
}

impl Context {
    pub fn new(
        config: WorkerConfig,
        client: WorkServiceClient<Channel>,
        shutdown: CancellationToken,
    ) -> Self {
        let cache = PolicyCache::new(config.policy_cache_dir.clone(), config.threads);
        let identity = Identity {
            role: pb::WorkerRole::Search,
            capacity: config.capacity,
            name: config.name.clone(),
        };
        let session = Session::new(client.clone(), identity, config.poll_interval, shutdown);
        Self {
            config,
            client,
            cache,
            session,
        }
    }

    /// The current worker id with its secret, read together (a call naming one id carries
    /// that id's secret even while the poll loop registers again).
    pub fn registration(&self) -> (WorkerId, WorkerSecret) {
        self.session.registration()
    }

    pub fn worker_id(&self) -> WorkerId {
        self.registration().0
    }
}
