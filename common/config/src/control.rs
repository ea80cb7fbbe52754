//! `[control]`: the official agent's controller with `control_2m5hz`
//! (`official:leaderboard/team_code/pid_controller.py PIDController`,
//! `leaderboard/pid/control_2m5hz.json`, `leaderboard/team_code/aligndrive_b2d_agent.py
//! run_step / extend_cmd / refine_cmd / tick`). Defaults are `control_2m5hz` and the agent's
//! constants.

use serde::Deserialize;

/// PID gains, speed rules, stuck/creep state machine and navigation rules.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Reproduce the official controller's two state defects (window reset aliasing the deque,
    /// stuck speed range never restored). false = the fixed behaviour.
    pub official_state_bugs: bool,
    /// Steer proportional gain (commands other than RIGHT and CHANGE_LANE_LEFT).
    pub turn_kp: f64,
    /// Steer integral gain.
    pub turn_ki: f64,
    /// Steer derivative gain (all commands).
    pub turn_kd: f64,
    /// Steer gains for command RIGHT (1): `turn_KP_turn`.
    pub turn_kp_right: f64,
    /// `turn_KI_turn`.
    pub turn_ki_right: f64,
    /// Steer gains for command CHANGE_LANE_LEFT (4): `turn_KP_change_lane`.
    pub turn_kp_change_lane: f64,
    /// `turn_KI_change_lane`.
    pub turn_ki_change_lane: f64,
    /// Steer error window length.
    pub turn_n: usize,
    /// Speed proportional gain.
    pub speed_kp: f64,
    /// Speed integral gain.
    pub speed_ki: f64,
    /// Speed derivative gain.
    pub speed_kd: f64,
    /// Speed error window length.
    pub speed_n: usize,
    /// Waypoints per second of the trajectory (`frency`, 5 Hz).
    pub waypoint_rate: f64,
    /// Waypoints of the trajectory the controller looks at (`valid_waypoints`).
    pub valid_waypoints: usize,
    /// Waypoint pairs (i, i+1) whose mean step sets the desired speed (`control_waypoints_range`).
    pub speed_pairs: Vec<usize>,
    /// The pairs while stuck (`control_waypoints_range_stuck`).
    pub speed_pairs_stuck: Vec<usize>,
    /// Waypoint the steering aims at (`turn_goal_points`).
    pub aim_waypoint: usize,
    /// Waypoint the steering aims at for CHANGE_LANE_LEFT (`turn_goal_points_turn`).
    pub aim_waypoint_change_lane: usize,
    /// Largest steer magnitude.
    pub max_steer: f64,
    /// Largest PID throttle (`max_throttle`; the vehicle clamps to 1).
    pub max_throttle: f64,
    /// Largest speed error fed to the speed PID (m/s).
    pub clip_delta: f64,
    /// Brake when the desired speed is below this (m/s).
    pub brake_speed: f64,
    /// Brake when speed / desired speed exceeds this.
    pub brake_ratio: f64,
    /// Desired speed floor (m/s).
    pub min_desired_speed: f64,
    /// Desired speed ceiling (m/s); at or above it the vehicle always brakes.
    pub max_desired_speed: f64,
    /// Zero the steer when the desired speed is below `brake_speed` (`no_steer_stop`).
    pub no_steer_stop: bool,
    /// Zero the trajectory when its last waypoint moves < 0.2 m forward (`fliter_ood_waypoints`).
    pub filter_ood_waypoints: bool,
    /// Below this speed (m/s) the stuck counter grows, else it shrinks.
    pub stuck_speed: f64,
    /// Stuck counter above which the creep starts (`stuck_frame_nomal`).
    pub stuck_frames: u32,
    /// The same when a light is seen and not green (`stuck_frame_light`).
    pub stuck_frames_light: u32,
    /// Frames of a creep (forced move).
    pub creep_frames: u32,
    /// Frames of a creep at a red or yellow light.
    pub creep_frames_light: u32,
    /// Keep a lane-change command while one is among the recent raw commands (`extend_cmd`).
    pub extend_cmd: bool,
    /// Raw commands remembered for `extend_cmd`.
    pub command_history: usize,
    /// Fix commands that disagree with the near target point (`refine_cmd`).
    pub refine_cmd: bool,
    /// |x| of the near target point (m) from which STRAIGHT becomes a lane change.
    pub refine_lateral: f64,
    /// Replace a far target point that collapsed onto the near one (`force_two_tp`).
    pub force_two_tp: bool,
    /// Distance (m) below which the two target points count as collapsed.
    pub two_tp_min_gap: f64,
    /// Near route planner: pop radius and look-ahead (m) (`RoutePlanner(4.0, 50.0)`).
    pub route_near: [f64; 2],
    /// Far route planner (`RoutePlanner(7.5, 25.0)`).
    pub route_far: [f64; 2],
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            official_state_bugs: true,
            turn_kp: 3.0,
            turn_ki: 0.0,
            turn_kd: 0.0,
            turn_kp_right: 1.8,
            turn_ki_right: 0.2,
            turn_kp_change_lane: 3.0,
            turn_ki_change_lane: 0.2,
            turn_n: 40,
            speed_kp: 5.0,
            speed_ki: 0.2,
            speed_kd: 1.0,
            speed_n: 40,
            waypoint_rate: 5.0,
            valid_waypoints: 6,
            speed_pairs: vec![0, 1],
            speed_pairs_stuck: vec![0, 1, 2, 3, 4],
            aim_waypoint: 0,
            aim_waypoint_change_lane: 4,
            max_steer: 1.0,
            max_throttle: 8.0,
            clip_delta: 5.0,
            brake_speed: 0.4,
            brake_ratio: 1.1,
            min_desired_speed: 0.0,
            max_desired_speed: 10.0,
            no_steer_stop: false,
            filter_ood_waypoints: false,
            stuck_speed: 0.3,
            stuck_frames: 150,
            stuck_frames_light: 450,
            creep_frames: 30,
            creep_frames_light: 20,
            extend_cmd: true,
            command_history: 30,
            refine_cmd: true,
            refine_lateral: 1.5,
            force_two_tp: true,
            two_tp_min_gap: 0.5,
            route_near: [4.0, 50.0],
            route_far: [7.5, 25.0],
        }
    }
}

