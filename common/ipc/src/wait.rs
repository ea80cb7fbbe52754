//! The event loop: one `ppoll(2)` over the inputs' listener descriptors, with each input's
//! arrival deadline and an optional periodic tick kept here.
//!
//! It replaces iceoryx2's `WaitSet`, whose `wait_and_process_once_with_timeout` builds two `Vec`s
//! per wake-up; this loop sets its descriptor and timer tables up once and allocates nothing
//! afterwards. It keeps the `WaitSet`'s timing rules: a deadline restarts when its listener
//! signals (any event), a silent input misses it once per elapsed period, a tick fires once per
//! period boundary crossed (late ticks are not queued up), the inputs that signalled restart
//! their deadlines before anything is reported, and missed deadlines and the tick are reported
//! before the notifications of the same wake-up.

use std::io;
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

use crate::error::WaitError;
use crate::event_ids;
use crate::ports::Input;

/// Why the loop woke the caller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// Input `i` has new samples.
    Data(usize),
    /// Input `i` missed its arrival deadline.
    Missed(usize),
    /// The producer of input `i` died (reported by the process that cleaned it up).
    ProducerDead(usize),
    /// The producer of input `i` appeared.
    ProducerCreated(usize),
    /// The producer of input `i` left cleanly.
    ProducerDropped(usize),
    /// The periodic tick.
    Tick,
}

/// Waits on listeners, deadlines and a tick; see [`EventLoop::run`].
#[derive(Debug)]
pub struct EventLoop;

/// How long one wait may block before the stop flag is checked again.
const STOP_POLL: Duration = Duration::from_millis(50);

/// A period counted from `start`: due at each multiple of `period` after it.
#[derive(Debug, Clone, Copy)]
struct Periodic {
    start: Instant,
    period: Duration,
    due: Instant,
}

impl Periodic {
    fn new(start: Instant, period: Duration) -> Self {
        Self {
            start,
            period,
            due: start + period,
        }
    }

    /// Starts the period again at `now` (a deadline whose input signalled).
    fn restart(&mut self, now: Instant) {
        *self = Self::new(now, self.period);
    }

    /// Whether a period boundary passed since the last report; moves `due` to the next
    /// boundary after `now` (boundaries missed while the caller was busy count once).
    fn passed(&mut self, now: Instant) -> bool {
        if now < self.due {
            return false;
        }
        // The part of the current period already gone (< period, so it fits a u64 of nanos).
        let into = (now - self.start).as_nanos() % self.period.as_nanos();
        self.due = now + (self.period - Duration::from_nanos(into as u64));
        true
    }
}

/// The events one listener delivered in one drain.
#[derive(Debug, Default)]
struct Drained {
    data: bool,
    dead: bool,
    created: bool,
    dropped: bool,
}

impl Drained {
    /// The wakes for input `k`, in the order a consumer needs them: a new producer before its
    /// data, its data before its departure.
    fn wakes(&self, k: usize) -> impl Iterator<Item = Wake> {
        [
            self.created.then_some(Wake::ProducerCreated(k)),
            self.data.then_some(Wake::Data(k)),
            self.dropped.then_some(Wake::ProducerDropped(k)),
            self.dead.then_some(Wake::ProducerDead(k)),
        ]
        .into_iter()
        .flatten()
    }
}

