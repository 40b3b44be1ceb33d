//! The worker's main loop (Ballista's `execution_loop`): register, then poll. A poll is also the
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
//! scene's window travels and is decoded once per worker, not once per shard.
//!
//! Work is keyed by lease, (shard, attempt): a shard revoked and granted again in one poll (the
//! reaper requeued it during a coordinator outage longer than the lease, and this worker is
//! the first to poll after it) is a new lease that runs, while the old one's task winds down
//! without touching the new one's bookkeeping.
//!
//! Shutdown (the token, e.g. SIGTERM) starts a drain: no new leases, heartbeats continue, and
//! in-flight shards get `drain_timeout` to finish and report; whatever is left is handed back
//! (a `HandBack` report, which is no failed attempt) so another worker takes it at once instead
//! of after the lease expires.
//! That one token is the whole life of the worker: it also ends a registration being retried,
//! the first one or one after the coordinator forgot the worker (`NotFound` on a poll), so
//! SIGTERM stops a worker whose coordinator is gone.
//! Dropping the future (a crash, in tests an aborted task) aborts every shard task: the
//! coordinator's reaper re-leases them when their leases expire.

use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::Arc;
use std::time::Duration;

use backon::Retryable;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use drfsearch_proto::{MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use drfsearch_sim::rollout::Progress;
use drfsearch_sim::scenario::Scenario;
use tokio::sync::mpsc;
use tokio::task::JoinSet;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;
use tonic::Code;
use tracing::{Instrument, debug, info, info_span, warn};

use super::config::WorkerConfig;
use super::context::Context;
use super::error::{ShardError, WorkerError};
use super::ids::{ShardId, WorkerId};
use super::retry::{POLL, REGISTER, unreachable};
use super::scenarios::ScenarioCache;
use super::shard::{LeaseId, ShardEnd, run_lease};

/// Timings agreed at registration.
#[derive(Debug, Clone, Copy)]
struct Agreed {
    /// Longest gap between polls while shards run.
    heartbeat: Duration,
}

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
    let ctx = Arc::new(Context::new(config, client));
    let span = info_span!("worker", name = %ctx.config.name);
    async move {
        let Some(agreed) = register(&ctx, &shutdown).await? else {
            return Ok(());
        };
        Loop::new(ctx, agreed, shutdown).run().await;
        Ok(())
    }
    .instrument(span)
    .await
}

/// Registers (retrying while the coordinator is unreachable); `None` when `shutdown` is
/// cancelled first, however long the retrying has gone on.
async fn register(
    ctx: &Context,
    shutdown: &CancellationToken,
) -> Result<Option<Agreed>, WorkerError> {
    let attempt = || {
        let mut client = ctx.client.clone();
        let req = pb::RegisterWorkerRequest {
            protocol_version: PROTOCOL_VERSION,
            role: pb::WorkerRole::Search as i32,
            capacity: ctx.config.capacity,
            name: ctx.config.name.clone(),
        };
        async move { client.register_worker(req).await }
    };
    let registering = attempt
        .retry(REGISTER.builder())
        .when(|s: &tonic::Status| unreachable(s.code()))
        .notify(|s, _| {
            warn!(code = ?s.code(), cause = %s.message(), "coordinator unreachable; retrying");
        });
    let r = tokio::select! {
        _ = shutdown.cancelled() => return Ok(None),
        r = registering => r.map_err(WorkerError::Register)?.into_inner(),
    };
    if r.protocol_version != PROTOCOL_VERSION {
        return Err(WorkerError::Protocol {
            coordinator: r.protocol_version,
            worker: PROTOCOL_VERSION,
        });
    }
    let hb = Duration::from_millis(r.heartbeat_interval_ms.max(1));
    let heartbeat = ctx.config.poll_interval.min(hb);
    info!(worker = %r.worker_id, lease_ms = r.lease_duration_ms,
          heartbeat_ms = heartbeat.as_millis() as u64, "registered");
    ctx.set_registration(WorkerId::from(r.worker_id), r.worker_secret.into());
    Ok(Some(Agreed { heartbeat }))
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
    agreed: Agreed,
    /// The worker's one shutdown token (SIGTERM): it starts the drain, and it ends any
    /// registering again that is under way.
    shutdown: CancellationToken,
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
    /// Cancelled when the drain times out (after `shutdown`, never by itself): shard tasks
    /// stop reporting.
    stop: CancellationToken,
}

