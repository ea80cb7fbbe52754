//! The simulated vehicle: a kinematic bicycle (rear-axle reference) driven by the command's
//! acceleration and steering.

use aligndrive_config::runtime::VehicleConfig;
use aligndrive_contracts::messages::{ControlCommand, VehicleState};

/// Kinematic bicycle state and parameters.
#[derive(Debug, Clone)]
pub struct Bicycle {
    cfg: VehicleConfig,
    state: VehicleState,
}

impl Bicycle {
    /// A vehicle at the origin heading +x at the configured initial speed.
    pub fn new(cfg: &VehicleConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            state: VehicleState {
                speed: cfg.initial_speed,
                standstill: u32::from(cfg.initial_speed <= 0.0),
                ..VehicleState::default()
            },
        }
    }

    /// The current state.
    pub fn state(&self) -> &VehicleState {
        &self.state
    }

    /// Integrates `dt` seconds under `cmd` (`None`: no valid command, brake fully).
    /// Steering is CARLA's convention: positive steers right, which lowers the yaw.
    pub fn step(&mut self, cmd: Option<&ControlCommand>, dt: f32) {
        let (accel, steer) = match cmd {
            Some(c) if c.accel.is_finite() && c.steer.is_finite() => (
                c.accel.clamp(-self.cfg.max_brake, self.cfg.max_accel),
                c.steer.clamp(-1.0, 1.0),
            ),
            _ => (-self.cfg.max_brake, 0.0),
        };
        let s = &mut self.state;
        let delta = -steer * self.cfg.max_steer_angle;
        let v0 = s.speed;
        let v1 = (v0 + accel * dt).clamp(0.0, self.cfg.max_speed);
        let v = 0.5 * (v0 + v1);
        let yaw_rate = v / self.cfg.wheelbase * delta.tan();
        s.x += v * s.yaw.cos() * dt;
        s.y += v * s.yaw.sin() * dt;
        s.yaw = wrap_angle(s.yaw + yaw_rate * dt);
        s.speed = v1;
        s.accel = if dt > 0.0 { (v1 - v0) / dt } else { 0.0 };
        s.steer_angle = delta;
        s.yaw_rate = yaw_rate;
        s.odometer += f64::from(v * dt);
        s.standstill = u32::from(v1 <= 1e-3);
        if let Some(c) = cmd {
            s.command_frame_id = c.plan_frame_id;
            s.command_mode = c.mode;
        }
    }
}

/// Wraps an angle into (-π, π].
pub fn wrap_angle(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    let mut a = a % t;
    if a > std::f32::consts::PI {
        a -= t;
    } else if a <= -std::f32::consts::PI {
        a += t;
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accelerates_straight_and_brakes_to_standstill() {
        let mut b = Bicycle::new(&VehicleConfig::default());
        let go = ControlCommand {
            accel: 2.0,
            ..ControlCommand::default()
        };
        for _ in 0..100 {
            b.step(Some(&go), 0.01);
        }
        assert!((b.state().speed - 2.0).abs() < 1e-3);
        assert!((b.state().x - 1.0).abs() < 1e-2 && b.state().y.abs() < 1e-6);
        let stop = ControlCommand {
            accel: -1.0,
            ..ControlCommand::default()
        };
        for _ in 0..300 {
            b.step(Some(&stop), 0.01);
        }
        assert_eq!(b.state().speed, 0.0);
        assert_eq!(b.state().standstill, 1);
        // Speed never goes negative and NaN commands brake.
        b.step(
            Some(&ControlCommand {
                accel: f32::NAN,
                ..go
            }),
            0.1,
        );
        assert_eq!(b.state().speed, 0.0);
    }

    #[test]
    fn positive_steer_turns_right() {
        let mut b = Bicycle::new(&VehicleConfig {
            initial_speed: 5.0,
            ..VehicleConfig::default()
        });
        let right = ControlCommand {
            steer: 0.5,
            ..ControlCommand::default()
        };
        for _ in 0..50 {
            b.step(Some(&right), 0.02);
        }
        assert!(b.state().yaw < 0.0 && b.state().y < 0.0);
        assert!((wrap_angle(4.0) - (4.0 - std::f32::consts::TAU)).abs() < 1e-6);
    }
}
