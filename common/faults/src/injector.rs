//! The per-process [`FaultInjector`]: pure decisions, called by the ipc publisher wrapper
//! around every `send`, so every process misbehaves without code of its own.
//!
//! Order of calls for one output sample (frame = the publisher's own publish count, from 0):
//!
//! 1. `action = injector.before_publish(frame, now_ns)`;
//! 2. `applied = faults::apply(action, &stop)` performs the side effect (sleep, abort);
//! 3. on [`crate::Applied::Send`] / [`crate::Applied::SendTwice`]:
//!    `injector.corrupt(&mut header, payload)` (in place, on the loaned sample; no copy),
//!    re-stamp `publish_time_ns` if the action was a delay, `injector.skew_stamps(&mut header)`,
//!    then send (twice); on `Resend`, send the retained sample ([`PublishAction::Freeze`]);
//!    on `Skip`, drop the loan; on `Exit(code)`, return an error that carries the code to
//!    `main`.
//!
//! Random decisions draw from ChaCha8 seeded with `seed ^ fnv1a(process name)`, on the stream
//! numbered by the frame: the decision for frame N depends on (seed, process, N) only, never
//! on how many frames came before. Only `hang` keeps state (when it started).
//!
//! With the `fault-injection` feature off the injector is zero-sized, every method is a no-op
//! with the same signature, and [`FaultInjector::new`] refuses a plan.

use std::time::Duration;

use aligndrive_contracts::FrameHeader;

use crate::plan::FaultPlan;
use crate::sources::FaultSources;

/// What the publisher wrapper should do with this frame's sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PublishAction {
    /// Send it as usual.
    Publish,
    /// Do not send it (drop).
    Skip,
    /// Wait this long, then send it.
    Delay(Duration),
    /// Send it, then send an identical copy (same header, same payload).
    Duplicate,
    /// Do not send it; resend the retained sample with its old header instead. When nothing is
    /// retained yet, send this one and retain a copy of it (header and payload): that is the
    /// sample that stays frozen.
    Freeze,
    /// Stop: send nothing and block the loop this long (`None`: for ever).
    Hang(Option<Duration>),
    /// Abort the process now (`std::process::abort`).
    Crash,
    /// Send the process SIGSTOP now; send the sample once it is continued.
    Stop,
    /// Exit cleanly with this code: drop the ports and return the code from `main`.
    Exit(u8),
}

/// Why an injector could not be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum InjectorError {
    /// A plan was given to a build without the `fault-injection` feature.
    #[error(
        "fault plan `{plan}` refused: this build has no fault injection (cargo feature `fault-injection` is off)"
    )]
    CompiledOut {
        /// The refused plan.
        plan: String,
    },
}

/// Injects one process's faults; see the module documentation for the call order.
#[derive(Debug, Default)]
pub struct FaultInjector {
    #[cfg(feature = "fault-injection")]
    active: Option<Box<active::Active>>,
}

impl FaultInjector {
    /// Whether this build can inject faults (the `fault-injection` feature).
    pub const ENABLED: bool = cfg!(feature = "fault-injection");

    /// An injector for `plan` (`None`: one that never interferes).
    pub fn new(plan: Option<FaultPlan>) -> Result<Self, InjectorError> {
        #[cfg(feature = "fault-injection")]
        {
            Ok(Self {
                active: plan.map(|p| Box::new(active::Active::new(p))),
            })
        }
        #[cfg(not(feature = "fault-injection"))]
        match plan {
            None => Ok(Self {}),
            Some(p) => Err(InjectorError::CompiledOut {
                plan: p.to_string(),
            }),
        }
    }

    /// The injector of `process`, from the winning plan of its sources.
    pub fn for_process(
        process: aligndrive_contracts::Stage,
        sources: &FaultSources,
    ) -> Result<Self, InjectorError> {
        Self::new(sources.plan_for(process).cloned())
    }

    /// An injector that never interferes.
    pub fn disabled() -> Self {
        Self::default()
    }

