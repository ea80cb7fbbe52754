//! `[planning]` and `[planning.pid]`: drive-path predictor, longitudinal module, selection and
//! the two PID controllers. Defaults are the paper's (N_d=6 paths of 15 waypoints at 2 m, M=5,
//! T=15 at 5 Hz, K=6) and, where it is silent, the spec's (HiP-AD's controller row).

use serde::Deserialize;

use crate::ModelConfig;

/// What selection does when every longitudinal candidate of the chosen path collides.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum AllCollide {
    /// HiP-AD: plan a stop (zero displacement).
    #[default]
    Stop,
    /// SparseDrive: ignore the penalty and take the best-scored candidate.
    NoPenalty,
}

/// Planning sizes and hyper-parameters.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PlanningConfig {
    /// Drive-path queries N_d.
    pub path_queries: usize,
    /// Waypoints per drive path.
    pub path_waypoints: usize,
    /// Arc-length spacing of the waypoints (m).
    pub path_spacing: f32,
    /// Path queries kept from the previous frame for temporal attention (top-k by score).
    pub path_temporal: usize,
    /// Longitudinal displacement anchors per path M.
    pub long_anchors: usize,
    /// Future steps T (the module uses T+1 steps including t=0).
    pub horizon: usize,
    /// Seconds per longitudinal step (5 Hz).
    pub step_dt: f32,
    /// Longitudinal blocks K.
    pub long_blocks: usize,
    /// Agents re-encoded for the longitudinal module (top-K by score).
    pub agents_top_k: usize,
    /// Map queries the longitudinal module attends to (top by score).
    pub map_top_k: usize,
    /// Metres that corner coordinates are divided by before the Fourier encoding.
    pub corner_norm: f32,
    /// Agents below this score are ignored by the collision check.
    pub score_thresh: f32,
    /// Ego length (m).
    pub ego_length: f32,
    /// Ego width (m).
    pub ego_width: f32,
    /// Ego box inflation for the collision check.
    pub dim_scale: f32,
    /// Rule when every candidate collides.
    pub all_collide: AllCollide,
    /// The PID controllers.
    pub pid: PidConfig,
}

impl Default for PlanningConfig {
    fn default() -> Self {
        Self {
            path_queries: 6,
            path_waypoints: 15,
            path_spacing: 2.0,
            path_temporal: 3,
            long_anchors: 5,
            horizon: 15,
            step_dt: 0.2,
            long_blocks: 6,
            agents_top_k: 50,
            map_top_k: 10,
            corner_norm: 50.0,
            score_thresh: 0.15,
            ego_length: 4.89,
            ego_width: 1.84,
            dim_scale: 1.1,
            all_collide: AllCollide::Stop,
            pid: PidConfig::default(),
        }
    }
}

/// Gains and rules of the steer and speed PID controllers (HiP-AD row of the spec's table).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PidConfig {
    /// Steering proportional gain.
    pub turn_kp: f32,
    /// Steering integral gain.
    pub turn_ki: f32,
    /// Steering derivative gain.
    pub turn_kd: f32,
    /// Steering error window length.
    pub turn_n: usize,
    /// Speed proportional gain.
    pub speed_kp: f32,
    /// Speed integral gain.
    pub speed_ki: f32,
    /// Speed derivative gain.
    pub speed_kd: f32,
    /// Speed error window length.
    pub speed_n: usize,
    /// Brake when the desired speed is below this (m/s).
    pub brake_speed: f32,
    /// Brake when speed / desired exceeds this ratio.
    pub brake_ratio: f32,
    /// Largest speed error fed to the speed PID (m/s).
    pub clip_delta: f32,
    /// Largest throttle.
    pub max_throttle: f32,
    /// Aim distance = speed x this (s).
    pub aim_time: f32,
    /// Displacement steps averaged for the desired speed.
    pub speed_steps: usize,
    /// Seconds between the displacement steps the controller receives (HiP-AD `waypoint_time`).
    pub waypoint_dt: f32,
}

impl Default for PidConfig {
    fn default() -> Self {
        Self {
            turn_kp: 1.0,
            turn_ki: 0.75,
            turn_kd: 0.0,
            turn_n: 10,
            speed_kp: 5.0,
            speed_ki: 0.5,
            speed_kd: 1.0,
            speed_n: 10,
            brake_speed: 0.4,
            brake_ratio: 1.1,
            clip_delta: 0.25,
            max_throttle: 0.75,
            aim_time: 1.0,
            speed_steps: 6,
            waypoint_dt: 0.2,
        }
    }
}

impl PlanningConfig {
    /// Time the plan spans (ms): T steps of `step_dt` (the runtime bounds the plan's
    /// deadline and age by it).
    pub fn horizon_ms(&self) -> f64 {
        self.horizon as f64 * f64::from(self.step_dt) * 1000.0
    }

    /// Steps of the longitudinal module, T+1.
    pub fn steps(&self) -> usize {
        self.horizon + 1
    }

    pub(crate) fn validate(&self, model: &ModelConfig, p: &mut Vec<(String, String)>) {
        let mut bad = |k: &str, m: String| p.push((format!("planning.{k}"), m));
        for (k, v) in [
            ("path_queries", self.path_queries),
            ("path_waypoints", self.path_waypoints),
            ("long_anchors", self.long_anchors),
            ("horizon", self.horizon),
            ("long_blocks", self.long_blocks),
            ("agents_top_k", self.agents_top_k),
            ("map_top_k", self.map_top_k),
        ] {
            if v == 0 {
                bad(k, "must be positive".into());
            }
        }
        if self.path_temporal > self.path_queries {
            bad(
                "path_temporal",
                format!("must not exceed path_queries ({})", self.path_queries),
            );
        }
        if self.agents_top_k > model.det_queries {
            bad(
                "agents_top_k",
                format!("must not exceed model.det_queries ({})", model.det_queries),
            );
        }
        if self.map_top_k > model.map_queries {
            bad(
                "map_top_k",
                format!("must not exceed model.map_queries ({})", model.map_queries),
            );
        }
        for (k, v) in [
            ("path_spacing", self.path_spacing),
            ("step_dt", self.step_dt),
            ("corner_norm", self.corner_norm),
            ("ego_length", self.ego_length),
            ("ego_width", self.ego_width),
            ("dim_scale", self.dim_scale),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bad(k, format!("must be a positive number, got {v}"));
            }
        }
        let pid = &self.pid;
        if pid.turn_n < 2 || pid.speed_n < 2 {
            p.push((
                "planning.pid.turn_n".into(),
                "windows (turn_n, speed_n) must hold at least 2 errors".into(),
            ));
        }
        if !(pid.waypoint_dt.is_finite() && pid.waypoint_dt > 0.0) {
            p.push((
                "planning.pid.waypoint_dt".into(),
                format!(
                    "must be a positive number of seconds, got {}",
                    pid.waypoint_dt
                ),
            ));
        }
        if pid.speed_steps == 0 || pid.speed_steps > self.horizon {
            p.push((
                "planning.pid.speed_steps".into(),
                format!("must lie in 1..={}", self.horizon),
            ));
        }
    }
}
