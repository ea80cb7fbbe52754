//! Fault injection at the transport: the process's output publisher asks its
//! [`FaultInjector`] around every send (see `docs/faults.md`, "How the transport applies a
//! plan"), so every process misbehaves on purpose without code of its own.
//!
//! The process installs its [`FaultHooks`] on its [`crate::Ipc`] before it creates its ports;
//! the publisher of the hooks' `output` topic takes them, every other publisher (health, the
//! process table, statistics) never sees them. With the cargo feature `fault-injection` off
//! the injector is zero-sized and every decision is `Publish`.
//!
//! Nothing here allocates per frame: the freeze copy is made once, on the first frozen frame,
//! and the duplicate's scratch buffer once, on the first duplicated frame.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use aligndrive_contracts::messages::{ControlCommand, VehicleState};
use aligndrive_contracts::{FrameHeader, Topic};
pub use aligndrive_faults::{Applied, FaultInjector, PublishAction};

/// What the observer of the hooks hears: the first time the fault took effect (an action other
/// than `Publish`, a corruption, or a clock offset on the first publish).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FaultEffect {
    /// The publisher's publish count of the frame (from 0).
    pub frame: u64,
    /// The decision for that frame.
    pub action: PublishAction,
    /// Floats (or declared dimensions) corrupted in that frame.
    pub corrupted: usize,
    /// CLOCK_MONOTONIC time of the decision (ns), before any sleep or abort.
    pub time_ns: u64,
}

/// Called once, synchronously, before the first effective action is carried out (so a crash
/// or a hang is reported before it happens).
pub type FaultObserver = Box<dyn FnMut(&FaultEffect)>;

/// One process's fault injection, handed to its [`crate::Ipc`] before the ports are created.
pub struct FaultHooks {
    /// The topic whose publisher is faulted (the process's output).
    pub output: Topic,
    /// The decisions.
    pub injector: FaultInjector,
    /// The process's stop flag: hangs and delays end early once it is set.
    pub stop: Arc<AtomicBool>,
    /// Told once when the fault first takes effect.
    pub observer: Option<FaultObserver>,
}

impl std::fmt::Debug for FaultHooks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FaultHooks")
            .field("output", &self.output)
            .field("injector", &self.injector)
            .finish()
    }
}

/// The float fields of a fixed-size message that a `corrupt` plan may overwrite.
pub trait FloatFields {
    /// Calls `f` with the message's float fields.
    fn with_fields(&mut self, f: &mut dyn FnMut(&mut [&mut f32]) -> usize) -> usize;
}

impl FloatFields for ControlCommand {
    fn with_fields(&mut self, f: &mut dyn FnMut(&mut [&mut f32]) -> usize) -> usize {
        f(&mut [
            &mut self.steer,
            &mut self.throttle,
            &mut self.brake,
            &mut self.accel,
            &mut self.target_speed,
        ])
    }
}

impl FloatFields for VehicleState {
    fn with_fields(&mut self, f: &mut dyn FnMut(&mut [&mut f32]) -> usize) -> usize {
        f(&mut [
            &mut self.x,
            &mut self.y,
            &mut self.yaw,
            &mut self.speed,
            &mut self.accel,
            &mut self.steer_angle,
            &mut self.yaw_rate,
        ])
    }
}

/// CLOCK_MONOTONIC now (ns), the time base of every header stamp.
pub(crate) fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-parameter; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Corrupts the float fields of a fixed-size payload in place, for the payload types that
/// have any (command, vehicle state); others are left alone.
pub(crate) fn corrupt_fixed(
    injector: &mut FaultInjector,
    header: &mut FrameHeader,
    value: &mut dyn std::any::Any,
) -> usize {
    let mut run = |fields: &mut [&mut f32]| injector.corrupt_fields(header, fields);
    if let Some(c) = value.downcast_mut::<ControlCommand>() {
        c.with_fields(&mut run)
    } else if let Some(v) = value.downcast_mut::<VehicleState>() {
        v.with_fields(&mut run)
    } else {
        0
    }
}

/// The per-publisher state of the hooks.
pub(crate) struct PublisherFaults<R> {
    pub(crate) injector: FaultInjector,
    pub(crate) stop: Arc<AtomicBool>,
    observer: Option<FaultObserver>,
    /// Publish count (the `frame` of the plan grammar).
    frame: u64,
    /// The frozen sample (header, payload), copied once.
    pub(crate) retained: Option<(FrameHeader, R)>,
}

