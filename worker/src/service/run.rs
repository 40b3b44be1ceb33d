//! The search worker's main loop (Ballista's `execution_loop`): register, then poll. A poll is also the
//! heartbeat: it lists the shards still running (so their leases are extended) and asks for as
//! many new ones as there are free slots. While shards run, the loop polls at least every
//! heartbeat interval (a third of the lease), so a busy worker is never taken for dead. It
//! holds `prefetch` leases beyond its `capacity` in a queue: when an unroll ends the next
//! queued shard starts at once (its results are reported meanwhile) and a poll refills the
//! queue, so the CPU never waits for the report and poll round trips between shards. Leases
//! whose results are still being reported count against the slots beyond `capacity` of them:
//! a coordinator that stores results slower than they are computed backs the worker up
//! instead of leaving it holding ever more leases that its death would all cost an attempt. Polls
//! also list the scenes whose scenario window the worker holds ([`ScenarioCache`]), so a
//! scene's window travels and is decoded once per worker, not once per shard. A poll with
//! free slots and nothing queued asks the coordinator to hold it until work arrives
//! (`wait_ms`, [`WorkerConfig::poll_wait`]): an idle worker starts a batch's first lease as soon
//! as the batch is submitted, not an idle interval later.
//!
//! Work is keyed by lease, (shard, attempt): a shard revoked and granted again in one poll (the
//! reaper requeued it during a coordinator outage longer than the lease, and this worker is
//! the first to poll after it) is a new lease that runs, while the old one's task winds down
//! without touching the new one's bookkeeping.
//!
//! Registering, registering again, backoff and the delivery of hand-backs are the
//! [`crate::lifecycle`] both roles share; this module is the search role's part of it.
//! Shutdown (the token, e.g. SIGTERM) starts a drain: no new leases, heartbeats continue, and
//! in-flight shards get `drain_timeout` to finish and report; whatever is left is handed back
//! (a `HandBack` report, which is no failed attempt) so another worker takes it at once instead
//! of after the lease expires.
//! Dropping the future (a crash, in tests an aborted task) aborts every shard task: the
//! coordinator's reaper re-leases them when their leases expire.

use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::Arc;
use std::time::Duration;

use drfsearch_proto::MAX_MESSAGE_BYTES;
use drfsearch_proto::client::Channel;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use drfsearch_sim::rollout::Progress;
use drfsearch_sim::scenario::Scenario;
use tokio::sync::mpsc;
use tokio::task::JoinSet;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;
use tracing::{Instrument, debug, info, info_span, warn};

use super::config::WorkerConfig;
use super::context::Context;
use super::error::{ShardError, WorkerError};
use super::ids::{ShardId, WorkerId};
use super::scenarios::ScenarioCache;
use super::shard::{LeaseId, ShardEnd, run_lease};
use crate::lifecycle::{self, Role, Session, WorkerSecret};

/// Runs a search worker until `shutdown` is cancelled and the drain is over.
pub async fn run(config: WorkerConfig, shutdown: CancellationToken) -> Result<(), WorkerError> {
    config.validate()?;
    std::fs::create_dir_all(&config.policy_cache_dir).map_err(|source| WorkerError::Cache {
        path: config.policy_cache_dir.clone(),
        cause: source,
    })?;
    let endpoint = config
        .security
        .endpoint(&config.coordinator)?
        .connect_timeout(config.rpc_timeout)
        .timeout(config.rpc_timeout)
        .tcp_nodelay(true);
    let channel = config.security.connect_lazy(endpoint);
    let client = WorkServiceClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let ctx = Arc::new(Context::new(config, client, shutdown));
    let span = info_span!("worker", name = %ctx.config.name);
    async move {
        let mut worker = Loop::new(ctx.clone());
        let lived = lifecycle::live(&ctx.session, &mut worker).await;
        worker.stopped().await;
        lived
    }
    .instrument(span)
    .await
}

/// A shard being worked on.
#[derive(Debug)]
struct Active {
    revoke: CancellationToken,
    /// How far its unroll has got, listed in every poll once it started (the coordinator
    /// stops extending a lease whose progress stands still).
    progress: Arc<Progress>,
    /// The lease's attempt: every report names it, and the coordinator hears only the holder
    /// at the granted attempt (a hand-back naming another is ignored as stale).
    attempt: u32,
}

