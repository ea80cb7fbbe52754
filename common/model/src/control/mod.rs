//! The official agent's controller with `control_2m5hz`
//! (`official:leaderboard/team_code/pid_controller.py PIDController.control_pid / set_stuck`,
//! `official:leaderboard/pid/control_2m5hz.json`, `official:leaderboard/team_code/
//! aligndrive_b2d_agent.py AlignDriveAgent.run_step`), plus the sensor-side [`navigation`].
//!
//! Per frame ([`Controller::step`]):
//! 1. creep state machine ([`creep::CreepState`]); while creeping the trajectory is the
//!    selection's `fastest_threshold` one and the speed range is the stuck one;
//! 2. the first `valid_waypoints` (6) of the absolute 5 Hz trajectory;
//! 3. steer: aim at waypoint `aim_waypoint` (0; `aim_waypoint_change_lane` = 4 for
//!    CHANGE_LANE_LEFT), angle `deg(π/2 − atan2(y, x)) / 90`, 0 when both |x|, |y| < 0.01 or
//!    y < 0; the turn window resets on a sign change of the angle; gains per command (RIGHT:
//!    1.8/0.2, CHANGE_LANE_LEFT: 3.0/0.2, else 3.0/0); clipped to ±`max_steer`;
//! 4. desired speed = mean over the pairs (i, i+1) of `speed_pairs` ([0, 1]; stuck: [0..4])
//!    of `‖w[i+1] − w[i]‖` × 5 Hz, clamped to [0, 10];
//! 5. brake when desired < 0.4 or speed/desired > 1.1, or speed ≥ 10; throttle =
//!    speed PID (5/0.2/1.0, n 40) on clip(desired − speed, 0, 5), clipped to [0, 8], 0 when
//!    braking;
//! 6. post rules: brake < 0.05 → 0, throttle > brake → brake 0, brake clipped to [0, 1];
//!    the vehicle receives throttle clamped to [0, 1] (CARLA clamps the official 0..8).
//!
//! The official creep line `throttle = 0.5` is overwritten by the PID throttle on the next
//! line, so it has no effect (not reproduced as a rule; documented).
//!
//! The two official state defects, reproduced when `[control] official_state_bugs = true`
//! (default) and fixed otherwise: the turn window reset aliases the spare deque (only the
//! first reset clears; [`pid::Pid::reset_window`]), and `set_stuck(False)` assigns the speed
//! range to itself, so after the first creep the stuck range [0..4] stays for the rest of the
//! drive (fixed: the normal range returns when the creep ends).

pub mod creep;
pub mod navigation;
pub mod pid;

use aligndrive_config::ControlConfig;

use creep::CreepState;
use navigation::{CHANGE_LANE_LEFT, RIGHT};
use pid::Pid;

/// One frame's inputs of the controller.
#[derive(Debug, Clone, Copy)]
pub struct ControlInputs<'a> {
    /// Selected final waypoints, absolute 5 Hz, `[steps, 2]` (selection `waypoints`).
    pub waypoints: &'a [f32],
    /// The fastest passing candidate, absolute `[steps, 2]` (selection `fastest_waypoints`).
    pub fastest_waypoints: &'a [f32],
    /// Ego speed (m/s).
    pub speed: f32,
    /// Command 0..=5 after extension/refinement (`nav.command`).
    pub command: u8,
    /// Traffic light state 0..=3 of this frame (longitudinal `light_state`).
    pub light_state: u8,
}