impl EventLoop {
    /// Waits on every input (with its deadline) and the optional `tick`, calling `f` for each
    /// wake-up until `stop` is set or `f` breaks. Every listener that signalled is drained before
    /// `f` hears of it, so the loop never spins on stale notifications. The caller's
    /// signal-hook flag is `stop` (checked at least every 50 ms).
    pub fn run<F: FnMut(Wake) -> ControlFlow<()>>(
        inputs: &[&dyn Input],
        tick: Option<Duration>,
        stop: &AtomicBool,
        mut f: F,
    ) -> Result<(), WaitError> {
        if inputs.is_empty() && tick.is_none() {
            return Err(WaitError::Setup(
                "nothing to wait on: no input and no tick (give the loop at least one)".into(),
            ));
        }
        if tick == Some(Duration::ZERO)
            || inputs.iter().any(|i| i.deadline() == Some(Duration::ZERO))
        {
            return Err(WaitError::Setup(
                "a zero tick or arrival deadline would fire on every wake-up: give it a positive period"
                    .into(),
            ));
        }
        let mut fds: Vec<libc::pollfd> = inputs
            .iter()
            .map(|i| libc::pollfd {
                // SAFETY: the descriptor stays open while the listener lives, which outlives
                // this call (`inputs` is borrowed for it); it is only polled.
                fd: unsafe { i.listener().file_descriptor().native_handle() },
                events: libc::POLLIN,
                revents: 0,
            })
            .collect();
        let start = Instant::now();
        let mut deadlines: Vec<Option<Periodic>> = inputs
            .iter()
            .map(|i| i.deadline().map(|d| Periodic::new(start, d)))
            .collect();
        let mut ticker = tick.map(|t| Periodic::new(start, t));

        while !stop.load(Ordering::Relaxed) {
            let now = Instant::now();
            let next = deadlines
                .iter()
                .flatten()
                .chain(&ticker)
                .map(|p| p.due)
                .min();
            let wait = next.map_or(STOP_POLL, |due| {
                due.saturating_duration_since(now).min(STOP_POLL)
            });
            let timeout = libc::timespec {
                tv_sec: wait.as_secs() as libc::time_t,
                tv_nsec: wait.subsec_nanos().into(),
            };
            // SAFETY: `fds` is a live array of `fds.len()` pollfd; the timeout outlives the call;
            // no signal mask is changed.
            let woken = unsafe {
                libc::ppoll(
                    fds.as_mut_ptr(),
                    fds.len() as libc::nfds_t,
                    &timeout,
                    std::ptr::null(),
                )
            };
            if woken < 0 {
                let e = io::Error::last_os_error();
                if e.kind() == io::ErrorKind::Interrupted {
                    continue;
                }
                return Err(WaitError::Wait(format!(
                    "ppoll over {} listeners: {e}",
                    fds.len()
                )));
            }
            let now = Instant::now();
            for (pfd, deadline) in fds.iter().zip(&mut deadlines) {
                if pfd.revents != 0
                    && let Some(d) = deadline
                {
                    d.restart(now);
                }
            }
            for (k, deadline) in deadlines.iter_mut().enumerate() {
                if let Some(d) = deadline
                    && d.passed(now)
                    && f(Wake::Missed(k)).is_break()
                {
                    return Ok(());
                }
            }
            if let Some(t) = &mut ticker
                && t.passed(now)
                && f(Wake::Tick).is_break()
            {
                return Ok(());
            }
            for (k, pfd) in fds.iter_mut().enumerate() {
                let revents = std::mem::take(&mut pfd.revents);
                if revents == 0 {
                    continue;
                }
                if revents & (libc::POLLERR | libc::POLLHUP | libc::POLLNVAL) != 0 {
                    return Err(WaitError::Wait(format!(
                        "the listener of input {k} failed (poll events {revents:#x}): reopen its subscriber"
                    )));
                }
                let mut got = Drained::default();
                inputs[k]
                    .listener()
                    .try_wait(|a| match a.id.as_value() {
                        event_ids::DATA => got.data = true,
                        event_ids::DEAD => got.dead = true,
                        event_ids::CREATED => got.created = true,
                        event_ids::DROPPED => got.dropped = true,
                        _ => {}
                    })
                    .map_err(|e| WaitError::Drain(format!("input {k}: {e:?}")))?;
                for w in got.wakes(k) {
                    if f(w).is_break() {
                        return Ok(());
                    }
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_period_passes_once_per_boundary_and_skips_the_ones_slept_through() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        let mut p = Periodic::new(t0, ms(10));
        assert!(!p.passed(t0 + ms(9)));
        assert!(p.passed(t0 + ms(10)));
        assert!(!p.passed(t0 + ms(15)), "reported twice in one period");
        // Three boundaries slept through count once; the next is the one after `now`.
        assert!(p.passed(t0 + ms(43)));
        assert_eq!(p.due, t0 + ms(50));
        assert!(!p.passed(t0 + ms(49)));
        assert!(p.passed(t0 + ms(50)));
    }

    #[test]
    fn a_restarted_deadline_counts_from_the_signal() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        let mut p = Periodic::new(t0, ms(10));
        p.restart(t0 + ms(8));
        assert!(!p.passed(t0 + ms(17)));
        assert!(p.passed(t0 + ms(18)));
    }

    #[test]
    fn drained_events_wake_in_producer_order() {
        let d = Drained {
            data: true,
            dead: true,
            created: true,
            dropped: true,
        };
        let w: Vec<_> = d.wakes(3).collect();
        assert_eq!(
            w,
            [
                Wake::ProducerCreated(3),
                Wake::Data(3),
                Wake::ProducerDropped(3),
                Wake::ProducerDead(3)
            ]
        );
    }
}
