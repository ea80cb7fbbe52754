//! Control's last line of defence: hold, minimal-risk manoeuvre, standstill, recovery.
//!
//! Plain code with the time passed in, so every transition is unit-tested without processes.
//!
//! * **Nominal**: the newest plan is valid; follow it.
//! * **Hold**: the plan went bad (late, stale, invalid, producer dead); follow the last valid
//!   trajectory for at most `hold_ms` after that trajectory arrived.
//! * **ComfortStop / EmergencyStop**: decelerate at `comfort_decel` (or `emergency_decel` when
//!   the producer is dead or there is no valid path to steer along), steering along the last
//!   valid path, until standstill.
//! * **Standstill**: hold the brake.
//! * From Init or Hold, `recover_valid_plans` consecutive valid plans return to Nominal.
//! * The minimal-risk manoeuvre (ComfortStop, EmergencyStop, Standstill) **latches**: it runs
//!   to standstill, and is released there after `release_valid_plans` consecutive valid
//!   plans under the release policy:
//!   `auto` (the simulator) releases on the count alone, `manual` (a vehicle) also needs an
//!   operator's release ([`SafeStop::request_release`]; control takes it from SIGUSR1).
//!
//! The vehicle-state feedback is an input like the plan: when it is bad (late, stale,
//! rejected, its producer dead) there is no Hold (following a trajectory on a frozen pose is
//! blind): control enters the comfort stop at once (the emergency stop when the vehicle's
//! producer is dead), at the first step after the fault is seen. Control steps at least once
//! per control period, so a rejected state leads to the MRM within one control period, a
//! silent vehicle within `[runtime.stages.vehicle] deadline_ms` plus one control period.

use aligndrive_config::runtime::{ReleasePolicy, SafeStopConfig};
use aligndrive_contracts::Validity;
use aligndrive_contracts::messages::ControlMode;

/// What control should do this step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// Follow the newest plan with the PID.
    FollowPlan,
    /// Follow the last valid trajectory with the PID (hold).
    FollowLastValid,
    /// Decelerate at this rate (m/s², negative); steer along the last valid path if any.
    Decelerate {
        /// Acceleration to command.
        accel: f32,
        /// Whether a last valid path exists to steer along (else steer straight).
        steer_along_last: bool,
    },
}

/// The decision of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// The mode to report.
    pub mode: ControlMode,
    /// What to do.
    pub action: Action,
    /// Reason bits of the inputs when degraded (0 in Nominal).
    pub reason: u32,
    /// Whether the vehicle-state feedback (rather than only the plan) is at fault.
    pub feedback_fault: bool,
    /// Set on the step that released a latched minimal-risk manoeuvre.
    pub released: bool,
}

/// The safe-stop state machine.
#[derive(Debug, Clone)]
pub struct SafeStop {
    hold_ns: u64,
    comfort: f32,
    emergency: f32,
    recover: u32,
    release_plans: u32,
    release: ReleasePolicy,
    release_requested: bool,
    standstill_speed: f32,
    mode: ControlMode,
    last_valid_ns: Option<u64>,
    consecutive_valid: u32,
    reason: u32,
    mode_since_ns: u64,
}

impl SafeStop {
    /// A state machine in `Init` (no valid plan yet).
    pub fn new(cfg: &SafeStopConfig) -> Self {
        Self {
            hold_ns: cfg.hold_ms * 1_000_000,
            comfort: cfg.comfort_decel,
            emergency: cfg.emergency_decel,
            recover: cfg.recover_valid_plans.max(1),
            release_plans: cfg.release_valid_plans.max(1),
            release: cfg.release,
            release_requested: false,
            standstill_speed: cfg.standstill_speed,
            mode: ControlMode::Init,
            last_valid_ns: None,
            consecutive_valid: 0,
            reason: 0,
            mode_since_ns: 0,
        }
    }

    /// The current mode.
    pub fn mode(&self) -> ControlMode {
        self.mode
    }

    /// When the current mode was entered (ns).
    pub fn mode_since_ns(&self) -> u64 {
        self.mode_since_ns
    }

    /// Whether the current mode is a latched minimal-risk manoeuvre.
    pub fn latched(&self) -> bool {
        matches!(
            self.mode,
            ControlMode::ComfortStop | ControlMode::EmergencyStop | ControlMode::Standstill
        )
    }

