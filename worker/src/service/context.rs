//! What every task of a worker shares: the configuration, the gRPC client (cheap to clone: one
//! HTTP/2 connection), the current registration (its worker id and the secret every call
//! naming it carries; both change if the worker must register again) and the policy cache.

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
    registration: RwLock<(WorkerId, WorkerSecret)>,
}

/// The secret of a registration: sent with every call naming the worker, never logged (`Debug`
/// hides it).
#[derive(Clone, Default, PartialEq, Eq)]
pub struct WorkerSecret(String);

impl std::fmt::Debug for WorkerSecret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("WorkerSecret(<redacted>)")
    }
}

impl From<String> for WorkerSecret {
    fn from(wire: String) -> Self {
        Self(wire)
    }
}

impl From<WorkerSecret> for String {
    fn from(s: WorkerSecret) -> String {
        s.0
    }
}

impl Context {
    pub fn new(config: WorkerConfig, client: WorkServiceClient<Channel>) -> Self {
        let cache = PolicyCache::new(config.policy_cache_dir.clone(), config.threads);
        Self {
            config,
            client,
            cache,
            registration: RwLock::new(Default::default()),
        }
    }

    /// The current worker id with its secret, read together (a call naming one id carries
    /// that id's secret even while the poll loop registers again).
    pub fn registration(&self) -> (WorkerId, WorkerSecret) {
        self.registration
            .read()
            .map(|g| g.clone())
            .unwrap_or_else(|e| e.into_inner().clone())
    }

    pub fn worker_id(&self) -> WorkerId {
        self.registration().0
    }

    /// The secret every call naming [`Context::worker_id`] carries.
    pub fn worker_secret(&self) -> WorkerSecret {
        self.registration().1
    }

    pub fn set_registration(&self, id: WorkerId, secret: WorkerSecret) {
        match self.registration.write() {
            Ok(mut g) => *g = (id, secret),
            Err(e) => *e.into_inner() = (id, secret),
        }
    }
}
