//! Polls granted together: every poll waiting for the writer when it comes free is answered
//! by one writer turn.
//!
//! Why: hundreds of workers polling at once (a fleet starting, or coming back after a
//! coordinator restart) would otherwise queue at the writer one by one, each poll a heartbeat,
//! an extension and a grant of its own, each committed on its own: the last of them waits for
//! all the others. Here a poll joins a queue; the first poll of an empty queue starts a
//! *batch task*, which waits for the writer turn while more polls join, takes the whole
//! queue, and writes all of them in one transaction of at most three statements (every
//! heartbeat due, every listed lease's extension, every grant), whatever the queue's length.
//! A poll on an idle coordinator is alone in its batch and runs as before: three statements
//! in autocommit. Polls that queue while a batch of shard reports is being written ride in
//! that batch's transaction instead ([`RidingPolls`]): granted after the reports, answered when
//! it commits, without a turn and a commit of their own (the queue's task then finds nothing).
//!
//! Grants keep the single poll's order and invariants: pending shards, oldest first, go to the
//! polls in the order they joined, each poll getting at most its `n`; the grant is one
//! `UPDATE`, so no shard is granted twice, and a shard is extended only for the worker that
//! holds it. A poll whose worker is unknown gets [`Error::NotFound`] and takes no part in the
//! rest. Should the batch's transaction fail (a database error, a row that does not decode),
//! it rolls back and every poll of the batch runs again on its own, so one poll's failure is
//! that poll's answer alone.

use std::collections::{HashMap, HashSet};

use sqlx::SqliteConnection;
use tokio::sync::oneshot;

use super::Store;
use super::combine::Combiner;
use super::gate::Priority;
use super::leases::{ActiveShard, Lease, LeaseClock, extend, leasable, lease, lease_from_row};
use crate::error::{Error, Result};
use crate::ids::{ShardId, WorkerId};

/// What a poll gets: the shards it lost and its new leases.
pub(crate) type PollOutcome = (Vec<ShardId>, Vec<Lease>);

/// One worker's poll, waiting for its batch.
#[derive(Debug)]
pub(crate) struct Poll {
    worker: WorkerId,
    active: Vec<ActiveShard>,
    n: u32,
    /// Of `n`, the slots that would queue a lease behind running ones ([`leasable`]).
    prefetch: u32,
    clock: LeaseClock,
    reply: oneshot::Sender<Result<PollOutcome>>,
}

/// The polls waiting for the writer.
pub(crate) type PollQueue = Combiner<Poll>;

impl Store {
    /// Queues a poll for the next batch (see the module doc) and waits for its answer.
    pub(crate) async fn poll_batched(
        &self,
        worker: &WorkerId,
        active: &[ActiveShard],
        n: u32,
        prefetch: u32,
        clock: LeaseClock,
    ) -> Result<PollOutcome> {
        let (reply, answer) = oneshot::channel();
        let start = self.polls.push(Poll {
            worker: worker.clone(),
            active: active.to_vec(),
            n,
            prefetch: prefetch.min(n),
            clock,
            reply,
        });
        if start {
            let store = self.clone();
            tokio::spawn(async move { store.run_poll_batches().await });
        }
        answer
            .await
            .map_err(|_| Error::Internal("the batch of polls ended without an answer".into()))?
    }

    /// The batch task: one writer turn per batch until the queue is empty.
    async fn run_poll_batches(self) {
        loop {
            let turn = self.gate.enter(Priority::Small).await;
            let Some(polls) = self.polls.take(usize::MAX) else {
                return;
            };
            // A poll whose caller went away (a cancelled request) is granted nothing.
            let polls: Vec<Poll> = polls.into_iter().filter(|p| !p.reply.is_closed()).collect();
            metrics::histogram!("drfsearch_poll_batch_size").record(polls.len() as f64);
            match self.writer.acquire().await {
                Ok(mut c) if polls.len() > 1 => match grant_together(&self, &mut c, &polls).await {
                    Ok(outcomes) => {
                        for (p, out) in polls.into_iter().zip(outcomes) {
                            let _ = p.reply.send(out);
                        }
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, polls = polls.len(),
                                       "a batch of polls failed: each runs on its own");
                        answer_alone(&self, polls).await;
                    }
                },
                Ok(c) => {
                    drop(c);
                    answer_alone(&self, polls).await;
                }
                Err(_) => answer_alone(&self, polls).await,
            }
            drop(turn);
        }
    }

    /// One poll on `c` in autocommit (under the caller's writer turn).
    async fn poll_one(
        &self,
        c: &mut SqliteConnection,
        worker: &WorkerId,
        active: &[ActiveShard],
        n: u32,
        prefetch: u32,
        clock: LeaseClock,
    ) -> Result<PollOutcome> {
        self.heartbeat(c, worker, clock.now).await?;
        let revoked = extend(c, worker, active, clock).await?;
        let leases = lease(c, worker, n - prefetch, prefetch, clock.now, clock.lease_ms).await?;
        Ok((revoked, leases))
    }
}