impl<R> PublisherFaults<R> {
    pub(crate) fn new(hooks: FaultHooks) -> Self {
        Self {
            injector: hooks.injector,
            stop: hooks.stop,
            observer: hooks.observer,
            frame: 0,
            retained: None,
        }
    }

    /// Decides this frame's action and carries out its side effect (sleep, abort).
    pub(crate) fn decide(&mut self) -> (PublishAction, Applied) {
        let now = monotonic_ns();
        let frame = self.frame;
        self.frame += 1;
        let action = self.injector.before_publish(frame, now);
        let skewed = frame == 0 && self.injector.clock_offset_ns() != 0;
        if action != PublishAction::Publish || skewed {
            self.tell(frame, action, 0, now);
        }
        (action, aligndrive_faults::apply(action, &self.stop))
    }

    /// Reports a corruption of the frame just decided.
    pub(crate) fn corrupted(&mut self, n: usize) {
        if n > 0 {
            let frame = self.frame.saturating_sub(1);
            self.tell(frame, PublishAction::Publish, n, monotonic_ns());
        }
    }

    fn tell(&mut self, frame: u64, action: PublishAction, corrupted: usize, time_ns: u64) {
        if let Some(mut obs) = self.observer.take() {
            obs(&FaultEffect {
                frame,
                action,
                corrupted,
                time_ns,
            });
        }
    }

    /// Re-stamps and skews the header of a sample about to be sent fresh.
    pub(crate) fn stamp(&self, action: PublishAction, h: &mut FrameHeader) {
        if matches!(action, PublishAction::Delay(_)) {
            h.publish_time_ns = monotonic_ns();
        }
        self.injector.skew_stamps(h);
    }
}

#[cfg(all(test, feature = "fault-injection"))]
mod tests {
    use super::*;
    use aligndrive_faults::FaultPlan;
    use std::cell::RefCell;
    use std::rc::Rc;

    fn hooks(plan: &str, seen: Rc<RefCell<Vec<FaultEffect>>>) -> FaultHooks {
        FaultHooks {
            output: Topic::Plan,
            injector: FaultInjector::new(Some(FaultPlan::parse(plan).unwrap())).unwrap(),
            stop: Arc::new(AtomicBool::new(false)),
            observer: Some(Box::new(move |e| seen.borrow_mut().push(*e))),
        }
    }

    #[test]
    fn the_observer_hears_the_first_effect_once() {
        let seen = Rc::new(RefCell::new(Vec::new()));
        let mut f = PublisherFaults::<()>::new(hooks(
            "longitudinal=drop@p=1,frame=3,frames=2",
            Rc::clone(&seen),
        ));
        let actions: Vec<_> = (0..6).map(|_| f.decide().1).collect();
        assert_eq!(
            actions,
            [
                Applied::Send,
                Applied::Send,
                Applied::Send,
                Applied::Skip,
                Applied::Skip,
                Applied::Send
            ]
        );
        let seen = seen.borrow();
        assert_eq!(seen.len(), 1);
        assert_eq!((seen[0].frame, seen[0].action), (3, PublishAction::Skip));
    }

    #[test]
    fn corruption_and_clock_skew_count_as_effects() {
        let seen = Rc::new(RefCell::new(Vec::new()));
        let mut f = PublisherFaults::<()>::new(hooks(
            "longitudinal=corrupt@what=nan,frame=1",
            Rc::clone(&seen),
        ));
        f.decide();
        f.corrupted(0);
        f.decide();
        f.corrupted(4);
        assert_eq!(seen.borrow().len(), 1);
        assert_eq!((seen.borrow()[0].frame, seen.borrow()[0].corrupted), (1, 4));
        let seen = Rc::new(RefCell::new(Vec::new()));
        let mut f =
            PublisherFaults::<()>::new(hooks("sensor=clock_skew@ms=-500", Rc::clone(&seen)));
        let mut h = FrameHeader::new(aligndrive_contracts::Stage::Sensor, 0, 1_000_000_000);
        let (a, _) = f.decide();
        f.stamp(a, &mut h);
        assert_eq!(h.sensor_time_ns, 500_000_000);
        assert_eq!(seen.borrow()[0].frame, 0);
    }
}