    /// The plan, if any.
    pub fn plan(&self) -> Option<&FaultPlan> {
        #[cfg(feature = "fault-injection")]
        if let Some(a) = &self.active {
            return Some(&a.plan);
        }
        None
    }

    /// Decides what happens to the sample of `frame` (the publisher's publish count, from 0);
    /// `now_ns` is CLOCK_MONOTONIC (only `hang` uses it, to know when it ends).
    #[inline]
    pub fn before_publish(&mut self, frame: u64, now_ns: u64) -> PublishAction {
        #[cfg(feature = "fault-injection")]
        if let Some(a) = self.active.as_deref_mut() {
            return a.before_publish(frame, now_ns);
        }
        let _ = (frame, now_ns);
        PublishAction::Publish
    }

    /// Corrupts the loaned sample of the frame last passed to [`Self::before_publish`] in place
    /// (a `corrupt` plan in its window); returns how many floats (or declared dimensions)
    /// changed. The validity is left alone: detecting the damage is the consumer's job.
    #[inline]
    pub fn corrupt(&mut self, header: &mut FrameHeader, payload: &mut [f32]) -> usize {
        #[cfg(feature = "fault-injection")]
        if let Some(a) = self.active.as_deref_mut() {
            return a.corrupt(header, payload);
        }
        let _ = (header, payload);
        0
    }

    /// As [`Self::corrupt`], for the float fields of a fixed-size message
    /// (`&mut [&mut cmd.steer, &mut cmd.accel, ...]`).
    #[inline]
    pub fn corrupt_fields(&mut self, header: &mut FrameHeader, fields: &mut [&mut f32]) -> usize {
        #[cfg(feature = "fault-injection")]
        if let Some(a) = self.active.as_deref_mut() {
            return a.corrupt(header, fields);
        }
        let _ = (header, fields);
        0
    }

    /// The offset of this process's clock (ns; `clock_skew`, else 0). The runtime adds it to
    /// its own notion of now, so the process's age checks see the skewed clock too.
    #[inline]
    pub fn clock_offset_ns(&self) -> i64 {
        #[cfg(feature = "fault-injection")]
        if let Some(a) = &self.active {
            return a.clock_offset_ns();
        }
        0
    }

    /// Shifts the stamps this process wrote into `header` by [`Self::clock_offset_ns`]
    /// (see [`crate::corrupt::skew_stamps`]).
    #[inline]
    pub fn skew_stamps(&self, header: &mut FrameHeader) {
        #[cfg(feature = "fault-injection")]
        if let Some(a) = &self.active {
            crate::corrupt::skew_stamps(header, a.plan.process, a.clock_offset_ns());
        }
        let _ = header;
    }

    /// How long to delay readiness (`slow_start`, else zero); see [`crate::apply_startup`].
    #[inline]
    pub fn startup_delay(&self) -> Duration {
        #[cfg(feature = "fault-injection")]
        if let Some(a) = &self.active {
            return a.startup_delay();
        }
        Duration::ZERO
    }
}

#[cfg(feature = "fault-injection")]
mod active {
    use std::time::Duration;

    use aligndrive_contracts::FrameHeader;
    use rand_chacha::ChaCha8Rng;
    use rand_chacha::rand_core::{Rng, SeedableRng};

    use super::PublishAction;
    use crate::corrupt::{CorruptionSpec, Floats, corrupt_in_place};
    use crate::plan::{Corruption, DEFAULT_OUT_OF_RANGE, FaultKind, FaultPlan};