/// Runs each poll on its own, in autocommit, and answers it (under the batch's writer turn).
async fn answer_alone(store: &Store, polls: Vec<Poll>) {
    for p in polls {
        let out = match store.writer.acquire().await {
            Ok(mut c) => {
                store
                    .poll_one(&mut c, &p.worker, &p.active, p.n, p.prefetch, p.clock)
                    .await
            }
            Err(e) => Err(Error::db("acquiring a connection")(e)),
        };
        let _ = p.reply.send(out);
    }
}

/// The grant of a batch of polls: the slots (`?1`, a JSON array of [owner, deadline, now],
/// the idle ones first) filled in order by the oldest pending shards, as many as
/// [`leasable`] allows for the idle (`?2`) and prefetch (`?3`) slots, live workers counted
/// since `?4`.
static GRANT: std::sync::LazyLock<String> = std::sync::LazyLock::new(|| {
    format!(
        "UPDATE shards SET status = 'leased', lease_owner = g.owner,
             lease_deadline_ms = g.deadline, attempts = attempts + 1, updated_ms = g.now,
             progress_steps = 0, progress_ms = g.now
         FROM (SELECT p.id, o.value ->> 0 AS owner, o.value ->> 1 AS deadline,
                      o.value ->> 2 AS now
               FROM (SELECT id, row_number() OVER (ORDER BY id) - 1 AS slot
                     FROM (SELECT id FROM shards WHERE status = 'pending'
                           ORDER BY id LIMIT {})) AS p
               JOIN json_each(?1) AS o ON o.key = p.slot) AS g
         WHERE shards.id = g.id
         RETURNING id, scene_id, batch_id, combination_start, combination_end, attempts,
             lease_owner, lease_deadline_ms",
        leasable("?2", "?3", "?4")
    )
});

/// Every poll of a batch in one transaction: the heartbeats due, the listed leases' extension
/// and the grants, one statement each. The outer `Err` is the transaction's (nothing of it
/// stays); a poll's own `Err` is its worker unknown.
async fn grant_together(
    store: &Store,
    c: &mut SqliteConnection,
    polls: &[Poll],
) -> Result<Vec<Result<PollOutcome>>> {
    use sqlx::Connection;
    let mut tx = c
        .begin_with("BEGIN IMMEDIATE")
        .await
        .map_err(Error::db("starting a batch of polls"))?;
    let granted = grant_in(store, &mut tx, polls).await?;
    tx.commit()
        .await
        .map_err(Error::db("committing a batch of polls"))?;
    Ok(granted.committed(store))
}

/// Polls answered in a transaction of another writer's (a batch of shard reports): they are
/// granted with its statements and answered once it commits, instead of taking a writer turn
/// and a commit of their own after it.
#[derive(Debug, Default)]
pub(crate) struct RidingPolls {
    polls: Vec<Poll>,
    granted: Option<Granted>,
}

impl RidingPolls {
    /// Takes the polls waiting now and grants them on `tx` (not committed). Should that fail,
    /// they are answered each on its own by [`RidingPolls::answer`].
    pub(crate) async fn grant(&mut self, store: &Store, tx: &mut SqliteConnection) -> Result<()> {
        let polls = store.polls.take_waiting();
        self.polls = polls.into_iter().filter(|p| !p.reply.is_closed()).collect();
        if self.polls.is_empty() {
            return Ok(());
        }
        metrics::histogram!("drfsearch_poll_batch_size").record(self.polls.len() as f64);
        self.granted = Some(grant_in(store, tx, &self.polls).await?);
        Ok(())
    }

