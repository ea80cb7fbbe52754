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
//! * From any degraded mode, `recover_valid_plans` consecutive valid plans return to Nominal.

use aligndrive_config::runtime::SafeStopConfig;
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
    /// Reason bits of the plan when degraded (0 in Nominal).
    pub reason: u32,
}

/// The safe-stop state machine.
#[derive(Debug, Clone)]
pub struct SafeStop {
    hold_ns: u64,
    comfort: f32,
    emergency: f32,
    recover: u32,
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

    fn enter(&mut self, mode: ControlMode, now_ns: u64) {
        if self.mode != mode {
            self.mode = mode;
            self.mode_since_ns = now_ns;
        }
    }

    /// One step at `now_ns`. `plan` is the validity of the newest plan as of now (the input
    /// monitor's status); `fresh` says whether that plan arrived in this step (only fresh
    /// plans count towards recovery); `speed` is the vehicle's speed.
    pub fn step(&mut self, now_ns: u64, plan: Validity, fresh: bool, speed: f32) -> Decision {
        let valid = plan.is_valid();
        if valid && fresh {
            self.last_valid_ns = Some(now_ns);
            self.consecutive_valid = self.consecutive_valid.saturating_add(1);
        } else if !valid {
            self.consecutive_valid = 0;
            self.reason = plan.0;
        }

        if self.mode != ControlMode::Nominal && self.consecutive_valid >= self.recover {
            self.reason = 0;
            self.enter(ControlMode::Nominal, now_ns);
        }

        let have_path = self.last_valid_ns.is_some();
        let dead = plan.has(Validity::PRODUCER_DEAD);
        match self.mode {
            ControlMode::Nominal if valid => {}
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
                if speed <= self.standstill_speed {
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
        SafeStop::new(&SafeStopConfig {
            hold_ms: 300,
            comfort_decel: -1.0,
            emergency_decel: -2.5,
            recover_valid_plans: 3,
            standstill_speed: 0.05,
        })
    }

    fn nominal(m: &mut SafeStop, t0: u64) -> u64 {
        let mut t = t0;
        for _ in 0..3 {
            m.step(t, OK, true, 5.0);
            t += 100 * MS;
        }
        assert_eq!(m.mode(), ControlMode::Nominal);
        t
    }

    #[test]
    fn starts_in_init_and_needs_n_valid_plans() {
        let mut m = machine();
        let d = m.step(0, Validity(Validity::MISSING_INPUT), false, 0.0);
        assert_eq!(d.mode, ControlMode::Init);
        assert!(matches!(d.action, Action::Decelerate { .. }));
        m.step(MS, OK, true, 0.0);
        m.step(2 * MS, OK, true, 0.0);
        assert_eq!(m.mode(), ControlMode::Init);
        assert_eq!(m.step(3 * MS, OK, true, 0.0).action, Action::FollowPlan);
        assert_eq!(m.mode(), ControlMode::Nominal);
    }

    #[test]
    fn late_plan_holds_then_comfort_stop_then_standstill() {
        let mut m = machine();
        let t = nominal(&mut m, 0); // last valid at t - 100ms
        let d = m.step(t + 50 * MS, LATE, false, 5.0);
        assert_eq!(
            (d.mode, d.action),
            (ControlMode::Hold, Action::FollowLastValid)
        );
        assert_eq!(d.reason, Validity::LATE);
        // Hold lasts hold_ms after the last valid plan arrived, not after entering hold.
        assert_eq!(
            m.step(t + 200 * MS, LATE, false, 5.0).mode,
            ControlMode::Hold
        );
        let d = m.step(t + 250 * MS, LATE, false, 5.0);
        assert_eq!(d.mode, ControlMode::ComfortStop);
        assert_eq!(
            d.action,
            Action::Decelerate {
                accel: -1.0,
                steer_along_last: true
            }
        );
        assert_eq!(
            m.step(t + 300 * MS, LATE, false, 2.0).mode,
            ControlMode::ComfortStop
        );
        assert_eq!(
            m.step(t + 400 * MS, LATE, false, 0.0).mode,
            ControlMode::Standstill
        );
    }

    #[test]
    fn dead_producer_escalates_to_emergency() {
        let mut m = machine();
        let t = nominal(&mut m, 0);
        assert_eq!(m.step(t, DEAD, false, 5.0).mode, ControlMode::Hold);
        let d = m.step(t + 300 * MS, DEAD, false, 5.0);
        assert_eq!(d.mode, ControlMode::EmergencyStop);
        assert!(matches!(d.action, Action::Decelerate { accel, .. } if accel == -2.5));
        // A comfort stop escalates when the producer turns out dead.
        let mut m = machine();
        let t = nominal(&mut m, 0);
        m.step(t + 400 * MS, LATE, false, 5.0);
        assert_eq!(m.mode(), ControlMode::ComfortStop);
        assert_eq!(
            m.step(t + 500 * MS, DEAD, false, 4.0).mode,
            ControlMode::EmergencyStop
        );
    }

    #[test]
    fn recovery_needs_consecutive_valid_plans() {
        let mut m = machine();
        let t = nominal(&mut m, 0);
        m.step(t + 400 * MS, LATE, false, 5.0);
        assert_eq!(m.mode(), ControlMode::ComfortStop);
        m.step(t + 500 * MS, OK, true, 4.0);
        m.step(t + 600 * MS, OK, true, 4.0);
        // An invalid plan in between resets the count.
        m.step(t + 650 * MS, Validity(Validity::STALE), true, 4.0);
        m.step(t + 700 * MS, OK, true, 4.0);
        m.step(t + 800 * MS, OK, true, 4.0);
        assert_eq!(m.mode(), ControlMode::ComfortStop);
        let d = m.step(t + 900 * MS, OK, true, 4.0);
        assert_eq!(
            (d.mode, d.action, d.reason),
            (ControlMode::Nominal, Action::FollowPlan, 0)
        );
    }

    #[test]
    fn valid_plans_during_hold_keep_it_from_stopping() {
        let mut m = machine();
        let t = nominal(&mut m, 0);
        m.step(t, LATE, false, 5.0);
        for k in 1..=2 {
            let d = m.step(t + k * 100 * MS, OK, true, 5.0);
            assert_eq!((d.mode, d.action), (ControlMode::Hold, Action::FollowPlan));
        }
        assert_eq!(
            m.step(t + 300 * MS, OK, true, 5.0).mode,
            ControlMode::Nominal
        );
    }
}
