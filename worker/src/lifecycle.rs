//! The one lifecycle of both worker roles, search workers and trainers: register, poll (the
//! poll is the heartbeat), register again when the coordinator answers `NotFound` (its
//! database was replaced, or a new coordinator answers at the address), drain on shutdown, and
//! back off with jitter (the shared `service::retry` delays) while the coordinator is away.
//!
//! A role ([`Role`]) supplies only what differs: its poll request, what it does with an
//! answer, how it waits between polls and when its drain is over. [`live`] drives it; the
//! [`Session`] it runs in holds the registration (the id and the secret every call naming the
//! worker carries, read together so a call never mixes two registrations) and the timings the
//! coordinator gave, relative durations read against this process's clock only: a lease is
//! kept alive every heartbeat interval after the last answered poll, never by comparing the
//! coordinator's deadline with the local time, so clock skew between hosts cannot starve it.
//!
//! A report that ends a lease (a result, a failure, a hand-back) is delivered with
//! [`Session::deliver`]: retried with backoff while the coordinator is unreachable, until it is
//! back or the lease would have expired anyway (the last answered poll plus the lease
//! duration). A report dropped after one failed try would leave the work leased to nobody until
//! its deadline and spend an attempt; one retried past the deadline would be answered stale.
//!
//! Shutdown is the session's one cancellation token (SIGTERM): it ends a registration being
//! retried at once, however long the coordinator stays away, and each role's
//! [`Role::before_poll`] starts its drain when it sees it cancelled.

use std::future::Future;
use std::sync::RwLock;
use std::time::Duration;

use backon::Retryable;
use drfsearch_proto::PROTOCOL_VERSION;
use drfsearch_proto::client::Channel;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::work_service_client::WorkServiceClient;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;
use tonic::Code;
use tracing::{info, warn};

use crate::service::ids::WorkerId;
use crate::service::retry::{Delays, POLL, REGISTER, REPORT, unreachable};

/// Why a worker of either role could not (or can no longer) be registered.
#[derive(Debug, thiserror::Error)]
pub enum LifecycleError {
    /// Registration failed for good (wrong protocol version, invalid request, a refused
    /// token).
    #[error("registering with the coordinator: {} ({:?})", .0.message(), .0.code())]
    Register(tonic::Status),
    #[error("the coordinator speaks protocol {coordinator}, this worker {worker}")]
    Protocol { coordinator: u32, worker: u32 },
}

/// The secret of a registration: sent with every call naming the worker, never logged (`Debug`
/// hides it).
#[derive(Clone, Default, PartialEq, Eq)]
pub struct WorkerSecret(String);

impl WorkerSecret {
    /// The secret itself, for a request.
    pub fn expose(&self) -> &str {
        &self.0
    }
}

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

/// Who registers: the role, how much it runs at once, its name in logs and dashboards.
#[derive(Debug, Clone)]
pub struct Identity {
    pub role: pb::WorkerRole,
    pub capacity: u32,
    pub name: String,
}

/// The timings agreed at registration, as durations (never deadlines).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Agreed {
    /// How long a lease lasts after the poll that granted or last extended it.
    pub lease: Duration,
    /// Longest gap between polls while work is leased.
    pub heartbeat: Duration,
}

impl Default for Agreed {
    fn default() -> Self {
        Self {
            lease: Duration::from_secs(30),
            heartbeat: Duration::from_secs(10),
        }
    }
}

/// The registration in use and when the coordinator last answered a poll.
#[derive(Debug, Clone)]
struct Current {
    id: WorkerId,
    secret: WorkerSecret,
    agreed: Agreed,
    /// When the latest poll the coordinator answered was sent: every lease held then was
    /// extended (or granted) at or after this instant.
    heard: Instant,
}

/// A worker's link to its coordinator: the client, the registration and the shutdown token.
#[derive(Debug)]
pub struct Session {
    client: WorkServiceClient<Channel>,
    identity: Identity,
    /// Cap on the heartbeat interval (a worker may poll more often than the coordinator asks).
    max_heartbeat: Duration,
    shutdown: CancellationToken,
    current: RwLock<Current>,
}

/// What became of one poll.
#[derive(Debug)]
pub enum Polled<T> {
    /// The coordinator answered.
    Answer(T),
    /// The coordinator did not know this worker, and it registered again.
    Registered,
    /// The poll failed; poll again after this wait.
    Retry(Duration),
    /// Shutdown came while registering again.
    Stopped,
}

