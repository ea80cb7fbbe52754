//! The event loop: one WaitSet over the inputs' listeners with their arrival deadlines and an
//! optional periodic tick.

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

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

/// Runs a WaitSet over listeners; see [`EventLoop::run`].
#[derive(Debug)]
pub struct EventLoop;

/// How long one wait may block before the stop flag is checked again.
const STOP_POLL: Duration = Duration::from_millis(50);

impl EventLoop {
    /// Waits on every input (with its deadline) and the optional `tick`, calling `f` for each
    /// wake-up until `stop` is set or `f` breaks. Every triggered listener is drained before
    /// `f` runs, so the WaitSet never spins on stale notifications. iceoryx2's own signal
    /// handling is off: the caller's signal-hook flag is `stop`.
    pub fn run<F: FnMut(Wake) -> ControlFlow<()>>(
        inputs: &[&dyn Input],
        tick: Option<Duration>,
        stop: &AtomicBool,
        mut f: F,
    ) -> Result<(), WaitError> {
        let ws = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| WaitError::Setup(format!("{e:?}")))?;
        let mut guards = Vec::with_capacity(inputs.len());
        for input in inputs {
            let g = match input.deadline() {
                Some(d) => ws.attach_deadline(input.listener(), d),
                None => ws.attach_notification(input.listener()),
            }
            .map_err(|e| WaitError::Setup(format!("{e:?}")))?;
            guards.push(g);
        }
        let tick_guard = tick
            .map(|t| ws.attach_interval(t))
            .transpose()
            .map_err(|e| WaitError::Setup(format!("{e:?}")))?;

        let mut failure: Option<WaitError> = None;
        let mut done = false;
        while !done && !stop.load(Ordering::Relaxed) {
            let res = ws.wait_and_process_once_with_timeout(
                |id| {
                    for (k, g) in guards.iter().enumerate() {
                        let wakes = if id.has_event_from(g) {
                            let (mut data, mut dead, mut created, mut dropped) =
                                (false, false, false, false);
                            if let Err(e) =
                                inputs[k].listener().try_wait(|a| match a.id.as_value() {
                                    event_ids::DATA => data = true,
                                    event_ids::DEAD => dead = true,
                                    event_ids::CREATED => created = true,
                                    event_ids::DROPPED => dropped = true,
                                    _ => {}
                                })
                            {
                                failure = Some(WaitError::Drain(format!("{e:?}")));
                                return CallbackProgression::Stop;
                            }
                            [
                                created.then_some(Wake::ProducerCreated(k)),
                                data.then_some(Wake::Data(k)),
                                dropped.then_some(Wake::ProducerDropped(k)),
                                dead.then_some(Wake::ProducerDead(k)),
                            ]
                        } else if id.has_missed_deadline(g) {
                            [Some(Wake::Missed(k)), None, None, None]
                        } else {
                            continue;
                        };
                        for w in wakes.into_iter().flatten() {
                            if f(w).is_break() {
                                done = true;
                                return CallbackProgression::Stop;
                            }
                        }
                    }
                    if let Some(tg) = &tick_guard
                        && id.has_event_from(tg)
                        && f(Wake::Tick).is_break()
                    {
                        done = true;
                        return CallbackProgression::Stop;
                    }
                    CallbackProgression::Continue
                },
                STOP_POLL,
            );
            if let Some(e) = failure.take() {
                return Err(e);
            }
            match res {
                Ok(_) => {}
                Err(e) => return Err(WaitError::Wait(format!("{e:?}"))),
            }
        }
        Ok(())
    }
}