/// A lease waiting for a slot, with its scenario window resolved on arrival.
struct Queued {
    id: ShardId,
    lease: pb::ShardLease,
    scenario: Result<Arc<Scenario>, ShardError>,
}

struct Loop {
    ctx: Arc<Context>,
    /// Every lease held: unrolling, reporting, or queued (all listed in heartbeats).
    active: HashMap<ShardId, Active>,
    /// Leases waiting for a free slot (the prefetch), oldest first.
    queued: VecDeque<Queued>,
    /// Scenario windows of recent scenes, listed in every poll.
    scenarios: ScenarioCache,
    /// Leases whose unroll is still running (at most `capacity`).
    computing: HashSet<LeaseId>,
    computed_tx: mpsc::UnboundedSender<LeaseId>,
    computed_rx: mpsc::UnboundedReceiver<LeaseId>,
    tasks: JoinSet<(LeaseId, ShardEnd)>,
    /// Cancelled when the drain times out (after shutdown, never by itself): shard tasks
    /// stop reporting.
    stop: CancellationToken,
    /// Set when the drain starts (the shutdown token cancelled): it ends by then.
    drain_deadline: Option<Instant>,
    /// Leases the next poll asks for.
    free: u32,
}

impl Loop {
    fn new(ctx: Arc<Context>) -> Self {
        let (computed_tx, computed_rx) = mpsc::unbounded_channel();
        let scenarios = ScenarioCache::new(ctx.config.scenario_cache);
        Self {
            ctx,
            active: HashMap::new(),
            queued: VecDeque::new(),
            scenarios,
            computing: HashSet::new(),
            computed_tx,
            computed_rx,
            tasks: JoinSet::new(),
            stop: CancellationToken::new(),
            drain_deadline: None,
            free: 0,
        }
    }

    fn finished(&mut self, joined: Result<(LeaseId, ShardEnd), tokio::task::JoinError>) {
        match joined {
            Ok(((id, attempt), end)) => {
                debug!(shard = %id, attempt, end = ?end, "shard task ended");
                // Only this lease's entry: the shard may hold a newer lease by now.
                if self.active.get(&id).is_some_and(|a| a.attempt == attempt) {
                    self.active.remove(&id);
                }
                self.computing.remove(&(id, attempt));
            }
            Err(e) => warn!(cause = %e, "a shard task failed"),
        }
        metrics::gauge!("drfsearch_worker_active_shards").set(self.active.len() as f64);
    }

    /// After the last poll: every shard task stops, then the worker.
    async fn stopped(&mut self) {
        self.stop.cancel();
        self.tasks.abort_all();
        while self.tasks.join_next().await.is_some() {}
        info!("worker stopped");
    }

    /// Leases held unrolling or queued at most.
    fn slots(&self) -> usize {
        (self.ctx.config.capacity + self.ctx.config.prefetch) as usize
    }

    /// How many leases to ask for: the `slots` (unrolling and queued) not taken, and never
    /// more than `capacity` leases held beyond them whose results are still being reported.
    /// A coordinator slower to store results than its workers are to compute them (a busy
    /// database, a restart) so backs the workers up, instead of each worker holding ever more
    /// finished but unreported leases: a worker that dies holding them costs every one of them
    /// a failed attempt, dozens where its capacity is two.
    fn free_slots(&self, slots: usize) -> u32 {
        let capacity = self.ctx.config.capacity as usize;
        let not_started = slots.saturating_sub(self.computing.len() + self.queued.len());
        let unreported = (slots + capacity).saturating_sub(self.active.len());
        not_started.min(unreported) as u32
    }

    /// Of the free slots, those that would queue a lease behind running ones (the prefetch,
    /// beyond the idle part of `capacity`): the coordinator fills them only while its queue is
    /// longer than its workers are many, so a batch's last shards go to workers as they come
    /// free.
    fn prefetch_slots(&self) -> u32 {
        let capacity = self.ctx.config.capacity as usize;
        let idle = capacity.saturating_sub(self.computing.len() + self.queued.len());
        self.free
            .saturating_sub(u32::try_from(idle).unwrap_or(u32::MAX))
    }