impl Session {
    pub fn new(
        client: WorkServiceClient<Channel>,
        identity: Identity,
        max_heartbeat: Duration,
        shutdown: CancellationToken,
    ) -> Self {
        Self {
            client,
            identity,
            max_heartbeat,
            shutdown,
            current: RwLock::new(Current {
                id: WorkerId::default(),
                secret: WorkerSecret::default(),
                agreed: Agreed::default(),
                heard: Instant::now(),
            }),
        }
    }

    fn current(&self) -> Current {
        self.current
            .read()
            .map(|g| g.clone())
            .unwrap_or_else(|e| e.into_inner().clone())
    }

    fn update(&self, f: impl FnOnce(&mut Current)) {
        match self.current.write() {
            Ok(mut g) => f(&mut g),
            Err(e) => f(&mut e.into_inner()),
        }
    }

    /// A client of the coordinator (cheap: one shared HTTP/2 connection).
    pub fn client(&self) -> WorkServiceClient<Channel> {
        self.client.clone()
    }

    /// The worker's one shutdown token.
    pub fn shutdown(&self) -> &CancellationToken {
        &self.shutdown
    }

    /// The current worker id with its secret, read together.
    pub fn registration(&self) -> (WorkerId, WorkerSecret) {
        let c = self.current();
        (c.id, c.secret)
    }

    /// The timings of the current registration.
    pub fn agreed(&self) -> Agreed {
        self.current().agreed
    }

    /// Replaces the registration (what [`Session::register`] does with the coordinator's
    /// answer).
    pub fn set_registration(&self, id: WorkerId, secret: WorkerSecret) {
        self.update(|c| {
            c.id = id;
            c.secret = secret;
        });
    }

    /// When a lease held now expires at the earliest, if no poll extends it first.
    pub fn lease_expiry(&self) -> Instant {
        let c = self.current();
        c.heard + c.agreed.lease
    }

    /// Registers (retrying while the coordinator is unreachable); `false` when shutdown came
    /// first, however long the retrying has gone on.
    pub async fn register(&self) -> Result<bool, LifecycleError> {
        let attempt = || {
            let mut client = self.client();
            let req = pb::RegisterWorkerRequest {
                protocol_version: PROTOCOL_VERSION,
                role: self.identity.role as i32,
                capacity: self.identity.capacity,
                name: self.identity.name.clone(),
            };
            async move { client.register_worker(req).await }
        };
        let registering = attempt
            .retry(REGISTER.builder())
            .when(|s: &tonic::Status| unreachable(s.code()))
            .notify(|s, _| {
                warn!(code = ?s.code(), cause = %s.message(), "coordinator unreachable; retrying");
            });
        let sent = Instant::now();
        let r = tokio::select! {
            _ = self.shutdown.cancelled() => return Ok(false),
            r = registering => r.map_err(LifecycleError::Register)?.into_inner(),
        };
        if r.protocol_version != PROTOCOL_VERSION {
            return Err(LifecycleError::Protocol {
                coordinator: r.protocol_version,
                worker: PROTOCOL_VERSION,
            });
        }
        let heartbeat =
            Duration::from_millis(r.heartbeat_interval_ms.max(1)).min(self.max_heartbeat);
        let lease = Duration::from_millis(r.lease_duration_ms.max(1));
        info!(worker = %r.worker_id, role = ?self.identity.role,
              lease_ms = lease.as_millis() as u64,
              heartbeat_ms = heartbeat.as_millis() as u64, "registered");
        self.update(|c| {
            *c = Current {
                id: WorkerId::from(r.worker_id),
                secret: r.worker_secret.into(),
                agreed: Agreed { lease, heartbeat },
                heard: sent,
            }
        });
        Ok(true)
    }

    /// One call that extends this worker's leases (a poll, a trainer's keep-alive): on an
    /// answer, the leases count from when it was sent.
    pub async fn heartbeat<T>(
        &self,
        call: impl Future<Output = Result<tonic::Response<T>, tonic::Status>>,
    ) -> Result<T, tonic::Status> {
        let sent = Instant::now();
        let r = call.await?;
        self.update(|c| c.heard = c.heard.max(sent));
        Ok(r.into_inner())
    }

