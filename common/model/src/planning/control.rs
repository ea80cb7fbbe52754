//! HiP-AD's two PID controllers (spec §13, gains in `[planning.pid]`): steering towards an aim
//! point on the chosen drive path, speed from the chosen longitudinal displacements.
//!
//! - `PID.step(e)`: a window of `n` errors pre-filled with zeros; `u = KP·e + KI·mean(window) +
//!   KD·(e[-1] − e[-2])`.
//! - Aim point: `aim_dist = speed · aim_time`; over consecutive waypoint pairs `(w_i, w_{i+1})`
//!   the aim is the `w_i` whose pair midpoint norm is closest to `aim_dist` (first one on ties).
//!   `angle = deg(π/2 − atan2(y, x)) / 90` (lidar frame: x right, y forward, so right is
//!   positive); `steer = clip(PID_turn(angle), ±1)`.
//! - `desired = mean_{t<speed_steps} (s_{t+1} − s_t) / waypoint_dt`;
//!   `brake = desired < brake_speed || desired <= 0 || speed / desired > brake_ratio`
//!   (short-circuit, so no division by zero); `throttle = clip(PID_speed(clip(desired − speed,
//!   0, clip_delta)), 0, max_throttle)`, 0 when braking; then the agent's post-processing
//!   (brake < 0.05 → 0; throttle > brake → brake = 0).
//! - Non-finite input (speed, a displacement or a waypoint) gives full brake, zero throttle and
//!   zero steer, and leaves both PID windows untouched; the output is never NaN.

use std::collections::VecDeque;

use aligndrive_config::planning::PidConfig;

/// Throttle, brake and steer for the vehicle (CARLA convention: steer > 0 turns right).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ControlCommand {
    /// Throttle in `[0, max_throttle]`.
    pub throttle: f32,
    /// Brake in `[0, 1]` (0 or 1 with HiP-AD's rule).
    pub brake: f32,
    /// Steering in `[-1, 1]`.
    pub steer: f32,
    /// The desired speed (m/s) the step derived from the displacements (diagnostics).
    pub desired_speed: f32,
}

impl ControlCommand {
    /// Full brake, no throttle, straight wheels.
    pub const FULL_BRAKE: Self = Self {
        throttle: 0.0,
        brake: 1.0,
        steer: 0.0,
        desired_speed: 0.0,
    };
}

/// One PID loop with HiP-AD's zero-prefilled error window.
#[derive(Clone, Debug)]
struct PidLoop {
    kp: f32,
    ki: f32,
    kd: f32,
    window: VecDeque<f32>,
    n: usize,
}

impl PidLoop {
    fn new(kp: f32, ki: f32, kd: f32, n: usize) -> Self {
        let n = n.max(2);
        let mut window = VecDeque::with_capacity(n + 1);
        window.extend(std::iter::repeat_n(0.0, n));
        Self {
            kp,
            ki,
            kd,
            window,
            n,
        }
    }

    fn reset(&mut self) {
        self.window.iter_mut().for_each(|e| *e = 0.0);
    }

    fn step(&mut self, e: f32) -> f32 {
        if self.window.len() == self.n {
            self.window.pop_front();
        }
        self.window.push_back(e);
        let integral = self.window.iter().sum::<f32>() / self.window.len() as f32;
        let len = self.window.len();
        let derivative = self.window[len - 1] - self.window[len - 2];
        self.kp * e + self.ki * integral + self.kd * derivative
    }
}

/// The steering and speed PID controllers (HiP-AD's `PIDController.control_pid`).
#[derive(Clone, Debug)]
pub struct PidController {
    cfg: PidConfig,
    turn: PidLoop,
    speed: PidLoop,
}

