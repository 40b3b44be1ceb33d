//! A queue in front of the writer whose waiting entries are written together: the first
//! entry of an empty queue starts a batch task, which waits for the writer turn while more
//! entries join and then takes them all (up to a bound) for one turn, until the queue is
//! empty. Polls ([`super::polls`]) and shard reports ([`super::results`]) use it.
//!
//! A batch task ends when the queue is empty; it outlives no request by more than the
//! batches already queued, so it needs no cancellation token.

use std::sync::{Mutex, MutexGuard};

#[derive(Debug)]
struct Queue<T> {
    entries: Vec<T>,
    /// Whether a batch task runs (it takes the queue at its next turn).
    running: bool,
}

/// Entries waiting to be written together.
#[derive(Debug)]
pub(crate) struct Combiner<T> {
    queue: Mutex<Queue<T>>,
    /// Batches taken (tests count the writer turns entries took).
    #[cfg(test)]
    batches: std::sync::atomic::AtomicU64,
}

impl<T> Default for Combiner<T> {
    fn default() -> Self {
        Self {
            queue: Mutex::new(Queue {
                entries: Vec::new(),
                running: false,
            }),
            #[cfg(test)]
            batches: Default::default(),
        }
    }
}

impl<T> Combiner<T> {
    fn lock(&self) -> MutexGuard<'_, Queue<T>> {
        // A vector and a flag, consistent after every statement.
        self.queue.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Queues `entry`; `true` when no batch task runs and the caller must start one.
    pub(crate) fn push(&self, entry: T) -> bool {
        let mut q = self.lock();
        q.entries.push(entry);
        !std::mem::replace(&mut q.running, true)
    }

    /// The batch task's next batch, the oldest `max` entries at most; `None` when the queue is
    /// empty (the task ends: the next entry starts another).
    pub(crate) fn take(&self, max: usize) -> Option<Vec<T>> {
        let mut q = self.lock();
        if q.entries.is_empty() {
            q.running = false;
            return None;
        }
        #[cfg(test)]
        self.batches
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        if q.entries.len() <= max {
            Some(std::mem::take(&mut q.entries))
        } else {
            Some(q.entries.drain(..max).collect())
        }
    }

    /// Takes every entry waiting, for a batch of another queue's task to serve with its own:
    /// the queue's own task, if one runs, goes on as it would (it finds fewer or none).
    pub(crate) fn take_waiting(&self) -> Vec<T> {
        std::mem::take(&mut self.lock().entries)
    }

    /// Entries waiting.
    #[cfg(test)]
    pub(crate) fn len(&self) -> usize {
        self.lock().entries.len()
    }

    /// Batches taken so far.
    #[cfg(test)]
    pub(crate) fn batches(&self) -> u64 {
        self.batches.load(std::sync::atomic::Ordering::SeqCst)
    }
}