    /// How long the next poll may wait on the coordinator for work: only with an idle slot
    /// and nothing queued (a queued lease must start, and a worker with only prefetch slots
    /// free must poll again, as soon as an unroll ends, and the loop hears of that only
    /// between polls), never past the heartbeat interval (the poll that waits is the one that
    /// extends the leases held) nor half the RPC timeout (a waiting poll is still one RPC),
    /// and not while draining (no slots are free).
    fn poll_wait_ms(&self) -> u32 {
        if self.free == 0 || !self.queued.is_empty() || self.prefetch_slots() == self.free {
            return 0;
        }
        let config = &self.ctx.config;
        let wait = config
            .poll_wait
            .min(self.ctx.session.agreed().heartbeat)
            .min(config.rpc_timeout / 2);
        u32::try_from(wait.as_millis()).unwrap_or(u32::MAX)
    }

    /// Drops the lease held on `id`: its task stops without reporting, a queued one is
    /// forgotten.
    fn revoke(&mut self, id: &ShardId) {
        if let Some(a) = self.active.remove(id) {
            info!(shard = %id, attempt = a.attempt, "lease revoked");
            a.revoke.cancel();
        }
        self.queued.retain(|q| q.id != *id);
        metrics::gauge!("drfsearch_worker_active_shards").set(self.active.len() as f64);
    }

    /// Takes a new lease: runs it if a slot is free, else queues it. A lease of a shard held
    /// at an older attempt supersedes it (the coordinator granted the shard again).
    fn start(&mut self, mut lease: pb::ShardLease) {
        let id = ShardId::from(lease.shard_id.clone());
        match self.active.get(&id) {
            Some(a) if a.attempt == lease.attempt => return,
            Some(_) => self.revoke(&id),
            None => {}
        }
        let scenario = self.scenarios.resolve(&mut lease);
        self.active.insert(
            id.clone(),
            Active {
                revoke: CancellationToken::new(),
                progress: Arc::new(Progress::new()),
                attempt: lease.attempt,
            },
        );
        metrics::gauge!("drfsearch_worker_active_shards").set(self.active.len() as f64);
        self.queued.push_back(Queued {
            id,
            lease,
            scenario,
        });
        self.start_queued();
    }

    /// Starts queued leases while fewer than `capacity` shards unroll.
    fn start_queued(&mut self) {
        while self.computing.len() < self.ctx.config.capacity as usize {
            let Some(Queued {
                id,
                lease,
                scenario,
            }) = self.queued.pop_front()
            else {
                return;
            };
            let Some((revoke, progress)) = self
                .active
                .get(&id)
                .map(|a| (a.revoke.clone(), a.progress.clone()))
            else {
                continue;
            };
            self.computing.insert((id, lease.attempt));
            self.tasks.spawn(run_lease(
                self.ctx.clone(),
                lease,
                scenario,
                revoke,
                progress,
                self.stop.clone(),
                self.computed_tx.clone(),
            ));
        }
    }

    /// Drain started: queued leases are handed back at once, not run.
    async fn hand_back_queued(&mut self) {
        for Queued { id, lease, .. } in std::mem::take(&mut self.queued) {
            self.active.remove(&id);
            self.send_hand_back(id, lease.attempt).await;
        }
    }

    /// Drain timed out: every unfinished lease is handed back.
    async fn hand_back(&mut self) {
        warn!(
            shards = self.active.len(),
            "drain timed out; handing shards back"
        );
        self.stop.cancel();
        self.tasks.abort_all();
        for (id, active) in std::mem::take(&mut self.active) {
            self.send_hand_back(id, active.attempt).await;
        }
    }

