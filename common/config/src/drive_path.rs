//! `[drive_path]`: the official drive-path predictor (`head.motion_plan_head`, class
//! `LongitudinalPlanningModule` in `models/longitudinal_planning/longitudinal_planning_module.py`)
//! and the plan side of the query fusion. Defaults are the SOTA inference config
//! (`projects_sp/configs/inference/aligndrive_sota.py`); the official key each field comes from is
//! named on it. The embedding width, heads, deformable groups, cameras, the number of decoder
//! layers and the fusion's top-k sizes (`[model] plan_num_det` / `plan_num_map`, the rows of the
//! `fusion.*` tensors perception writes) are shared with perception and read from `[model]`.

use serde::Deserialize;

/// Granularities per mode, in the official order (`instance_bank.used_grand`):
/// `spatial_interval_2_traj` (2 m path), `spatial_interval_5_traj` (5 m path),
/// `temporal_interval_2_traj` (5 Hz), `temporal_interval_5_traj` (2 Hz). Fixed by the refine
/// head's `num_granularity=4` and the two anchor encoders.
pub const GRANULARITIES: usize = 4;

/// Drive-path sizes and switches.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DrivePathConfig {
    /// Path modes (official `refine_layer.num_modal`, `sampler.ego_fut_mode`; 6). Queries are
    /// `modes × 4` granularities (`instance_bank.num_anchor = 24`).
    pub modes: usize,
    /// Points per plan anchor (official `num_sample = 15`, `num_sample_waypoints`).
    pub path_points: usize,
    /// Points the 5 m and 2 Hz granularities really have before the official zero padding
    /// (`anchor_encoder_low_frency.num_sample = 6`).
    pub low_frequency_points: usize,
    /// Frames of plan-query history (official `instance_bank.queue_length` =
    /// `num_temporal_plan = 50`).
    pub history_frames: usize,
    /// History older than this many seconds is cleared (`InstanceBankPlan.max_time_interval = 2`).
    pub max_time_interval: f32,
    /// Official `force_check_timeinterval = True`: when `|Δt|` exceeds `max_time_interval` the
    /// whole history is zeroed in place. `false` keeps it (not the official behaviour).
    pub force_check_timeinterval: bool,
    /// Rows of the command codebook (official `num_cmd = 7`; commands 0..5 are used).
    pub commands: usize,
    /// Points of the target line built from the near and far route points (official
    /// `Build_Navaigation` with `gloalpoint_extend = True`: 6 points, `tp_encoder` input 12).
    pub target_line_points: usize,
    /// Rows of the fusion model's frozen sin-cos `position_embd` (official `num_query = 1024`;
    /// loaded for strictness, used only by the fusion `gnn` op the SOTA op list does not have).
    pub fusion_position_rows: usize,
}

impl Default for DrivePathConfig {
    fn default() -> Self {
        Self {
            modes: 6,
            path_points: 15,
            low_frequency_points: 6,
            history_frames: 50,
            max_time_interval: 2.0,
            force_check_timeinterval: true,
            commands: 7,
            target_line_points: 6,
            fusion_position_rows: 1024,
        }
    }
}

impl DrivePathConfig {
    /// Plan queries (`modes × 4`).
    pub fn queries(&self) -> usize {
        self.modes * GRANULARITIES
    }

    /// Values per plan anchor (`2 × path_points`).
    pub fn anchor_dim(&self) -> usize {
        2 * self.path_points
    }

    pub(crate) fn validate(&self, p: &mut Vec<(String, String)>) {
        let mut bad = |k: &str, m: String| p.push((format!("drive_path.{k}"), m));
        for (k, v) in [
            ("modes", self.modes),
            ("path_points", self.path_points),
            ("history_frames", self.history_frames),
        ] {
            if v == 0 {
                bad(k, format!("must be at least 1, got {v}"));
            }
        }
        if self.low_frequency_points == 0 || self.low_frequency_points > self.path_points {
            bad(
                "low_frequency_points",
                format!(
                    "must be 1..=path_points ({}), got {}",
                    self.path_points, self.low_frequency_points
                ),
            );
        }
        if !(self.max_time_interval.is_finite() && self.max_time_interval > 0.0) {
            bad(
                "max_time_interval",
                format!(
                    "must be a positive number of seconds, got {}",
                    self.max_time_interval
                ),
            );
        }
        if self.commands < 6 {
            bad(
                "commands",
                format!(
                    "must be at least 6 (the official commands 0..5), got {}",
                    self.commands
                ),
            );
        }
        if self.target_line_points < 2 {
            bad(
                "target_line_points",
                format!(
                    "must be at least 2 (near and far point), got {}",
                    self.target_line_points
                ),
            );
        }
        if self.fusion_position_rows == 0 {
            bad("fusion_position_rows", "must be at least 1, got 0".into());
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::{Config, DEFAULT_TOML, SMALL_TOML, TINY_TOML};

    #[test]
    fn every_shipped_file_has_the_official_shape() {
        for (name, text) in [
            ("default", DEFAULT_TOML),
            ("small", SMALL_TOML),
            ("tiny", TINY_TOML),
        ] {
            let c = Config::from_toml_str(text, name).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(c.drive_path.queries(), 24, "{name}");
            assert_eq!(c.drive_path.anchor_dim(), 30, "{name}");
        }
        let d = Config::from_toml_str(DEFAULT_TOML, "default").unwrap();
        assert_eq!(d.drive_path, super::DrivePathConfig::default());
    }

    #[test]
    fn bad_values_name_the_key() {
        let text = TINY_TOML.replacen(
            "[drive_path]\n",
            "[drive_path]\nlow_frequency_points = 40\n",
            1,
        );
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("drive_path.low_frequency_points"), "{e}");
        let text = TINY_TOML.replacen("[drive_path]\n", "[drive_path]\ncommands = 3\n", 1);
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("drive_path.commands"), "{e}");
        let text = TINY_TOML.replacen("[drive_path]\n", "[drive_path]\nmodez = 3\n", 1);
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("modez"), "{e}");
    }
}