    /// Answers the polls: with their grants when `committed`, else each on its own (under the
    /// caller's writer turn).
    pub(crate) async fn answer(self, store: &Store, committed: bool) {
        match (self.granted, committed) {
            (Some(g), true) => {
                for (p, out) in self.polls.into_iter().zip(g.committed(store)) {
                    let _ = p.reply.send(out);
                }
            }
            _ => answer_alone(store, self.polls).await,
        }
    }
}

/// A batch of polls' statements, run and not committed yet: their answers, and the heartbeats
/// written with them (recorded as written once committed).
#[derive(Debug)]
struct Granted {
    outcomes: Vec<Result<PollOutcome>>,
    heartbeats: Vec<(String, i64)>,
}

impl Granted {
    /// The answers, once the statements are committed.
    fn committed(self, store: &Store) -> Vec<Result<PollOutcome>> {
        for (w, now) in &self.heartbeats {
            store.heartbeats.written(w, *now);
        }
        self.outcomes
    }
}

/// The statements of [`grant_together`] on `tx`.
async fn grant_in(store: &Store, tx: &mut SqliteConnection, polls: &[Poll]) -> Result<Granted> {
    // Heartbeats: the due ones, one UPDATE; a worker it does not find is unknown.
    let mut due: Vec<(&str, i64)> = Vec::new();
    for p in polls {
        if store.heartbeats.due(&p.worker.0, p.clock.now)
            && !due.iter().any(|(w, _)| *w == p.worker.0)
        {
            due.push((&p.worker.0, p.clock.now));
        }
    }
    let mut unknown: HashSet<String> = HashSet::new();
    if !due.is_empty() {
        let listed = serde_json::to_string(&due).map_err(|e| Error::Internal(e.to_string()))?;
        let seen: Vec<String> = sqlx::query_scalar(
            "UPDATE workers SET last_seen_ms = a.now
             FROM (SELECT value ->> 0 AS id, value ->> 1 AS now FROM json_each(?1)) AS a
             WHERE workers.id = a.id RETURNING workers.id",
        )
        .bind(listed)
        .fetch_all(&mut *tx)
        .await
        .map_err(Error::db("recording heartbeats"))?;
        let seen: HashSet<&str> = seen.iter().map(String::as_str).collect();
        unknown = due
            .iter()
            .filter(|(w, _)| !seen.contains(w))
            .map(|(w, _)| w.to_string())
            .collect();
    }
    let known = |p: &&Poll| !unknown.contains(&p.worker.0);
    // Extensions: every listed shard with its holder's clock; the holder alone matches.
    let mut listed = Vec::new();
    for p in polls.iter().filter(known) {
        let ck = p.clock;
        for a in &p.active {
            listed.push(serde_json::json!([
                a.shard.0,
                a.progress,
                p.worker.0,
                ck.now + ck.lease_ms,
                ck.now,
                ck.now - ck.stall_ms
            ]));
        }
    }
    let mut kept: HashSet<(i64, String)> = HashSet::new();
    if !listed.is_empty() {
        let rows: Vec<(i64, String)> = sqlx::query_as(
            "UPDATE shards SET
                 lease_deadline_ms = CASE
                     WHEN a.steps IS NULL OR a.steps > shards.progress_steps
                         OR COALESCE(shards.progress_ms, a.now) >= a.stall_cutoff THEN a.deadline
                     ELSE shards.lease_deadline_ms END,
                 progress_ms = CASE WHEN a.steps > shards.progress_steps THEN a.now
                     ELSE shards.progress_ms END,
                 progress_steps = MAX(shards.progress_steps, COALESCE(a.steps, 0)),
                 updated_ms = a.now
             FROM (SELECT value ->> 0 AS id, value ->> 1 AS steps, value ->> 2 AS owner,
                          value ->> 3 AS deadline, value ->> 4 AS now,
                          value ->> 5 AS stall_cutoff
                   FROM json_each(?1)) AS a
             WHERE shards.id = a.id AND shards.status = 'leased' AND shards.lease_owner = a.owner
             RETURNING shards.id, shards.lease_owner",
        )
        .bind(serde_json::Value::Array(listed).to_string())
        .fetch_all(&mut *tx)
        .await
        .map_err(Error::db("extending leases"))?;
        kept = rows.into_iter().collect();
    }
    // Grants: a slot per lease asked for, the idle ones in the polls' order, then the
    // prefetch ones; the oldest pending shards fill them in order, as many as the queue
    // allows ([`leasable`]), in one UPDATE.
    let slot =
        |p: &Poll| serde_json::json!([p.worker.0, p.clock.now + p.clock.lease_ms, p.clock.now]);
    let mut slots = Vec::new();
    for p in polls.iter().filter(known) {
        slots.extend((p.prefetch..p.n).map(|_| slot(p)));
    }
    let idle = slots.len() as i64;
    for p in polls.iter().filter(known) {
        slots.extend((0..p.prefetch).map(|_| slot(p)));
    }
    let prefetch = slots.len() as i64 - idle;
    let mut granted: HashMap<String, Vec<Lease>> = HashMap::new();
    if !slots.is_empty() {
        let cutoff = polls.first().map_or(0, |p| p.clock.now - p.clock.lease_ms);
        let rows = sqlx::query(GRANT.as_str())
            .bind(serde_json::Value::Array(slots).to_string())
            .bind(idle)
            .bind(prefetch)
            .bind(cutoff)
            .fetch_all(&mut *tx)
            .await
            .map_err(Error::db("leasing shards"))?;
        for r in &rows {
            let (owner, l) = lease_from_row(r)?;
            granted.entry(owner).or_default().push(l);
        }
        for leases in granted.values_mut() {
            // Oldest first, handed out below from the back.
            leases.sort_by_key(|l| std::cmp::Reverse(l.shard));
        }
    }
    let heartbeats = due
        .iter()
        .filter(|(w, _)| !unknown.contains(*w))
        .map(|(w, now)| (w.to_string(), *now))
        .collect();
    let outcomes = polls
        .iter()
        .map(|p| {
            if unknown.contains(&p.worker.0) {
                return Err(Error::NotFound {
                    kind: "worker",
                    id: p.worker.0.clone(),
                });
            }
            let revoked = p
                .active
                .iter()
                .map(|a| a.shard)
                .filter(|s| !kept.contains(&(s.0, p.worker.0.clone())))
                .collect();
            let mine = granted.get_mut(&p.worker.0);
            let leases = match mine {
                Some(all) => {
                    let take = (p.n as usize).min(all.len());
                    let mut l = all.split_off(all.len() - take);
                    l.reverse();
                    l
                }
                None => Vec::new(),
            };
            Ok((revoked, leases))
        })
        .collect();
    Ok(Granted {
        outcomes,
        heartbeats,
    })
}