    /// Gives one lease back unfinished (not a failed attempt: the shard is queued again),
    /// retried while the coordinator is away until the lease would have expired.
    async fn send_hand_back(&self, id: ShardId, attempt: u32) {
        let (worker_id, worker_secret) = self.ctx.registration();
        let req = pb::CompleteShardRequest {
            worker_id: worker_id.into(),
            worker_secret: worker_secret.into(),
            shard_id: id.clone().into(),
            attempt,
            outcome: Some(pb::complete_shard_request::Outcome::HandBack(
                pb::HandBack {
                    reason: ShardError::Shutdown.to_string(),
                },
            )),
        };
        let session = &self.ctx.session;
        let send = || {
            let (mut client, req) = (session.client(), req.clone());
            async move { client.complete_shard(req).await }
        };
        if let Err(s) = session.deliver("hand-back", send).await {
            warn!(shard = %id, cause = %s.message(), "handing the shard back failed");
        }
    }
}

impl Role for Loop {
    type Answer = pb::PollWorkResponse;
    type Error = WorkerError;

    async fn before_poll(&mut self, session: &Session) -> bool {
        while let Some(j) = self.tasks.try_join_next() {
            self.finished(j);
        }
        if session.shutdown().is_cancelled() && self.drain_deadline.is_none() {
            info!(in_flight = self.active.len(), "draining");
            self.drain_deadline = Some(Instant::now() + self.ctx.config.drain_timeout);
            self.hand_back_queued().await;
        }
        if let Some(deadline) = self.drain_deadline {
            if self.active.is_empty() {
                return false;
            }
            if Instant::now() >= deadline {
                self.hand_back().await;
                return false;
            }
        }
        let slots = self.slots();
        self.free = if self.drain_deadline.is_some() {
            0
        } else {
            self.free_slots(slots)
        };
        true
    }

    fn poll(
        &mut self,
        mut client: WorkServiceClient<Channel>,
        id: WorkerId,
        secret: WorkerSecret,
    ) -> impl Future<Output = Result<tonic::Response<pb::PollWorkResponse>, tonic::Status>> + Send
    {
        let req = pb::PollWorkRequest {
            worker_id: id.into(),
            worker_secret: secret.into(),
            free_slots: self.free,
            prefetch_slots: self.prefetch_slots(),
            wait_ms: self.poll_wait_ms(),
            active_shard_ids: self.active.keys().map(String::from).collect(),
            cached_scenes: self.scenarios.advertise(),
            windows_once: self.scenarios.keeps_windows(),
            progress: self
                .computing
                .iter()
                .filter_map(|(id, attempt)| {
                    let a = self.active.get(id).filter(|a| a.attempt == *attempt)?;
                    Some(pb::ShardProgress {
                        shard_id: id.into(),
                        combination_steps: a.progress.instance_steps(),
                    })
                })
                .collect(),
        };
        async move { client.poll_work(req).await }
    }

    async fn answered(
        &mut self,
        session: &Session,
        r: pb::PollWorkResponse,
    ) -> Result<Duration, WorkerError> {
        let mut wait = session.agreed().heartbeat;
        // Revocations name the leases this poll listed; leases granted in the same answer
        // (the same shard again among them) start afresh below.
        for id in r.revoked_shard_ids.into_iter().map(ShardId::from) {
            self.revoke(&id);
        }
        let got = r.leases.len();
        for lease in r.leases {
            self.start(lease);
        }
        if got == 0 && self.free > 0 {
            let hint = Duration::from_millis(r.poll_after_ms.max(1));
            wait = wait.min(hint).min(self.ctx.config.max_poll_wait);
        } else if got > 0 && self.computing.len() + self.queued.len() < self.slots() {
            wait = Duration::ZERO;
        }
        Ok(wait)
    }

    async fn wait(&mut self, session: &Session, mut wait: Duration) {
        if let Some(deadline) = self.drain_deadline {
            wait = wait.min(deadline.saturating_duration_since(Instant::now()));
        }
        let draining = self.drain_deadline.is_some();
        tokio::select! {
            _ = tokio::time::sleep(wait) => {}
            Some(j) = self.tasks.join_next(), if !self.tasks.is_empty() => self.finished(j),
            // An unroll ended: start a queued shard, and poll at once to refill the queue.
            Some(lease) = self.computed_rx.recv() => {
                self.computing.remove(&lease);
                self.start_queued();
            }
            _ = session.shutdown().cancelled(), if !draining => {}
        }
    }
}
