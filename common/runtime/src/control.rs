//! The control law's seam and its output guard.
//!
//! The controller itself is the model's (`aligndrive_model::control`: the official agent's
//! `control_2m5hz` PID with its creep state machine); the runtime only needs a [`ControlLaw`]
//! to close the loop, and the guard that keeps every command finite and in range.

use aligndrive_config::runtime::VehicleConfig;
use aligndrive_contracts::messages::ControlCommand;

/// Output of one controller step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PidOutput {
    /// Throttle in [0, 1].
    pub throttle: f32,
    /// Brake in [0, 1].
    pub brake: f32,
    /// Steering in [-1, 1], positive right.
    pub steer: f32,
    /// The desired speed the step derived (m/s).
    pub desired_speed: f32,
}

/// The selected plan as the controller reads it: the official selection's final 5 Hz
/// waypoints and the fastest passing candidate (the creep trajectory), both re-expressed in the
/// ego frame at control time, the command and the light state of the frame.
#[derive(Debug, Clone, Copy)]
pub struct PlanView<'a> {
    /// Absolute waypoints `[steps, 2]` (lidar frame: x right, y forward), t = 0.2 s first.
    pub waypoints: &'a [f32],
    /// The fastest candidate above the rule threshold, same frame `[steps, 2]`.
    pub fastest_waypoints: &'a [f32],
    /// The official command index 0..=5.
    pub command: u8,
    /// Traffic light state 0..=3 (1 = red).
    pub light_state: u8,
}

/// The seam between the safe stop and the model's controller (the official agent's PID with
/// its creep state machine): one step per fresh valid plan.
pub trait ControlLaw {
    /// Throttle, brake and steer for `plan` at ego `speed` (m/s); an `Err` (non-finite or
    /// out-of-range input) is never turned into a command: the caller brakes.
    fn step(&mut self, plan: &PlanView<'_>, speed: f32) -> Result<PidOutput, String>;
    /// Forgets the controller's state (windows, creep).
    fn reset(&mut self);
}

/// The command for a controller output: throttle and brake become the acceleration request.
pub fn command_from(out: PidOutput, veh: &VehicleConfig) -> ControlCommand {
    ControlCommand {
        steer: out.steer,
        throttle: out.throttle,
        brake: out.brake,
        accel: out.throttle * veh.max_accel - out.brake * veh.max_brake,
        target_speed: out.desired_speed,
        ..ControlCommand::default()
    }
}

/// A safe-stop command: decelerate at `accel` (negative) with the given steering.
pub fn decelerate(accel: f32, steer: f32, veh: &VehicleConfig) -> ControlCommand {
    ControlCommand {
        steer,
        throttle: 0.0,
        brake: (-accel / veh.max_brake).clamp(0.0, 1.0),
        accel,
        target_speed: 0.0,
        ..ControlCommand::default()
    }
}

/// The output guard: any non-finite field turns the command into a full stop request; every
/// field is clamped to the vehicle's range. Returns true when something had to be fixed.
pub fn sanitize(cmd: &mut ControlCommand, veh: &VehicleConfig, fallback_decel: f32) -> bool {
    let finite = [
        cmd.steer,
        cmd.throttle,
        cmd.brake,
        cmd.accel,
        cmd.target_speed,
    ]
    .iter()
    .all(|x| x.is_finite());
    let mut fixed = false;
    if !finite {
        *cmd = ControlCommand {
            steer: 0.0,
            throttle: 0.0,
            brake: (-fallback_decel / veh.max_brake).clamp(0.0, 1.0),
            accel: fallback_decel,
            target_speed: 0.0,
            ..*cmd
        };
        fixed = true;
    }
    let clamp = |x: &mut f32, lo: f32, hi: f32, fixed: &mut bool| {
        let c = x.clamp(lo, hi);
        if c != *x {
            *x = c;
            *fixed = true;
        }
    };
    clamp(&mut cmd.steer, -1.0, 1.0, &mut fixed);
    clamp(&mut cmd.throttle, 0.0, 1.0, &mut fixed);
    clamp(&mut cmd.brake, 0.0, 1.0, &mut fixed);
    clamp(&mut cmd.accel, -veh.max_brake, veh.max_accel, &mut fixed);
    clamp(&mut cmd.target_speed, 0.0, veh.max_speed, &mut fixed);
    fixed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_map_throttle_and_brake_to_acceleration() {
        let veh = VehicleConfig::default();
        let c = command_from(
            PidOutput {
                throttle: 0.5,
                brake: 0.0,
                steer: 0.1,
                desired_speed: 3.0,
            },
            &veh,
        );
        assert_eq!((c.accel, c.steer, c.target_speed), (1.5, 0.1, 3.0));
        let d = decelerate(-1.0, 0.2, &veh);
        assert_eq!((d.accel, d.throttle, d.brake), (-1.0, 0.0, 1.0 / 8.0));
    }

    #[test]
    fn guard_removes_nan_and_clamps() {
        let veh = VehicleConfig::default();
        let mut cmd = ControlCommand {
            steer: f32::NAN,
            ..ControlCommand::default()
        };
        assert!(sanitize(&mut cmd, &veh, -2.5));
        assert_eq!((cmd.steer, cmd.accel), (0.0, -2.5));
        let mut cmd = ControlCommand {
            steer: 3.0,
            accel: -100.0,
            ..ControlCommand::default()
        };
        assert!(sanitize(&mut cmd, &veh, -2.5));
        assert_eq!((cmd.steer, cmd.accel), (1.0, -veh.max_brake));
        let mut ok = ControlCommand::default();
        assert!(!sanitize(&mut ok, &veh, -2.5));
    }
}