impl ControlConfig {
    /// Every rule of the section as `(key, message)` problems (empty when valid); for a
    /// section built in code rather than read from a file.
    pub fn problems(&self) -> Vec<(String, String)> {
        let mut p = Vec::new();
        self.validate(&mut p);
        p
    }

    pub(crate) fn validate(&self, p: &mut Vec<(String, String)>) {
        let mut bad = |k: &str, m: String| p.push((format!("control.{k}"), m));
        for (k, v) in [
            ("turn_kp", self.turn_kp),
            ("turn_ki", self.turn_ki),
            ("turn_kd", self.turn_kd),
            ("turn_kp_right", self.turn_kp_right),
            ("turn_ki_right", self.turn_ki_right),
            ("turn_kp_change_lane", self.turn_kp_change_lane),
            ("turn_ki_change_lane", self.turn_ki_change_lane),
            ("speed_kp", self.speed_kp),
            ("speed_ki", self.speed_ki),
            ("speed_kd", self.speed_kd),
            ("min_desired_speed", self.min_desired_speed),
            ("stuck_speed", self.stuck_speed),
            ("two_tp_min_gap", self.two_tp_min_gap),
            ("refine_lateral", self.refine_lateral),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                bad(k, format!("must be a finite number >= 0, got {v}"));
            }
        }
        for (k, v) in [
            ("waypoint_rate", self.waypoint_rate),
            ("max_steer", self.max_steer),
            ("max_throttle", self.max_throttle),
            ("clip_delta", self.clip_delta),
            ("brake_speed", self.brake_speed),
            ("brake_ratio", self.brake_ratio),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bad(k, format!("must be a positive number, got {v}"));
            }
        }
        if !(self.max_desired_speed.is_finite() && self.max_desired_speed > self.min_desired_speed)
        {
            bad(
                "max_desired_speed",
                format!(
                    "must be finite and above min_desired_speed ({}), got {}",
                    self.min_desired_speed, self.max_desired_speed
                ),
            );
        }
        for (k, v) in [("turn_n", self.turn_n), ("speed_n", self.speed_n)] {
            if v < 2 {
                bad(
                    k,
                    format!("the window must hold at least 2 errors, got {v}"),
                );
            }
        }
        if self.valid_waypoints < 2 {
            bad(
                "valid_waypoints",
                format!("must be at least 2, got {}", self.valid_waypoints),
            );
        }
        for (k, pairs) in [
            ("speed_pairs", &self.speed_pairs),
            ("speed_pairs_stuck", &self.speed_pairs_stuck),
        ] {
            if pairs.is_empty() {
                bad(k, "must list at least one waypoint pair".into());
            }
            if let Some(&i) = pairs.iter().find(|&&i| i + 1 >= self.valid_waypoints) {
                bad(
                    k,
                    format!(
                        "pair ({i}, {}) needs waypoint {} but valid_waypoints is {}",
                        i + 1,
                        i + 1,
                        self.valid_waypoints
                    ),
                );
            }
        }
        for (k, v) in [
            ("aim_waypoint", self.aim_waypoint),
            ("aim_waypoint_change_lane", self.aim_waypoint_change_lane),
        ] {
            if v >= self.valid_waypoints {
                bad(
                    k,
                    format!(
                        "must be below valid_waypoints ({}), got {v}",
                        self.valid_waypoints
                    ),
                );
            }
        }
        for (k, v) in [
            ("creep_frames", self.creep_frames),
            ("creep_frames_light", self.creep_frames_light),
        ] {
            if v == 0 {
                bad(k, "must be at least 1 frame".into());
            }
        }
        if self.command_history == 0 && self.extend_cmd {
            bad(
                "command_history",
                "must be at least 1 when extend_cmd is on".into(),
            );
        }
        for (k, [min, max]) in [
            ("route_near", self.route_near),
            ("route_far", self.route_far),
        ] {
            if !(min.is_finite() && max.is_finite() && min > 0.0 && max >= min) {
                bad(
                    k,
                    format!("must be [pop radius > 0, look-ahead >= radius], got [{min}, {max}]"),
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_a_bad_value_names_key_value_and_bound() {
        assert!(ControlConfig::default().problems().is_empty());
        let bad = ControlConfig {
            aim_waypoint_change_lane: 6,
            speed_pairs: vec![0, 5],
            turn_n: 1,
            ..ControlConfig::default()
        };
        let p = bad.problems();
        for key in [
            "control.aim_waypoint_change_lane",
            "control.speed_pairs",
            "control.turn_n",
        ] {
            assert!(p.iter().any(|(k, _)| k == key), "{key}: {p:?}");
        }
        assert!(
            p.iter().any(|(_, m)| m.contains("valid_waypoints is 6")),
            "{p:?}"
        );
    }

    #[test]
    fn a_toml_error_names_the_key_and_line() {
        let at = crate::TINY_TOML
            .find("[control]")
            .expect("tiny.toml has [control]");
        let (head, tail) = crate::TINY_TOML.split_at(at);
        let text = format!(
            "{head}{}",
            tail.replacen("brake_ratio = 1.1", "brake_ratio = -1.0", 1)
        );
        let e = crate::Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("control.brake_ratio") && e.contains("line") && e.contains("-1"),
            "{e}"
        );
    }
}
