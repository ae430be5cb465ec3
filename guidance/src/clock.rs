//! Where guidance reads the time: a monotonic clock passed in, so that a solve (and the
//! follower's whole step around it) is a function of its arguments. The real-time loop
//! passes the machine's clock and records what it read; a replay gives the same
//! readings back and gets the same time limits and timings, bit for bit.

use std::time::Instant;

/// A monotonic clock in nanoseconds from an origin of its own.
pub trait Clock {
    fn now_ns(&mut self) -> u64;
}

/// The machine's monotonic clock, counted from when this value was made.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: Instant,
}

impl MonotonicClock {
    pub fn starting_now() -> Self {
        Self { origin: Instant::now() }
    }

    /// A clock counting from `origin` (the control loop's start).
    pub fn since(origin: Instant) -> Self {
        Self { origin }
    }
}

impl Clock for MonotonicClock {
    fn now_ns(&mut self) -> u64 {
        self.origin.elapsed().as_nanos() as u64
    }
}

/// Seconds from `earlier` to `later`, two readings of one clock.
pub fn seconds_between(earlier: u64, later: u64) -> f64 {
    later.saturating_sub(earlier) as f64 * 1e-9
}
