//! The one retry policy of both worker roles (search workers and trainers) for RPCs against a
//! coordinator that cannot be reached: exponential delays (doubling from a first delay up to a
//! cap, never giving up) with jitter (each delay drawn between itself and twice itself, so
//! workers that lost the coordinator together do not all come back in the same millisecond),
//! built with `backon`. Registration, polls and shard reports each pick their delays here; none of them
//! ends by itself, so each waits under a cancellation token (shutdown, a revoked lease, the
//! drain timeout) that ends the retrying at once.

use std::time::Duration;

use backon::{BackoffBuilder, ExponentialBuilder};
use tonic::Code;

/// Codes a client sees when the coordinator could not be reached or went away mid-call: the
/// same request can succeed later. `Cancelled` is what tonic reports for a call whose
/// connection closed under it (a coordinator stopping, a proxy dropping the connection).
pub(crate) fn unreachable(code: Code) -> bool {
    matches!(
        code,
        Code::Unavailable | Code::Unknown | Code::DeadlineExceeded | Code::Cancelled
    )
}

/// First delay and cap of one kind of retry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct RetryPolicy {
    pub first: Duration,
    pub cap: Duration,
}

/// Registering with a coordinator that is down (it may take a while to come back).
pub(crate) const REGISTER: RetryPolicy = RetryPolicy {
    first: Duration::from_millis(100),
    cap: Duration::from_secs(5),
};

/// A failed poll; the wait is also clamped to the heartbeat interval by the poll loop.
pub(crate) const POLL: RetryPolicy = RetryPolicy {
    first: Duration::from_millis(100),
    cap: Duration::from_secs(2),
};

/// Resending a shard's results (its lease stays alive meanwhile: polls keep listing it).
pub(crate) const REPORT: RetryPolicy = RetryPolicy {
    first: Duration::from_millis(50),
    cap: Duration::from_secs(2),
};

impl RetryPolicy {
    /// The `backon` builder of these delays, for `Retryable::retry`.
    pub fn builder(&self) -> ExponentialBuilder {
        ExponentialBuilder::new()
            .with_min_delay(self.first)
            .with_max_delay(self.cap)
            .with_factor(2.0)
            .with_jitter()
            .without_max_times()
    }

    /// The delays of one run of failures, for a loop that retries by itself.
    pub fn delays(&self) -> Delays {
        Delays {
            policy: *self,
            next: self.builder().build(),
        }
    }
}

/// The delays of one run of failures; [`Delays::reset`] after a success.
#[derive(Debug)]
pub(crate) struct Delays {
    policy: RetryPolicy,
    next: <ExponentialBuilder as BackoffBuilder>::Backoff,
}

impl Delays {
    /// How long to wait after the latest failure.
    pub fn next_delay(&mut self) -> Duration {
        self.next.next().unwrap_or(self.policy.cap)
    }

    /// Starts again from the first delay.
    pub fn reset(&mut self) {
        self.next = self.policy.builder().build();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delays_double_up_to_the_cap_and_reset() {
        let mut d = POLL.delays();
        // backon multiplies in f32 seconds: compare whole milliseconds.
        let ms = |d: Duration| (d.as_secs_f64() * 1e3).round() as u64;
        // Each delay is the doubled one (capped) plus a jitter below itself.
        let got: Vec<u64> = (0..7).map(|_| ms(d.next_delay())).collect();
        for (g, want) in got.iter().zip([100, 200, 400, 800, 1600, 2000, 2000]) {
            assert!((want..=2 * want).contains(g), "{got:?}");
        }
        d.reset();
        assert!((100..=200).contains(&ms(d.next_delay())));
        let mut r = REGISTER.delays();
        let last = (0..20).map(|_| ms(r.next_delay())).last().expect("a delay");
        assert!((5_000..=10_000).contains(&last), "{last}");
    }
}