/// The vehicle command and what produced it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    /// Steer in [−max_steer, max_steer].
    pub steer: f32,
    /// Throttle as the vehicle receives it, [0, 1].
    pub throttle: f32,
    /// Brake, 0 or 1.
    pub brake: f32,
    /// The PID throttle before the vehicle's clamp ([0, max_throttle]).
    pub throttle_pid: f64,
    /// Desired speed (m/s).
    pub desired_speed: f64,
    /// Steering angle error fed to the turn PID.
    pub angle: f64,
    /// Speed error fed to the speed PID.
    pub delta: f64,
    /// This frame creeps; feed it to the next frame's selection as `is_stuck`.
    pub is_stuck: bool,
    /// The controller followed the fastest passing candidate (creep).
    pub used_fastest: bool,
    /// The stuck speed range was in use.
    pub stuck_range: bool,
    /// The turn window was reset this frame (angle sign change).
    pub window_reset: bool,
    /// Stuck counter after this frame.
    pub stuck_counter: u32,
    /// Creep frame after this frame (0 = none).
    pub creep_frame: u32,
}

/// Bad controller input; the caller keeps its safe stop.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum ControlError {
    /// A trajectory has the wrong length.
    #[error(
        "control input `{name}` has {got} values; expected an even count of at least {need} \
         ({valid} waypoints × 2)"
    )]
    Shape {
        /// Which input.
        name: &'static str,
        /// Its length.
        got: usize,
        /// Minimum length.
        need: usize,
        /// `valid_waypoints`.
        valid: usize,
    },
    /// A value is NaN or infinite.
    #[error("control input `{0}` is not finite; the upstream stage emitted garbage")]
    NonFinite(&'static str),
    /// The configuration breaks a rule.
    #[error("[control] is invalid: {0}")]
    Config(String),
    /// Command or light state out of range.
    #[error("control input `{name}` = {value} is out of range 0..={max}")]
    Range {
        /// Which input.
        name: &'static str,
        /// The value.
        value: u8,
        /// Largest valid value.
        max: u8,
    },
}

/// The agent-side controller: two PIDs, the creep state and the stuck speed range.
#[derive(Debug, Clone)]
pub struct Controller {
    cfg: ControlConfig,
    turn: Pid,
    speed: Pid,
    prev_angle: f64,
    creep: CreepState,
    stuck_range: bool,
    w: Vec<[f64; 2]>,
}

impl Controller {
    /// A controller with fresh state; refuses a `[control]` that breaks its rules.
    pub fn new(cfg: &ControlConfig) -> Result<Self, ControlError> {
        if let Some((key, msg)) = cfg.problems().into_iter().next() {
            return Err(ControlError::Config(format!("{key}: {msg}")));
        }
        let bugs = cfg.official_state_bugs;
        Ok(Self {
            cfg: cfg.clone(),
            turn: Pid::new(cfg.turn_kp, cfg.turn_ki, cfg.turn_kd, cfg.turn_n, bugs),
            speed: Pid::new(cfg.speed_kp, cfg.speed_ki, cfg.speed_kd, cfg.speed_n, false),
            prev_angle: 0.0,
            creep: CreepState::default(),
            stuck_range: false,
            w: vec![[0.0; 2]; cfg.valid_waypoints.max(2)],
        })
    }

    /// The creep state.
    pub fn creep(&self) -> &CreepState {
        &self.creep
    }

    fn check(&self, inp: &ControlInputs) -> Result<(), ControlError> {
        let valid = self.cfg.valid_waypoints;
        for (name, w) in [
            ("waypoints", inp.waypoints),
            ("fastest_waypoints", inp.fastest_waypoints),
        ] {
            if w.len() % 2 != 0 || w.len() < 2 * valid {
                return Err(ControlError::Shape {
                    name,
                    got: w.len(),
                    need: 2 * valid,
                    valid,
                });
            }
            if w[..2 * valid].iter().any(|x| !x.is_finite()) {
                return Err(ControlError::NonFinite(name));
            }
        }
        if !inp.speed.is_finite() {
            return Err(ControlError::NonFinite("speed"));
        }
        if inp.command > 5 {
            return Err(ControlError::Range {
                name: "command",
                value: inp.command,
                max: 5,
            });
        }
        if inp.light_state > 3 {
            return Err(ControlError::Range {
                name: "light_state",
                value: inp.light_state,
                max: 3,
            });
        }
        Ok(())
    }