#[cfg(test)]
mod tests {
    use std::collections::HashSet;
    use std::time::Duration;

    use super::super::corruption_tests::{batch, replay_store, report, scene};
    use crate::error::Error;
    use crate::ids::{PolicyVersion, WorkerId};
    use crate::store::Store;
    use crate::store::leases::{ActiveShard, LeaseClock};
    use crate::store::workers::Role;

    const NOW: i64 = 1_000_000;
    const LEASE_MS: i64 = 60_000;

    fn clock(now: i64) -> LeaseClock {
        LeaseClock {
            now,
            lease_ms: LEASE_MS,
            stall_ms: 5 * LEASE_MS,
        }
    }

    /// A new store with the scripted replay policy registered.
    async fn store_with_policy() -> (tempfile::TempDir, Store, PolicyVersion) {
        let dir = tempfile::tempdir().expect("tempdir");
        let (store, version) = replay_store(&dir.path().join("s.db"), NOW).await;
        (dir, store, version)
    }

    /// Polls the writer has not served yet, waiting for the batch task.
    fn queued(store: &Store) -> usize {
        store.polls.len()
    }

    /// `polls` (worker, listed shards, leases asked for, of which prefetch) sent while the
    /// writer is busy, each queued before the next is sent: they wait together, in this
    /// order, and are answered by one batch.
    async fn poll_together(
        store: &Store,
        polls: Vec<(WorkerId, Vec<ActiveShard>, u32, u32)>,
        now: i64,
    ) -> Vec<crate::error::Result<super::PollOutcome>> {
        let busy = store.write().await.expect("the writer turn");
        let mut tasks = Vec::new();
        for (i, (w, active, k, prefetch)) in polls.into_iter().enumerate() {
            let s = store.clone();
            tasks.push(tokio::spawn(async move {
                s.poll(&w, &active, k, prefetch, clock(now)).await
            }));
            tokio::time::timeout(Duration::from_secs(10), async {
                while queued(store) <= i {
                    tokio::time::sleep(Duration::from_millis(1)).await;
                }
            })
            .await
            .expect("the poll queued");
        }
        drop(busy);
        let mut out = Vec::new();
        for t in tasks {
            out.push(t.await.expect("poll task"));
        }
        out
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn polls_waiting_together_get_distinct_shards_in_one_turn_and_none_twice() {
        let (_dir, store, version) = store_with_policy().await;
        let mut workers = Vec::new();
        for i in 0..40 {
            let w = store
                .register_worker(Role::Search, 3, &format!("w{i}"), 1, "", NOW)
                .await
                .expect("worker");
            workers.push(w);
        }
        // One scene of 2^7 shards of one combination each.
        store
            .insert_batch(&batch(&version, "k", vec![scene(7)], None), NOW)
            .await
            .expect("batch");
        let held = store
            .lease_shards(&workers[0], 1, NOW, LEASE_MS)
            .await
            .expect("lease")[0]
            .clone();
        let progress = ActiveShard {
            shard: held.shard,
            progress: Some(5),
        };
        // Every worker asks for 3; the holder lists its lease, another lists it too (not its
        // own: revoked), and a worker nobody registered polls among them.
        let mut polls: Vec<_> = workers
            .iter()
            .enumerate()
            .map(|(i, w)| (w.clone(), if i < 2 { vec![progress] } else { vec![] }, 3, 0))
            .collect();
        polls.insert(7, (WorkerId("nobody".into()), vec![], 3, 0));
        let before = store.polls.batches();
        let answers = poll_together(&store, polls.clone(), NOW + 1).await;
        assert_eq!(
            store.polls.batches() - before,
            1,
            "the 41 polls took one writer turn"
        );
        let mut granted = HashSet::new();
        for ((w, _, _, _), answer) in polls.iter().zip(&answers) {
            if w.0 == "nobody" {
                assert!(
                    matches!(answer, Err(Error::NotFound { kind: "worker", .. })),
                    "{answer:?}"
                );
                continue;
            }
            let (revoked, leases) = answer.as_ref().expect("a known worker's poll");
            assert_eq!(leases.len(), 3, "{w}");
            assert!(
                leases.windows(2).all(|p| p[0].shard < p[1].shard),
                "oldest first"
            );
            for l in leases {
                assert!(granted.insert(l.shard), "{} granted twice", l.shard);
                assert_ne!(l.shard, held.shard);
                assert_eq!((l.attempt, l.deadline_ms), (1, NOW + 1 + LEASE_MS));
                let (owner, attempts): (String, i64) = sqlx::query_as(
                    "SELECT lease_owner, attempts FROM shards WHERE id = ? AND status = 'leased'",
                )
                .bind(l.shard.0)
                .fetch_one(store.pool())
                .await
                .expect("the granted shard is leased");
                assert_eq!((owner.as_str(), attempts), (w.0.as_str(), 1));
            }
            let expect_revoked = if w == &workers[1] {
                vec![held.shard]
            } else {
                vec![]
            };
            assert_eq!(revoked, &expect_revoked, "{w}");
        }
        assert_eq!(granted.len(), 120);
        let (deadline, steps): (i64, i64) =
            sqlx::query_as("SELECT lease_deadline_ms, progress_steps FROM shards WHERE id = ?")
                .bind(held.shard.0)
                .fetch_one(store.pool())
                .await
                .expect("held");
        assert_eq!(
            (deadline, steps),
            (NOW + 1 + LEASE_MS, 5),
            "the holder's lease is extended"
        );
        // 7 shards left for 40 polls asking 3 each: 7 grants, none twice.
        let polls: Vec<_> = workers.iter().map(|w| (w.clone(), vec![], 3, 0)).collect();
        let answers = poll_together(&store, polls, NOW + 2).await;
        let mut last = 0;
        for a in answers {
            for l in a.expect("poll").1 {
                assert!(granted.insert(l.shard), "{} granted twice", l.shard);
                last += 1;
            }
        }
        assert_eq!(last, 7);
        let (leased, attempts): (i64, i64) =
            sqlx::query_as("SELECT COUNT(*), SUM(attempts) FROM shards WHERE status = 'leased'")
                .fetch_one(store.pool())
                .await
                .expect("count");
        assert_eq!((leased, attempts), (128, 128));
    }

    /// Shard reports queued at the writer are stored in one transaction; a stale one among
    /// them changes nothing and takes nothing from the others.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn reports_waiting_together_are_stored_in_one_turn_and_a_stale_one_changes_nothing() {
        let (_dir, store, version) = store_with_policy().await;
        let a = store
            .register_worker(Role::Search, 8, "a", 1, "", NOW)
            .await
            .expect("a");
        let b = store
            .register_worker(Role::Search, 8, "b", 1, "", NOW)
            .await
            .expect("b");
        store
            .insert_batch(&batch(&version, "k", vec![scene(4)], None), NOW)
            .await
            .expect("batch");
        let leases = store
            .lease_shards(&a, 10, NOW, LEASE_MS)
            .await
            .expect("lease");
        let busy = store.write().await.expect("the writer turn");
        let mut reports = Vec::new();
        // Worker b reports a shard leased to a: stale.
        for (w, l) in leases.iter().map(|l| (&a, l)).chain([(&b, &leases[0])]) {
            let (s, w, l) = (store.clone(), w.clone(), l.clone());
            let span = store.shard_span(l.shard).await.expect("span");
            reports.push(tokio::spawn(async move {
                s.complete_shard(report(&w, &l, span, NOW + 1)).await
            }));
        }
        tokio::time::timeout(Duration::from_secs(10), async {
            while store.reports.len() < 11 {
                tokio::time::sleep(Duration::from_millis(1)).await;
            }
        })
        .await
        .expect("every report queued");
        let before = store.reports.batches();
        drop(busy);
        let mut outcomes = Vec::new();
        for r in reports {
            outcomes.push(r.await.expect("report task").expect("stored"));
        }
        assert_eq!(store.reports.batches() - before, 1, "one writer turn");
        let (stale, stored_ones): (Vec<_>, Vec<_>) = outcomes.iter().partition(|c| c.stale);
        assert_eq!(stale.len(), 1);
        assert_eq!(stale[0].inserted, 0);
        assert_eq!(stored_ones.len(), 10);
        assert!(
            stored_ones.iter().all(|c| c.completed && c.inserted == 1),
            "{stored_ones:?}"
        );
        let (rows, done): (i64, i64) = sqlx::query_as(
            "SELECT (SELECT COUNT(*) FROM shard_results),
                    (SELECT COUNT(*) FROM shards WHERE status = 'done')",
        )
        .fetch_one(store.pool())
        .await
        .expect("count");
        assert_eq!((rows, done), (10, 10));
    }

