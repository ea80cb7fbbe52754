//! Clocks: CLOCK_MONOTONIC (shared by all processes of a machine) and a manual clock for
//! tests.

use std::cell::Cell;
use std::time::Duration;

/// A source of monotonic time in nanoseconds.
pub trait Clock {
    /// Now (ns).
    fn now_ns(&self) -> u64;
}

/// CLOCK_MONOTONIC, the time base of every stamp in a header.
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

/// CLOCK_MONOTONIC now (ns).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-parameter; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        monotonic_ns()
    }
}

/// A clock that only moves when told (unit tests of time-dependent logic).
#[derive(Debug, Default)]
pub struct ManualClock(Cell<u64>);

impl ManualClock {
    /// A clock at `t` ns.
    pub fn new(t: u64) -> Self {
        Self(Cell::new(t))
    }

    /// Moves the clock forward.
    pub fn advance(&self, d: Duration) {
        self.0.set(self.0.get() + d.as_nanos() as u64);
    }

    /// Sets the clock.
    pub fn set(&self, t: u64) {
        self.0.set(t);
    }
}

impl Clock for ManualClock {
    fn now_ns(&self) -> u64 {
        self.0.get()
    }
}

impl<C: Clock + ?Sized> Clock for &C {
    fn now_ns(&self) -> u64 {
        (**self).now_ns()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_moves_forward_and_manual_obeys() {
        let a = monotonic_ns();
        let b = MonotonicClock.now_ns();
        assert!(b >= a && a > 0);
        let c = ManualClock::new(5);
        c.advance(Duration::from_nanos(10));
        assert_eq!(c.now_ns(), 15);
    }
}