    /// One frame: creep state, trajectory choice, PID, post rules.
    pub fn step(&mut self, inp: &ControlInputs) -> Result<ControlOutput, ControlError> {
        self.check(inp)?;
        let cfg = &self.cfg;
        let speed = f64::from(inp.speed);
        let creeping = self.creep.update(cfg, speed, inp.light_state);
        // set_stuck(True/False)
        if creeping {
            self.stuck_range = true;
        } else if !cfg.official_state_bugs {
            self.stuck_range = false;
        }
        let traj = if creeping {
            inp.fastest_waypoints
        } else {
            inp.waypoints
        };
        let w = &mut self.w;
        let n = w.len();
        for (i, p) in w.iter_mut().enumerate() {
            *p = [f64::from(traj[2 * i]), f64::from(traj[2 * i + 1])];
        }
        if cfg.filter_ood_waypoints && w[n - 1][1].abs() < 0.2 {
            for p in w.iter_mut() {
                *p = [0.0, 0.0];
            }
        }

        // Gains and aim per command.
        let (kp, ki, aim_idx) = match inp.command {
            RIGHT => (cfg.turn_kp_right, cfg.turn_ki_right, cfg.aim_waypoint),
            CHANGE_LANE_LEFT => (
                cfg.turn_kp_change_lane,
                cfg.turn_ki_change_lane,
                cfg.aim_waypoint_change_lane,
            ),
            _ => (cfg.turn_kp, cfg.turn_ki, cfg.aim_waypoint),
        };
        self.turn.kp = kp;
        self.turn.ki = ki;

        let pairs = if self.stuck_range {
            &cfg.speed_pairs_stuck
        } else {
            &cfg.speed_pairs
        };
        let mut desired = 0.0;
        for &i in pairs {
            let (a, b) = (w[i], w[i + 1]);
            let step = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
            desired += step * cfg.waypoint_rate / pairs.len() as f64;
        }

        let aim = w[aim_idx];
        let mut angle = (std::f64::consts::FRAC_PI_2 - aim[1].atan2(aim[0])).to_degrees() / 90.0;
        if (aim[0].abs() < 1e-2 && aim[1].abs() < 1e-2) || aim[1] < 0.0 {
            angle = 0.0;
        }
        let window_reset = angle * self.prev_angle < 0.0;
        if window_reset {
            self.turn.reset_window();
        }
        let mut steer = self.turn.step(angle).clamp(-cfg.max_steer, cfg.max_steer);

        if desired < cfg.min_desired_speed {
            desired = cfg.min_desired_speed;
        } else if desired > cfg.max_desired_speed {
            desired = cfg.max_desired_speed;
        }
        let mut brake = desired < cfg.brake_speed || speed / desired > cfg.brake_ratio;
        if speed >= cfg.max_desired_speed {
            brake = true;
        }
        if desired < cfg.brake_speed && cfg.no_steer_stop {
            steer = 0.0;
        }
        let delta = (desired - speed).clamp(0.0, cfg.clip_delta);
        let mut throttle = self.speed.step(delta).clamp(0.0, cfg.max_throttle);
        if brake {
            throttle = 0.0;
        }
        self.prev_angle = angle;

        // The agent's post rules.
        let mut brake = if brake { 1.0 } else { 0.0 };
        if brake < 0.05 {
            brake = 0.0;
        }
        if throttle > brake {
            brake = 0.0;
        }
        Ok(ControlOutput {
            steer: steer as f32,
            throttle: throttle.clamp(0.0, 1.0) as f32,
            brake: brake.clamp(0.0, 1.0) as f32,
            throttle_pid: throttle,
            desired_speed: desired,
            angle,
            delta,
            is_stuck: creeping,
            used_fastest: creeping,
            stuck_range: self.stuck_range,
            window_reset,
            stuck_counter: self.creep.stuck_counter,
            creep_frame: self.creep.creep_frame,
        })
    }
}

#[cfg(test)]
mod tests;