    /// Prefetch slots are filled only from the shards pending beyond one for each live search
    /// worker (and the idle slots asked for with them), on a poll alone and on polls answered
    /// together: a batch's last shards are left to the workers that come free.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn prefetch_slots_are_filled_only_while_more_shards_wait_than_workers_live() {
        let (_dir, store, version) = store_with_policy().await;
        let mut workers = Vec::new();
        for i in 0..2 {
            let w = store
                .register_worker(Role::Search, 1, &format!("w{i}"), 1, "", NOW)
                .await
                .expect("worker");
            workers.push(w);
        }
        let (a, b) = (&workers[0], &workers[1]);
        let pending = || async {
            let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM shards WHERE status = 'pending'")
                .fetch_one(store.pool())
                .await
                .expect("count");
            n
        };
        // Four scenes leased whole: 4 pending, 2 live workers.
        let mut scenes = Vec::new();
        for i in 0..4 {
            let mut s = scene(1);
            s.scene_index = i;
            scenes.push(s);
        }
        let mut four = batch(&version, "four", scenes, None);
        four.shard_sizing.max_combinations = None;
        store.insert_batch(&four, NOW).await.expect("batch");
        // An idle slot and a prefetch one: 4 - 2 live - 1 idle leaves one to prefetch.
        let (_, got) = store.poll(a, &[], 2, 1, clock(NOW)).await.expect("poll");
        assert_eq!(got.len(), 2, "{got:?}");
        // A prefetch slot alone: 2 pending, not more than the 2 live workers.
        let (_, got) = store.poll(b, &[], 1, 1, clock(NOW)).await.expect("poll");
        assert!(got.is_empty(), "{got:?}");
        assert_eq!(pending().await, 2);
        // Idle slots are filled whatever the queue.
        let (_, got) = store.poll(b, &[], 1, 0, clock(NOW)).await.expect("poll");
        assert_eq!(got.len(), 1);