    /// An operator's release of a latched manoeuvre (policy `manual`): the manoeuvre ends
    /// once `release_valid_plans` consecutive valid plans have come as well. Returns whether
    /// a latched manoeuvre was there to release (a release outside one is ignored).
    pub fn request_release(&mut self) -> bool {
        self.release_requested = self.latched();
        self.release_requested
    }

    fn enter(&mut self, mode: ControlMode, now_ns: u64) {
        if self.mode != mode {
            self.mode = mode;
            self.mode_since_ns = now_ns;
        }
    }

    /// One step at `now_ns`. `plan` is the validity of the newest plan as of now (the input
    /// monitor's status); `feedback` that of the vehicle state; `fresh` says whether that
    /// plan arrived in this step (only fresh plans count towards recovery); `speed` is the
    /// vehicle's speed (the last accepted state's).
    pub fn step(
        &mut self,
        now_ns: u64,
        plan: Validity,
        feedback: Validity,
        fresh: bool,
        speed: f32,
    ) -> Decision {
        let inputs = Validity(plan.0 | feedback.0);
        let valid = inputs.is_valid();
        if valid && fresh {
            self.last_valid_ns = Some(now_ns);
            self.consecutive_valid = self.consecutive_valid.saturating_add(1);
        } else if !valid {
            self.consecutive_valid = 0;
            self.reason = inputs.0;
        }

        let latched = self.latched();
        let (need, allowed) = if latched {
            // The manoeuvre runs to standstill; only then may it be released.
            (
                self.release_plans,
                self.mode == ControlMode::Standstill
                    && (self.release == ReleasePolicy::Auto || self.release_requested),
            )
        } else {
            (self.recover, true)
        };
        let mut released = false;
        if self.mode != ControlMode::Nominal && self.consecutive_valid >= need && allowed {
            self.reason = 0;
            released = latched;
            self.release_requested = false;
            self.enter(ControlMode::Nominal, now_ns);
        }

        let have_path = self.last_valid_ns.is_some();
        let dead = inputs.has(Validity::PRODUCER_DEAD);
        let blind = !feedback.is_valid();
        match self.mode {
            ControlMode::Nominal if valid => {}
            ControlMode::Nominal | ControlMode::Hold if blind => {
                // No usable vehicle state: no hold on a frozen pose.
                if dead || !have_path {
                    self.enter(ControlMode::EmergencyStop, now_ns);
                } else {
                    self.enter(ControlMode::ComfortStop, now_ns);
                }
            }
            ControlMode::Nominal | ControlMode::Hold => {
                let held_for = self
                    .last_valid_ns
                    .map_or(u64::MAX, |t| now_ns.saturating_sub(t));
                if valid && self.mode == ControlMode::Hold {
                    // Valid plans again: keep following them while counting to recovery.
                } else if held_for <= self.hold_ns {
                    self.enter(ControlMode::Hold, now_ns);
                } else if dead || !have_path {
                    self.enter(ControlMode::EmergencyStop, now_ns);
                } else {
                    self.enter(ControlMode::ComfortStop, now_ns);
                }
            }
            ControlMode::ComfortStop if dead => self.enter(ControlMode::EmergencyStop, now_ns),
            ControlMode::ComfortStop | ControlMode::EmergencyStop => {
                // Standstill only on a speed the vehicle reported now, never on a frozen one.
                if !blind && speed <= self.standstill_speed {
                    self.enter(ControlMode::Standstill, now_ns);
                }
            }
            ControlMode::Init | ControlMode::Standstill => {}
        }

        let decel = |accel| Action::Decelerate {
            accel,
            steer_along_last: have_path,
        };
        let action = match self.mode {
            ControlMode::Nominal => Action::FollowPlan,
            ControlMode::Hold if valid && fresh => Action::FollowPlan,
            ControlMode::Hold => Action::FollowLastValid,
            ControlMode::ComfortStop => decel(self.comfort),
            ControlMode::EmergencyStop => decel(self.emergency),
            // Init with speed (a moving start without plans) stops like an emergency.
            ControlMode::Init | ControlMode::Standstill => decel(self.emergency),
        };
        Decision {
            mode: self.mode,
            action,
            reason: if self.mode == ControlMode::Nominal {
                0
            } else {
                self.reason
            },
            feedback_fault: blind,
            released,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const OK: Validity = Validity::VALID;
    const LATE: Validity = Validity(Validity::LATE);
    const DEAD: Validity = Validity(Validity::LATE | Validity::PRODUCER_DEAD);

    fn machine() -> SafeStop {
        SafeStop::new(&machine_cfg())
    }

    fn machine_cfg() -> SafeStopConfig {
        SafeStopConfig {
            hold_ms: 300,
            comfort_decel: -1.0,
            emergency_decel: -2.5,
            recover_valid_plans: 3,
            release_valid_plans: 4,
            release: ReleasePolicy::Auto,
            standstill_speed: 0.05,
        }
    }

    fn nominal(m: &mut SafeStop, t0: u64) -> u64 {
        let mut t = t0;
        for _ in 0..3 {
            m.step(t, OK, OK, true, 5.0);
            t += 100 * MS;
        }
        assert_eq!(m.mode(), ControlMode::Nominal);
        t
    }

    #[test]
    fn starts_in_init_and_needs_n_valid_plans() {
        let mut m = machine();
        let d = m.step(0, Validity(Validity::MISSING_INPUT), OK, false, 0.0);
        assert_eq!(d.mode, ControlMode::Init);
        assert!(matches!(d.action, Action::Decelerate { .. }));
        m.step(MS, OK, OK, true, 0.0);
        m.step(2 * MS, OK, OK, true, 0.0);
        assert_eq!(m.mode(), ControlMode::Init);
        assert_eq!(m.step(3 * MS, OK, OK, true, 0.0).action, Action::FollowPlan);
        assert_eq!(m.mode(), ControlMode::Nominal);
    }

    #[test]
    fn late_plan_holds_then_comfort_stop_then_standstill() {
        let mut m = machine();
        let t = nominal(&mut m, 0); // last valid at t - 100ms
        let d = m.step(t + 50 * MS, LATE, OK, false, 5.0);
        assert_eq!(
            (d.mode, d.action),
            (ControlMode::Hold, Action::FollowLastValid)
        );
        assert_eq!(d.reason, Validity::LATE);
        // Hold lasts hold_ms after the last valid plan arrived, not after entering hold.
        assert_eq!(
            m.step(t + 200 * MS, LATE, OK, false, 5.0).mode,
            ControlMode::Hold
        );
        let d = m.step(t + 250 * MS, LATE, OK, false, 5.0);
        assert_eq!(d.mode, ControlMode::ComfortStop);
        assert_eq!(
            d.action,
            Action::Decelerate {
                accel: -1.0,
                steer_along_last: true
            }
        );
        assert_eq!(
            m.step(t + 300 * MS, LATE, OK, false, 2.0).mode,
            ControlMode::ComfortStop
        );
        assert_eq!(
            m.step(t + 400 * MS, LATE, OK, false, 0.0).mode,
            ControlMode::Standstill
        );
    }

    #[test]
    fn dead_producer_escalates_to_emergency() {
        let mut m = machine();
        let t = nominal(&mut m, 0);
        assert_eq!(m.step(t, DEAD, OK, false, 5.0).mode, ControlMode::Hold);
        let d = m.step(t + 300 * MS, DEAD, OK, false, 5.0);
        assert_eq!(d.mode, ControlMode::EmergencyStop);
        assert!(matches!(d.action, Action::Decelerate { accel, .. } if accel == -2.5));
        // A comfort stop escalates when the producer turns out dead.
        let mut m = machine();
        let t = nominal(&mut m, 0);
        m.step(t + 400 * MS, LATE, OK, false, 5.0);
        assert_eq!(m.mode(), ControlMode::ComfortStop);
        assert_eq!(
            m.step(t + 500 * MS, DEAD, OK, false, 4.0).mode,
            ControlMode::EmergencyStop
        );
    }

    #[test]
    fn recovery_needs_consecutive_valid_plans() {
        let mut m = machine();
        let t = nominal(&mut m, 0);
        m.step(t + 400 * MS, LATE, OK, false, 5.0);
        assert_eq!(m.mode(), ControlMode::ComfortStop);
        m.step(t + 500 * MS, OK, OK, true, 4.0);
        m.step(t + 600 * MS, OK, OK, true, 4.0);
        // An invalid plan in between resets the count.
        m.step(t + 650 * MS, Validity(Validity::STALE), OK, true, 4.0);
        m.step(t + 700 * MS, OK, OK, true, 4.0);
        m.step(t + 800 * MS, OK, OK, true, 4.0);
        m.step(t + 900 * MS, OK, OK, true, 4.0);
        assert_eq!(m.mode(), ControlMode::ComfortStop);
        // Enough valid plans, but still moving: the manoeuvre goes on to standstill.
        let d = m.step(t + 1000 * MS, OK, OK, true, 4.0);
        assert_eq!(d.mode, ControlMode::ComfortStop);
        assert_eq!(
            m.step(t + 1100 * MS, OK, OK, true, 0.0).mode,
            ControlMode::Standstill
        );
        let d = m.step(t + 1200 * MS, OK, OK, true, 0.0);
        assert_eq!(
            (d.mode, d.action, d.reason, d.released),
            (ControlMode::Nominal, Action::FollowPlan, 0, true)
        );
    }

    #[test]
    fn a_manual_release_policy_needs_the_operator() {
        let mut m = SafeStop::new(&SafeStopConfig {
            release: ReleasePolicy::Manual,
            ..machine_cfg()
        });
        let t = nominal(&mut m, 0);
        // A release outside a manoeuvre is ignored.
        assert!(!m.request_release());
        m.step(t + 400 * MS, LATE, OK, false, 5.0);
        assert_eq!(m.mode(), ControlMode::ComfortStop);
        for k in 0..20 {
            m.step(t + (500 + 100 * k) * MS, OK, OK, true, 0.0);
        }
        assert_eq!(
            m.mode(),
            ControlMode::Standstill,
            "released without the operator"
        );
        assert!(m.request_release());
        let d = m.step(t + 2600 * MS, OK, OK, true, 0.0);
        assert!(d.released && d.mode == ControlMode::Nominal);
        // The release is used up: the next manoeuvre latches again.
        m.step(t + 3100 * MS, LATE, OK, false, 5.0);
        for k in 0..10 {
            m.step(t + (3200 + 100 * k) * MS, OK, OK, true, 0.0);
        }
        assert!(m.latched());
    }

    #[test]
    fn a_bad_vehicle_state_starts_the_mrm_at_once() {
        const BAD: Validity = Validity(Validity::NON_FINITE);
        const SILENT: Validity = Validity(Validity::LATE);
        const GONE: Validity = Validity(Validity::LATE | Validity::PRODUCER_DEAD);
        for (fb, mode) in [
            (BAD, ControlMode::ComfortStop),
            (SILENT, ControlMode::ComfortStop),
            (GONE, ControlMode::EmergencyStop),
        ] {
            let mut m = machine();
            let t = nominal(&mut m, 0);
            // Valid plans keep coming, but the feedback is bad: the MRM starts on this very
            // step (no hold), and the reason names the feedback's fault.
            let d = m.step(t, OK, fb, true, 5.0);
            assert_eq!(d.mode, mode, "{}", fb.describe());
            assert!(matches!(d.action, Action::Decelerate { .. }));
            assert_eq!(d.reason, fb.0);
            // A frozen speed of zero is no standstill while the feedback is bad.
            assert_eq!(m.step(t + 50 * MS, OK, fb, true, 0.0).mode, mode);
            // Good feedback and valid plans again: the latched MRM's release (4 plans).
            for k in 0..3 {
                m.step(t + (100 + 100 * k) * MS, OK, OK, true, 0.0);
            }
            assert_ne!(m.mode(), ControlMode::Nominal, "released before the count");
            let d = m.step(t + 400 * MS, OK, OK, true, 0.0);
            assert!(d.released && d.mode == ControlMode::Nominal);
        }
        // Bad feedback during a hold ends the hold.
        let mut m = machine();
        let t = nominal(&mut m, 0);
        assert_eq!(m.step(t, LATE, OK, false, 5.0).mode, ControlMode::Hold);
        assert_eq!(
            m.step(t + 10 * MS, LATE, BAD, false, 5.0).mode,
            ControlMode::ComfortStop
        );
    }

    #[test]
    fn valid_plans_during_hold_keep_it_from_stopping() {
        let mut m = machine();
        let t = nominal(&mut m, 0);
        m.step(t, LATE, OK, false, 5.0);
        for k in 1..=2 {
            let d = m.step(t + k * 100 * MS, OK, OK, true, 5.0);
            assert_eq!((d.mode, d.action), (ControlMode::Hold, Action::FollowPlan));
        }
        assert_eq!(
            m.step(t + 300 * MS, OK, OK, true, 5.0).mode,
            ControlMode::Nominal
        );
    }
}
