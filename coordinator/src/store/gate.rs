//! The writer gate: this process's write transactions take turns here before they ask SQLite
//! for its write lock, small ones first.
//!
//! Why: SQLite has one write lock per database, and its busy handler sleeps with back-off, so
//! writers contending inside SQLite wait far longer than writers queued in process. And a
//! poll (heartbeat + lease grant, well under a millisecond of SQL) must not queue behind
//! several shards of results (a few milliseconds each): when the gate opens it goes to the
//! oldest waiting *small* writer, and to a bulk writer (results) when no small one waits or
//! after [`SMALL_TURNS_IN_A_ROW`] small turns in a row. That bound is what keeps bulk writers
//! from starving: a fleet whose polls arrive faster than the writer serves them keeps the
//! small queue from ever emptying, and the shards' results would wait behind them until their
//! leases ran out and were granted again.
//!
//! Clients' writes (submissions, cancellations, round requests) wait in a queue of their own:
//! any number of clients may send them, so they must not go before workers' writes the way
//! small writes do. When no small writer waits, bulk and client writers take turns, so neither
//! a flood of client writes holds back result writes nor the other way round.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

use tokio::sync::oneshot;

/// The most turns in a row that go to small writers while bulk or client writers wait.
pub(crate) const SMALL_TURNS_IN_A_ROW: u32 = 4;

/// Which queue a writer waits in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Priority {
    /// Polls, heartbeats, failures, the reaper, submissions: short transactions.
    Small,
    /// Result writes: many rows, served when no small writer waits.
    Bulk,
    /// Clients' writes: served when no small writer waits, taking turns with bulk ones.
    Client,
}

#[derive(Debug, Default)]
struct State {
    held: bool,
    small: VecDeque<oneshot::Sender<Turn>>,
    bulk: VecDeque<oneshot::Sender<Turn>>,
    client: VecDeque<oneshot::Sender<Turn>>,
    /// Whether the last turn given from the bulk and client queues went to a client.
    client_last: bool,
    /// Small turns given in a row while bulk or client writers waited.
    small_in_a_row: u32,
}

impl State {
    /// The next waiter: small ones first (up to [`SMALL_TURNS_IN_A_ROW`] while others wait),
    /// then bulk and client ones in turn.
    fn next(&mut self) -> Option<oneshot::Sender<Turn>> {
        let others_wait = !self.bulk.is_empty() || !self.client.is_empty();
        if (!others_wait || self.small_in_a_row < SMALL_TURNS_IN_A_ROW)
            && let Some(tx) = self.small.pop_front()
        {
            if others_wait {
                self.small_in_a_row += 1;
            }
            return Some(tx);
        }
        self.small_in_a_row = 0;
        let client_first = !self.client_last;
        let next = if client_first {
            self.client.pop_front().map(|t| (t, true))
        } else {
            self.bulk.pop_front().map(|t| (t, false))
        }
        .or_else(|| {
            if client_first {
                self.bulk.pop_front().map(|t| (t, false))
            } else {
                self.client.pop_front().map(|t| (t, true))
            }
        });
        next.map(|(tx, client)| {
            self.client_last = client;
            tx
        })
    }
}

/// A FIFO-per-priority mutual exclusion for writers (cheap to clone).
#[derive(Debug, Clone, Default)]
pub(crate) struct Gate {
    state: Arc<Mutex<State>>,
}

/// The right to write, until dropped (then it passes to the next waiter).
#[derive(Debug)]
pub(crate) struct Turn {
    gate: Option<Gate>,
}

impl Gate {
    fn lock(&self) -> MutexGuard<'_, State> {
        // The state is a flag and two queues, consistent after every statement: a panic
        // elsewhere cannot leave it half-updated.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Waits for this writer's turn.
    pub(crate) async fn enter(&self, priority: Priority) -> Turn {
        let rx = {
            let mut s = self.lock();
            if !s.held {
                s.held = true;
                return Turn {
                    gate: Some(self.clone()),
                };
            }
            let (tx, rx) = oneshot::channel();
            match priority {
                Priority::Small => s.small.push_back(tx),
                Priority::Bulk => s.bulk.push_back(tx),
                Priority::Client => s.client.push_back(tx),
            }
            rx
        };
        match rx.await {
            Ok(turn) => turn,
            // The sender is only dropped by `pass` after a failed send, never while pending;
            // a dropped gate means nothing else can write either: take an unchecked turn.
            Err(_) => Turn { gate: None },
        }
    }

    /// Writers waiting for their turn (tests wait on it to queue writers in a known order).
    #[cfg(test)]
    pub(crate) fn waiting(&self) -> usize {
        let s = self.lock();
        s.small.len() + s.bulk.len() + s.client.len()
    }

    /// Hands the gate to the next live waiter, or opens it.
    fn pass(&self) {
        let mut s = self.lock();
        loop {
            let next = s.next();
            let Some(tx) = next else {
                s.held = false;
                return;
            };
            // A waiter whose future was dropped (a cancelled request) refuses the turn: try
            // the next one. If the receiver is dropped after accepting, the turn's Drop
            // passes it on again.
            match tx.send(Turn {
                gate: Some(self.clone()),
            }) {
                Ok(()) => return,
                Err(mut refused) => {
                    // Do not let the refused turn's Drop re-enter `pass` (we hold the lock).
                    refused.gate = None;
                }
            }
        }
    }
}