    /// One poll of the role's (`call`, made with [`Session::registration`]): the answer, or
    /// the worker registered again after `NotFound`, or the wait before the next poll after a
    /// failure (`failures`, reset on an answer, capped at the heartbeat interval so leases held
    /// meanwhile are kept the moment the coordinator is back).
    pub(crate) async fn poll<T>(
        &self,
        failures: &mut Delays,
        call: impl Future<Output = Result<tonic::Response<T>, tonic::Status>>,
    ) -> Result<Polled<T>, LifecycleError> {
        match self.heartbeat(call).await {
            Ok(answer) => {
                failures.reset();
                Ok(Polled::Answer(answer))
            }
            Err(s) if s.code() == Code::NotFound => {
                warn!(cause = %s.message(), "the coordinator does not know this worker; registering again");
                Ok(if self.register().await? {
                    failures.reset();
                    Polled::Registered
                } else {
                    Polled::Stopped
                })
            }
            Err(s) => {
                warn!(code = ?s.code(), cause = %s.message(), "poll failed; retrying");
                Ok(Polled::Retry(
                    failures.next_delay().min(self.agreed().heartbeat),
                ))
            }
        }
    }

    /// Delivers a report that ends a lease (`send`, called once per try): retried with
    /// backoff while the coordinator is unreachable, until it answers or the lease would have
    /// expired ([`Session::lease_expiry`]; at least one try). Shutdown does not stop it: a
    /// draining worker's hand-backs are what its drain is for. The last error when it gives up.
    pub async fn deliver<T, F, Fut>(&self, what: &str, send: F) -> Result<T, tonic::Status>
    where
        F: FnMut() -> Fut,
        Fut: Future<Output = Result<tonic::Response<T>, tonic::Status>>,
    {
        let until = self.lease_expiry();
        let delivering = send
            .retry(REPORT.builder())
            .sleep(move |d: Duration| async move {
                // No wait past the lease: the last try is at its expiry at the latest.
                let at = (Instant::now() + d).min(until);
                tokio::time::sleep_until(at).await;
            })
            .when(|s: &tonic::Status| unreachable(s.code()) && Instant::now() < until)
            .notify(|s, _| {
                warn!(code = ?s.code(), cause = %s.message(), what, "coordinator unreachable; retrying until the lease would expire");
            });
        delivering.await.map(|r| r.into_inner())
    }
}

/// What a worker role adds to the lifecycle.
pub trait Role {
    /// The role's poll answer.
    type Answer: Send;
    /// What ends the role's life besides registering failing for good.
    type Error: From<LifecycleError>;

    /// Called after every registration (the first and each one after `NotFound`).
    fn registered(&mut self, _session: &Session) {}

    /// Called before each poll (starts the drain when shutdown is cancelled); `false` ends the
    /// life: the drain is over.
    fn before_poll(&mut self, session: &Session) -> impl Future<Output = bool> + Send;

    /// The role's poll, naming `id` with its `secret`.
    fn poll(
        &mut self,
        client: WorkServiceClient<Channel>,
        id: WorkerId,
        secret: WorkerSecret,
    ) -> impl Future<Output = Result<tonic::Response<Self::Answer>, tonic::Status>> + Send;

    /// Acts on an answer; returns how long to wait before the next poll.
    fn answered(
        &mut self,
        session: &Session,
        answer: Self::Answer,
    ) -> impl Future<Output = Result<Duration, Self::Error>> + Send;

    /// Waits `d` before the next poll, or less when the role has news (a task ended, shutdown).
    fn wait(&mut self, session: &Session, d: Duration) -> impl Future<Output = ()> + Send;
}

/// Runs `role` for the session's whole life: registers (nothing to do when shut down first),
/// then polls until [`Role::before_poll`] says the drain is over.
pub async fn live<R: Role + Send>(session: &Session, role: &mut R) -> Result<(), R::Error> {
    if !session.register().await? {
        return Ok(());
    }
    role.registered(session);
    let mut failures = POLL.delays();
    while role.before_poll(session).await {
        let (id, secret) = session.registration();
        let call = role.poll(session.client(), id, secret);
        let wait = match session.poll(&mut failures, call).await? {
            Polled::Answer(a) => role.answered(session, a).await?,
            Polled::Registered => {
                role.registered(session);
                Duration::ZERO
            }
            Polled::Retry(d) => d,
            // The next `before_poll` sees the shutdown.
            Polled::Stopped => Duration::ZERO,
        };
        role.wait(session, wait).await;
    }
    Ok(())
}