        // Answered together, 5 pending: a's idle slot, then 2 of the 3 prefetch slots (5 - 2
        // live - 1 idle), in the polls' order (a's, then b's first): 3 granted, 2 left for
        // the workers that come free.
        let mut scenes = Vec::new();
        for i in 0..4 {
            let mut s = scene(1);
            s.scene_index = 10 + i;
            scenes.push(s);
        }
        let mut more = batch(&version, "more", scenes, None);
        more.shard_sizing.max_combinations = None;
        store.insert_batch(&more, NOW).await.expect("batch");
        assert_eq!(pending().await, 5);
        let answers = poll_together(
            &store,
            vec![(a.clone(), vec![], 2, 1), (b.clone(), vec![], 2, 2)],
            NOW + 1,
        )
        .await;
        let got: Vec<usize> = answers
            .into_iter()
            .map(|r| r.expect("poll").1.len())
            .collect();
        assert_eq!(got, vec![2, 1], "a: idle + prefetch, b: one prefetch");
        assert_eq!(pending().await, 2);
    }

    /// A report batch's transaction holding the writer while a poll of `w` queues, and the
    /// poll taken into it ([`super::RidingPolls::grant`]).
    async fn ride(
        store: &Store,
        w: &WorkerId,
    ) -> (
        crate::store::WriteTx,
        super::RidingPolls,
        tokio::task::JoinHandle<crate::error::Result<super::PollOutcome>>,
        u64,
    ) {
        let mut tx = store.write_bulk().await.expect("the writer turn");
        let (s, w) = (store.clone(), w.clone());
        let poll = tokio::spawn(async move { s.poll(&w, &[], 1, 0, clock(NOW)).await });
        tokio::time::timeout(Duration::from_secs(10), async {
            while queued(store) == 0 {
                tokio::time::sleep(Duration::from_millis(1)).await;
            }
        })
        .await
        .expect("the poll queued");
        let before = store.polls.batches();
        let mut riding = super::RidingPolls::default();
        riding.grant(store, &mut tx).await.expect("granted");
        assert_eq!(queued(store), 0, "the riding batch took the poll");
        (tx, riding, poll, before)
    }

    /// Polls waiting while a batch of shard reports is written ride in its transaction: they
    /// are granted with its statements and answered once it commits, taking no writer turn of
    /// their own; a failed transaction answers each on its own.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn polls_waiting_during_a_report_batch_are_granted_in_its_transaction() {
        let (_dir, store, version) = store_with_policy().await;
        let w = store
            .register_worker(Role::Search, 1, "w", 1, "", NOW)
            .await
            .expect("worker");
        store
            .insert_batch(&batch(&version, "k", vec![scene(1)], None), NOW)
            .await
            .expect("batch");
        let (tx, riding, poll, before) = ride(&store, &w).await;
        tx.commit().await.expect("commit");
        riding.answer(&store, true).await;
        let (_, leases) = poll.await.expect("poll task").expect("poll");
        assert_eq!(leases.len(), 1, "{leases:?}");
        assert_eq!(
            store.polls.batches(),
            before,
            "the poll took no batch of its own"
        );
        let owner: Option<String> =
            sqlx::query_scalar("SELECT lease_owner FROM shards WHERE id = ?")
                .bind(leases[0].shard.0)
                .fetch_one(store.pool())
                .await
                .expect("owner");
        assert_eq!(owner.as_deref(), Some(w.0.as_str()));

        // The transaction fails (here: rolled back): the poll is answered on its own.
        let (tx, riding, poll, _) = ride(&store, &w).await;
        drop(tx);
        riding.answer(&store, false).await;
        let (_, again) = poll.await.expect("poll task").expect("poll");
        assert_eq!(again.len(), 1, "{again:?}");
        assert_ne!(again[0].shard, leases[0].shard, "no shard granted twice");
    }
}