impl Drop for Turn {
    fn drop(&mut self) {
        if let Some(g) = self.gate.take() {
            g.pass();
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    /// Waits until more than `n` writers wait at `gate`.
    async fn queue_grows_past(gate: &Gate, n: usize) {
        tokio::time::timeout(Duration::from_secs(5), async {
            while gate.waiting() <= n {
                tokio::task::yield_now().await;
            }
        })
        .await
        .expect("the writer queued");
    }

    #[tokio::test]
    async fn small_writers_go_before_waiting_bulk_writers_and_cancelled_waiters_are_skipped() {
        let gate = Gate::default();
        let first = gate.enter(Priority::Bulk).await;
        let order = Arc::new(Mutex::new(Vec::new()));
        let mut tasks = Vec::new();
        for (name, p) in [
            ("bulk-1", Priority::Bulk),
            ("small-1", Priority::Small),
            ("bulk-2", Priority::Bulk),
            ("small-2", Priority::Small),
        ] {
            let (g, o) = (gate.clone(), order.clone());
            let queued = gate.waiting();
            tasks.push(tokio::spawn(async move {
                let _t = g.enter(p).await;
                o.lock().expect("order").push(name);
                tokio::task::yield_now().await;
            }));
            // Queue them in this order: each is waiting before the next is spawned.
            queue_grows_past(&gate, queued).await;
        }
        // A waiter that gives up before its turn must not block the others.
        let g = gate.clone();
        let queued = gate.waiting();
        let cancelled = tokio::spawn(async move {
            let _t = g.enter(Priority::Small).await;
            unreachable!("aborted before its turn");
        });
        queue_grows_past(&gate, queued).await;
        cancelled.abort();
        let _ = cancelled.await;
        drop(first);
        for t in tasks {
            t.await.expect("writer task");
        }
        assert_eq!(
            *order.lock().expect("order"),
            vec!["small-1", "small-2", "bulk-1", "bulk-2"]
        );
        // Open again: an uncontended writer enters at once.
        let t = tokio::time::timeout(Duration::from_secs(1), gate.enter(Priority::Client)).await;
        assert!(t.is_ok());
        drop(t);
        let t = tokio::time::timeout(Duration::from_secs(1), gate.enter(Priority::Bulk)).await;
        assert!(t.is_ok());
    }

    /// Client writes never hold back result writes: with both queued, they take turns.
    #[tokio::test]
    async fn client_and_bulk_writers_take_turns() {
        let gate = Gate::default();
        let first = gate.enter(Priority::Small).await;
        let order = Arc::new(Mutex::new(Vec::new()));
        let mut tasks = Vec::new();
        for (name, p) in [
            ("client-1", Priority::Client),
            ("client-2", Priority::Client),
            ("client-3", Priority::Client),
            ("bulk-1", Priority::Bulk),
            ("bulk-2", Priority::Bulk),
        ] {
            let (g, o) = (gate.clone(), order.clone());
            let queued = gate.waiting();
            tasks.push(tokio::spawn(async move {
                let _t = g.enter(p).await;
                o.lock().expect("order").push(name);
            }));
            // Queue them in this order: each is waiting before the next is spawned.
            queue_grows_past(&gate, queued).await;
        }
        drop(first);
        for t in tasks {
            t.await.expect("writer task");
        }
        assert_eq!(
            *order.lock().expect("order"),
            vec!["client-1", "bulk-1", "client-2", "bulk-2", "client-3"]
        );
    }

    /// Small writers that keep arriving (a fleet polling faster than the writer serves it)
    /// never keep a bulk writer waiting for more than [`SMALL_TURNS_IN_A_ROW`] turns.
    #[tokio::test]
    async fn a_stream_of_small_writers_does_not_starve_a_bulk_writer() {
        use std::sync::atomic::{AtomicU32, Ordering};
        /// A small writer that, holding its turn, queues the next one (`left` more): the
        /// small queue never empties.
        fn small(gate: Gate, turns: Arc<AtomicU32>, left: u32) {
            tokio::spawn(async move {
                let _t = gate.enter(Priority::Small).await;
                if left > 0 {
                    let queued = gate.waiting();
                    small(gate.clone(), turns.clone(), left - 1);
                    queue_grows_past(&gate, queued).await;
                }
                turns.fetch_add(1, Ordering::SeqCst);
            });
        }
        let gate = Gate::default();
        let first = gate.enter(Priority::Small).await;
        let turns = Arc::new(AtomicU32::new(0));
        small(gate.clone(), turns.clone(), 100);
        queue_grows_past(&gate, 0).await;
        let (g, t) = (gate.clone(), turns.clone());
        let bulk = tokio::spawn(async move {
            let _t = g.enter(Priority::Bulk).await;
            t.load(Ordering::SeqCst)
        });
        queue_grows_past(&gate, 1).await;
        drop(first);
        let after = tokio::time::timeout(Duration::from_secs(10), bulk)
            .await
            .expect("the bulk writer got a turn")
            .expect("bulk task");
        // The bound's turns, not the whole stream's 101.
        assert_eq!(
            after, SMALL_TURNS_IN_A_ROW,
            "small turns before the bulk writer's"
        );
    }
}