impl PidController {
    /// Builds both loops with zero-filled windows from `[planning.pid]`.
    pub fn new(cfg: &PidConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            turn: PidLoop::new(cfg.turn_kp, cfg.turn_ki, cfg.turn_kd, cfg.turn_n),
            speed: PidLoop::new(cfg.speed_kp, cfg.speed_ki, cfg.speed_kd, cfg.speed_n),
        }
    }

    /// Clears both error windows (e.g. after a safe stop or a route reset).
    pub fn reset(&mut self) {
        self.turn.reset();
        self.speed.reset();
    }

    /// One control step.
    ///
    /// `displacements`: the chosen longitudinal profile `s_0..s_T` (m along the path, at
    /// `waypoint_dt` steps); `path`: the chosen drive path's waypoints `[x0, y0, x1, y1, …]`
    /// (lidar frame, without the origin); `speed`: the current ego speed (m/s). Allocates
    /// nothing.
    pub fn step(&mut self, displacements: &[f32], path: &[f32], speed: f32) -> ControlCommand {
        let _span = tracing::trace_span!("pid").entered();
        let c = &self.cfg;
        let k = c.speed_steps.min(displacements.len().saturating_sub(1));
        let finite = speed.is_finite()
            && displacements.iter().all(|v| v.is_finite())
            && path.iter().all(|v| v.is_finite());
        if !finite || k == 0 || path.len() < 2 {
            return ControlCommand::FULL_BRAKE;
        }
        let desired = (0..k)
            .map(|t| (displacements[t + 1] - displacements[t]) / c.waypoint_dt)
            .sum::<f32>()
            / k as f32;
        let aim_dist = speed * c.aim_time;
        let mut best = 1e5f32;
        let mut aim = [path[0], path[1]];
        let n = path.len() / 2;
        for i in 0..n.saturating_sub(1) {
            let mx = (path[2 * i + 2] + path[2 * i]) / 2.0;
            let my = (path[2 * i + 3] + path[2 * i + 1]) / 2.0;
            let norm = (mx * mx + my * my).sqrt();
            if (aim_dist - best).abs() > (aim_dist - norm).abs() {
                aim = [path[2 * i], path[2 * i + 1]];
                best = norm;
            }
        }
        let angle = (std::f32::consts::FRAC_PI_2 - aim[1].atan2(aim[0])).to_degrees() / 90.0;
        let steer = self.turn.step(angle).clamp(-1.0, 1.0);
        let brake = desired < c.brake_speed || desired <= 0.0 || speed / desired > c.brake_ratio;
        let delta = (desired - speed).clamp(0.0, c.clip_delta);
        let mut throttle = self.speed.step(delta).clamp(0.0, c.max_throttle);
        if brake {
            throttle = 0.0;
        }
        let mut brake_v = if brake { 1.0 } else { 0.0 };
        if brake_v < 0.05 {
            brake_v = 0.0;
        }
        if throttle > brake_v {
            brake_v = 0.0;
        }
        let out = ControlCommand {
            throttle,
            brake: brake_v,
            steer,
            desired_speed: desired,
        };
        if out.throttle.is_finite() && out.steer.is_finite() {
            out
        } else {
            ControlCommand::FULL_BRAKE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight_path() -> Vec<f32> {
        (1..=15).flat_map(|i| [0.0, 2.0 * i as f32]).collect()
    }

    fn profile(v: f32) -> Vec<f32> {
        (0..16).map(|t| v * 0.2 * t as f32).collect()
    }

    #[test]
    fn step_response_accelerates_and_integrates() {
        let cfg = PidConfig::default();
        let mut pid = PidController::new(&cfg);
        // desired 5 m/s, standing still: error clipped to 0.25
        let c1 = pid.step(&profile(5.0), &straight_path(), 0.0);
        // u = 5·0.25 + 0.5·mean([0×9, 0.25]) + 1·(0.25 − 0) = 1.25 + 0.0125 + 0.25 → clip 0.75
        assert!((c1.desired_speed - 5.0).abs() < 1e-5);
        assert_eq!((c1.throttle, c1.brake), (0.75, 0.0));
        assert!(c1.steer.abs() < 1e-6);
        // close to the desired speed: small error, derivative negative
        let c2 = pid.step(&profile(5.0), &straight_path(), 4.9);
        // e = 0.1: u = 0.5 + 0.5·(0.35/10) + 1·(0.1 − 0.25) = 0.3675
        assert!((c2.throttle - 0.3675).abs() < 1e-5, "{c2:?}");
    }

    #[test]
    fn braking_when_too_fast_and_stopped_when_desired_is_zero() {
        let cfg = PidConfig::default();
        let mut pid = PidController::new(&cfg);
        // 6 m/s against a 5 m/s plan: 6/5 = 1.2 > 1.1 → brake
        let c = pid.step(&profile(5.0), &straight_path(), 6.0);
        assert_eq!((c.throttle, c.brake), (0.0, 1.0));
        // a stop plan (all-collide → zero displacement): brake without dividing by zero
        let c = pid.step(&[0.0; 16], &straight_path(), 3.0);
        assert_eq!((c.throttle, c.brake), (0.0, 1.0));
        let c = pid.step(&[0.0; 16], &straight_path(), 0.0);
        assert_eq!((c.throttle, c.brake), (0.0, 1.0));
        assert!(c.steer.is_finite());
    }

    #[test]
    fn steer_towards_the_aim_point_and_nan_safety() {
        let cfg = PidConfig::default();
        let mut pid = PidController::new(&cfg);
        // a path bending right (x > 0): aim at ~4 m → positive steer
        let path: Vec<f32> = (1..=15)
            .flat_map(|i| [0.1 * (i * i) as f32, 2.0 * i as f32])
            .collect();
        let c = pid.step(&profile(4.0), &path, 4.0);
        // aim_dist 4: pair (w1, w2) midpoint norm ≈ 3.0, pair (w2, w3) ≈ 5.0 → (w1,w2) first wins
        // aim = w1 = (0.1, 2): angle = deg(π/2 − atan2(2, 0.1))/90
        let angle = (std::f32::consts::FRAC_PI_2 - 2.0f32.atan2(0.1)).to_degrees() / 90.0;
        // u = 1·angle + 0.75·angle/10
        assert!((c.steer - (angle + 0.075 * angle)).abs() < 1e-5, "{c:?}");
        assert!(c.steer > 0.0);
        let before = pid.clone();
        let c = pid.step(&profile(4.0), &path, f32::NAN);
        assert_eq!(c, ControlCommand::FULL_BRAKE);
        let mut bad = profile(4.0);
        bad[3] = f32::INFINITY;
        assert_eq!(pid.step(&bad, &path, 4.0), ControlCommand::FULL_BRAKE);
        assert_eq!(pid.turn.window, before.turn.window);
        pid.reset();
        assert!(pid.speed.window.iter().all(|&e| e == 0.0));
    }
}