    /// FNV-1a of the process name: different processes with one seed draw different streams.
    fn fnv1a(s: &str) -> u64 {
        s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
        })
    }

    /// A uniform number in [0, 1) from 53 random bits.
    fn unit(x: u64) -> f64 {
        (x >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Hang {
        NotYet,
        Until(Option<u64>),
        Done,
    }

    #[derive(Debug)]
    pub(super) struct Active {
        pub(super) plan: FaultPlan,
        base: ChaCha8Rng,
        last_frame: Option<u64>,
        hang: Hang,
    }

    impl Active {
        pub(super) fn new(plan: FaultPlan) -> Self {
            let seed = plan.params.seed() ^ fnv1a(plan.process.name());
            Self {
                plan,
                base: ChaCha8Rng::seed_from_u64(seed),
                last_frame: None,
                hang: Hang::NotYet,
            }
        }

        /// The random stream of `frame`: independent of every other frame's.
        fn stream(&self, frame: u64) -> ChaCha8Rng {
            let mut r = self.base.clone();
            r.set_stream(frame);
            r
        }

        fn chance(&self, frame: u64) -> bool {
            let p = self.plan.params.probability();
            if p >= 1.0 {
                return true;
            }
            p > 0.0 && unit(self.stream(frame).next_u64()) < p
        }

        pub(super) fn before_publish(&mut self, frame: u64, now_ns: u64) -> PublishAction {
            self.last_frame = Some(frame);
            let (kind, params) = (self.plan.kind, self.plan.params);
            let start = params.start_frame();
            let windowed = |a: &Self, act: PublishAction| {
                if params.in_window(kind, frame) && a.chance(frame) {
                    act
                } else {
                    PublishAction::Publish
                }
            };
            match kind {
                FaultKind::Crash if frame >= start => PublishAction::Crash,
                FaultKind::Stop if frame == start => PublishAction::Stop,
                FaultKind::Exit if frame >= start => PublishAction::Exit(params.code.unwrap_or(1)),
                FaultKind::Hang => self.hang(frame, now_ns),
                FaultKind::Delay => windowed(
                    self,
                    PublishAction::Delay(params.duration().unwrap_or_default()),
                ),
                FaultKind::Drop => windowed(self, PublishAction::Skip),
                FaultKind::Duplicate => windowed(self, PublishAction::Duplicate),
                FaultKind::Freeze if params.in_window(kind, frame) => PublishAction::Freeze,
                _ => PublishAction::Publish,
            }
        }

        fn hang(&mut self, frame: u64, now_ns: u64) -> PublishAction {
            if self.hang == Hang::NotYet && frame >= self.plan.params.start_frame() {
                let until = self
                    .plan
                    .params
                    .duration()
                    .map(|d| now_ns.saturating_add(d.as_nanos() as u64));
                self.hang = Hang::Until(until);
            }
            match self.hang {
                Hang::Until(None) => PublishAction::Hang(None),
                Hang::Until(Some(t)) if now_ns < t => {
                    PublishAction::Hang(Some(Duration::from_nanos(t - now_ns)))
                }
                Hang::Until(Some(_)) => {
                    self.hang = Hang::Done;
                    PublishAction::Publish
                }
                Hang::NotYet | Hang::Done => PublishAction::Publish,
            }
        }

        pub(super) fn corrupt<F: Floats + ?Sized>(
            &mut self,
            header: &mut FrameHeader,
            floats: &mut F,
        ) -> usize {
            let (kind, p) = (self.plan.kind, self.plan.params);
            let Some(frame) = self.last_frame else {
                return 0;
            };
            if kind != FaultKind::Corrupt || !p.in_window(kind, frame) {
                return 0;
            }
            let spec = CorruptionSpec {
                what: p.what.unwrap_or(Corruption::Nan),
                tensor: p.tensor,
                n: p.n,
                value: p.value.unwrap_or(DEFAULT_OUT_OF_RANGE),
            };
            let mut rng = self.stream(frame);
            corrupt_in_place(&spec, header, floats, || rng.next_u64())
        }

        pub(super) fn clock_offset_ns(&self) -> i64 {
            match self.plan.kind {
                FaultKind::ClockSkew => self.plan.params.ms.unwrap_or(0).saturating_mul(1_000_000),
                _ => 0,
            }
        }

        pub(super) fn startup_delay(&self) -> Duration {
            match self.plan.kind {
                FaultKind::SlowStart => self.plan.params.duration().unwrap_or_default(),
                _ => Duration::ZERO,
            }
        }
    }
}

#[cfg(all(test, feature = "fault-injection"))]
mod tests {
    use super::*;
    use aligndrive_contracts::{Stage, TensorLayout};

    const MS: u64 = 1_000_000;

    fn inj(s: &str) -> FaultInjector {
        FaultInjector::new(Some(FaultPlan::parse(s).unwrap())).unwrap()
    }

    fn actions(s: &str, frames: std::ops::Range<u64>) -> Vec<PublishAction> {
        let mut i = inj(s);
        frames.map(|f| i.before_publish(f, f * 100 * MS)).collect()
    }

    use PublishAction::*;

    #[test]
    fn no_plan_never_interferes() {
        let mut i = FaultInjector::disabled();
        assert!(i.plan().is_none());
        assert!((0..100).all(|f| i.before_publish(f, f) == Publish));
        let mut h = FrameHeader::default();
        assert_eq!(i.corrupt(&mut h, &mut [1.0, 2.0]), 0);
        assert_eq!(
            (i.clock_offset_ns(), i.startup_delay()),
            (0, Duration::ZERO)
        );
    }

    #[test]
    fn crash_and_exit_fire_from_their_frame() {
        assert_eq!(
            actions("longitudinal=crash@frame=3", 0..5),
            [Publish, Publish, Publish, Crash, Crash]
        );
        assert_eq!(
            actions("longitudinal=exit@code=3,frame=2", 1..3),
            [Publish, Exit(3)]
        );
        // A skipped frame number still triggers (>=, not ==).
        let mut i = inj("control=crash@frame=3");
        assert_eq!(i.before_publish(7, 0), Crash);
    }

    #[test]
    fn hang_for_a_time_then_resume_once() {
        let mut i = inj("control=hang@frame=2,ms=250");
        assert_eq!(i.before_publish(1, 0), Publish);
        assert_eq!(
            i.before_publish(2, 1000 * MS),
            Hang(Some(Duration::from_millis(250)))
        );
        assert_eq!(
            i.before_publish(2, 1100 * MS),
            Hang(Some(Duration::from_millis(150)))
        );
        assert_eq!(i.before_publish(3, 1250 * MS), Publish);
        assert_eq!(
            i.before_publish(50, 9000 * MS),
            Publish,
            "a hang happens once"
        );
        assert_eq!(
            actions("control=hang@frame=1", 0..3),
            [Publish, Hang(None), Hang(None)]
        );
    }

    #[test]
    fn delay_duplicate_freeze_windows() {
        let d = Delay(Duration::from_millis(400));
        assert_eq!(
            actions("perception=delay@ms=400,frame=1,frames=2", 0..4),
            [Publish, d, d, Publish]
        );
        assert_eq!(
            actions("vehicle=duplicate@frame=2", 0..4),
            [Publish, Publish, Duplicate, Duplicate]
        );
        assert_eq!(
            actions("sensor=freeze@frame=1,frames=2", 0..4),
            [Publish, Freeze, Freeze, Publish]
        );
        assert!(
            actions("perception=drop@p=0", 0..1000)
                .iter()
                .all(|a| *a == Publish)
        );
        assert!(
            actions("perception=drop@p=1", 0..1000)
                .iter()
                .all(|a| *a == Skip)
        );
    }

    #[test]
    fn drop_rate_is_p_and_reproducible() {
        let a = actions("perception=drop@p=0.3,seed=7", 0..10_000);
        let skipped = a.iter().filter(|x| **x == Skip).count();
        assert!(
            (2_850..=3_150).contains(&skipped),
            "{skipped} drops of 10000 at p = 0.3"
        );
        assert_eq!(
            a,
            actions("perception=drop@p=0.3,seed=7", 0..10_000),
            "same seed, same run"
        );
        assert_ne!(
            a,
            actions("perception=drop@p=0.3,seed=8", 0..10_000),
            "seed matters"
        );
        assert_ne!(
            a,
            actions("drive_path=drop@p=0.3,seed=7", 0..10_000),
            "process matters"
        );
        let delays = actions("perception=delay@ms=300,p=0.5", 0..10_000);
        let n = delays.iter().filter(|x| matches!(x, Delay(_))).count();
        assert!((4_800..=5_200).contains(&n), "{n}");
    }

    #[test]
    fn decision_of_frame_n_ignores_history() {
        let all = actions("perception=drop@p=0.5,seed=3", 0..200);
        let mut i = inj("perception=drop@p=0.5,seed=3");
        // Ask only every seventh frame, out of order: same answers.
        for f in (0..200u32).step_by(7).rev().map(u64::from) {
            assert_eq!(i.before_publish(f, 0), all[f as usize], "frame {f}");
        }
    }

    #[test]
    fn corrupt_at_frame_n_once_or_from_n_on() {
        let layout = TensorLayout::new(&[("t", &[8])]).unwrap();
        let run = |s: &str| -> Vec<usize> {
            let mut i = inj(s);
            (0..6)
                .map(|f| {
                    let mut h = FrameHeader::new(Stage::DrivePath, f, 1);
                    layout.declare(&mut h);
                    let mut buf = vec![1.0f32; 8];
                    assert_eq!(i.before_publish(f, 0), Publish);
                    let n = i.corrupt(&mut h, &mut buf);
                    assert_eq!(buf.iter().filter(|x| !x.is_finite()).count(), n.min(8));
                    n
                })
                .collect()
        };
        assert_eq!(
            run("drive_path=corrupt@what=nan,frame=2"),
            [0, 0, 8, 0, 0, 0]
        );
        assert_eq!(
            run("drive_path=corrupt@what=inf,from=3"),
            [0, 0, 0, 8, 8, 8]
        );
        assert_eq!(
            run("drive_path=corrupt@what=inf,from=1,frames=2,n=1"),
            [0, 1, 1, 0, 0, 0]
        );
        // Random indices are reproducible.
        let pick = || {
            let mut i = inj("drive_path=corrupt@what=range,frame=0,n=3,seed=5");
            let mut h = FrameHeader::default();
            let mut buf = vec![0.0f32; 1000];
            i.before_publish(0, 0);
            i.corrupt(&mut h, &mut buf);
            (0..1000).filter(|k| buf[*k] != 0.0).collect::<Vec<_>>()
        };
        assert_eq!(pick(), pick());
        assert!(!pick().is_empty());
    }

    #[test]
    fn clock_skew_and_slow_start() {
        let i = inj("sensor=clock_skew@ms=-500");
        assert_eq!(i.clock_offset_ns(), -500_000_000);
        let mut h = FrameHeader::new(Stage::Sensor, 0, 2_000_000_000);
        i.skew_stamps(&mut h);
        assert_eq!(h.sensor_time_ns, 1_500_000_000);
        assert_eq!(
            inj("control=slow_start@ms=3000").startup_delay(),
            Duration::from_secs(3)
        );
        assert_eq!(actions("sensor=clock_skew@ms=-500", 0..3), [Publish; 3]);
    }
}

#[cfg(all(test, not(feature = "fault-injection")))]
mod tests_compiled_out {
    use super::*;

    #[test]
    fn zero_sized_no_op_that_refuses_plans() {
        assert_eq!(std::mem::size_of::<FaultInjector>(), 0);
        const { assert!(!FaultInjector::ENABLED) };
        let mut i = FaultInjector::new(None).unwrap();
        assert_eq!(i.before_publish(5, 5), PublishAction::Publish);
        let plan = FaultPlan::parse("control=crash@frame=1").unwrap();
        let e = FaultInjector::new(Some(plan)).unwrap_err();
        assert!(e.to_string().contains("fault-injection"), "{e}");
    }
}