impl Loop {
    fn new(ctx: Arc<Context>, agreed: Agreed, shutdown: CancellationToken) -> Self {
        let (computed_tx, computed_rx) = mpsc::unbounded_channel();
        let scenarios = ScenarioCache::new(ctx.config.scenario_cache);
        Self {
            ctx,
            agreed,
            shutdown,
            active: HashMap::new(),
            queued: VecDeque::new(),
            scenarios,
            computing: HashSet::new(),
            computed_tx,
            computed_rx,
            tasks: JoinSet::new(),
            stop: CancellationToken::new(),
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

    async fn run(mut self) {
        let shutdown = self.shutdown.clone();
        let capacity = self.ctx.config.capacity as usize;
        let mut drain_deadline: Option<Instant> = None;
        let mut delays = POLL.delays();
        loop {
            while let Some(j) = self.tasks.try_join_next() {
                self.finished(j);
            }
            if shutdown.is_cancelled() && drain_deadline.is_none() {
                info!(in_flight = self.active.len(), "draining");
                drain_deadline = Some(Instant::now() + self.ctx.config.drain_timeout);
                self.hand_back_queued().await;
            }
            if let Some(deadline) = drain_deadline {
                if self.active.is_empty() {
                    break;
                }
                if Instant::now() >= deadline {
                    self.hand_back().await;
                    break;
                }
            }
            let slots = capacity + self.ctx.config.prefetch as usize;
            let free = if drain_deadline.is_some() {
                0
            } else {
                self.free_slots(slots)
            };
            let mut wait = self.agreed.heartbeat;
            match self.poll(free).await {
                Ok(r) => {
                    delays.reset();
                    // Revocations name the leases this poll listed; leases granted in the same
                    // answer (the same shard again among them) start afresh below.
                    for id in r.revoked_shard_ids.into_iter().map(ShardId::from) {
                        self.revoke(&id);
                    }
                    let got = r.leases.len();
                    for lease in r.leases {
                        self.start(lease);
                    }
                    if got == 0 && free > 0 {
                        let hint = Duration::from_millis(r.poll_after_ms.max(1));
                        wait = wait.min(hint).min(self.ctx.config.max_poll_wait);
                    } else if got > 0 && self.computing.len() + self.queued.len() < slots {
                        wait = Duration::ZERO;
                    }
                }
                Err(s) if s.code() == Code::NotFound => {
                    warn!(cause = %s.message(), "the coordinator does not know this worker; registering again");
                    match register(&self.ctx, &shutdown).await {
                        Ok(Some(a)) => self.agreed = a,
                        // Shut down while registering: the wait below ends at once and the
                        // next turn starts the drain.
                        Ok(None) => {}
                        Err(e) => warn!(cause = %e, "registering again failed"),
                    }
                }
                Err(s) => {
                    warn!(code = ?s.code(), cause = %s.message(), "poll failed; retrying");
                    wait = delays.next_delay().min(self.agreed.heartbeat);
                }
            }
            if let Some(deadline) = drain_deadline {
                wait = wait.min(deadline.saturating_duration_since(Instant::now()));
            }
            tokio::select! {
                _ = tokio::time::sleep(wait) => {}
                Some(j) = self.tasks.join_next(), if !self.tasks.is_empty() => self.finished(j),
                // An unroll ended: start a queued shard, and poll at once to refill the queue.
                Some(lease) = self.computed_rx.recv() => {
                    self.computing.remove(&lease);
                    self.start_queued();
                }
                _ = shutdown.cancelled(), if drain_deadline.is_none() => {}
            }
        }
        self.stop.cancel();
        self.tasks.abort_all();
        while self.tasks.join_next().await.is_some() {}
        info!("worker stopped");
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

    async fn poll(&mut self, free: u32) -> Result<pb::PollWorkResponse, tonic::Status> {
        let mut client = self.ctx.client.clone();
        client
            .poll_work(pb::PollWorkRequest {
                worker_id: self.ctx.worker_id().into(),
                worker_secret: self.ctx.worker_secret().into(),
                free_slots: free,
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
            })
            .await
            .map(|r| r.into_inner())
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

    /// Gives one lease back unfinished (not a failed attempt: the shard is queued again).
    async fn send_hand_back(&self, id: ShardId, attempt: u32) {
        let mut client = self.ctx.client.clone();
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
        if let Err(s) = client.complete_shard(req).await {
            warn!(shard = %id, cause = %s.message(), "handing the shard back failed");
        }
    }
}
