//! `[selection]`: the official rule-based post-processing of the longitudinal candidates
//! (`official:projects_sp/mmdet3d_plugin/models/longitudinal_planning/longitudinal_planning_module.py
//! obtain_scored_waypoints / select_final_waypoints`, `score_module/compute_b2d_score_wyh.py
//! score_prediction`, `fast` collision mode; `control_setting` of
//! `projects_sp/configs/inference/aligndrive_sota.py`). Defaults are the official values.

use serde::Deserialize;

/// Thresholds and constants of the selection rules (see `docs/selection-and-control.md`).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SelectionConfig {
    /// First candidate (in descending reference score) whose rule score reaches this wins
    /// (`rule_threshold = 0.6`); `fastest_threshold` uses the same value, strictly above.
    pub rule_threshold: f32,
    /// Added to the reference logits of the two slowest candidates at a red light
    /// (`light_state_enhancement = 3`).
    pub light_boost: f32,
    /// Candidates that get the red-light boost: indices `0..light_boost_candidates`.
    pub light_boost_candidates: usize,
    /// The boost applies only when |x| of this absolute drive-path waypoint is below
    /// `not_turning_lateral` (official: waypoint 2).
    pub not_turning_waypoint: usize,
    /// Lateral offset (m) below which the path counts as not turning.
    pub not_turning_lateral: f32,
    /// Agents with a lower confidence are ignored by the collision rules (0.3).
    pub agent_min_confidence: f32,
    /// Agent classes ignored by the collision rules (4 sign, 5 cone, 6-8 lights, 10 others,
    /// 11 stop).
    pub ignored_classes: Vec<u32>,
    /// Ego rectangle half length (m, along the heading; 2.042).
    pub ego_half_length: f32,
    /// Ego rectangle half width (m; 0.925).
    pub ego_half_width: f32,
    /// Ego heading at t = 0 (rad; the official 3.14/2, not pi/2).
    pub ego_start_heading: f32,
    /// A step shorter than this (m) keeps the previous heading (0.1).
    pub heading_hold_distance: f32,
    /// Gap (m) below which a step counts as colliding in the hard score (0.3).
    pub hard_gap: f32,
    /// Gap (m) below which a step counts as colliding in the soft score (0.05).
    pub soft_gap: f32,
    /// Largest acceleration of the speed-limited candidates (m/s^2; 3.75).
    pub max_accel: f32,
    /// Largest deceleration of the speed-limited candidates (m/s^2; 9.0).
    pub max_brake: f32,
    /// Seconds per candidate step (5 Hz: 0.2).
    pub step_dt: f32,
    /// The official `perferred_anchor` re-ordering (`reset_indices`); absent = off (the SOTA
    /// config's -1).
    pub preferred_candidate: Option<usize>,
    /// `plan_control = 'close_loop'`: the chosen candidate is re-placed on the drive path by its
    /// step lengths; false = `open_loop` (the candidate as predicted).
    pub close_loop: bool,
}

impl Default for SelectionConfig {
    // The official ego start heading is the literal `3.14/2`, not pi/2: kept on purpose.
    #[allow(clippy::approx_constant)]
    fn default() -> Self {
        Self {
            rule_threshold: 0.6,
            light_boost: 3.0,
            light_boost_candidates: 2,
            not_turning_waypoint: 2,
            not_turning_lateral: 1.0,
            agent_min_confidence: 0.3,
            ignored_classes: vec![4, 5, 6, 7, 8, 10, 11],
            ego_half_length: 2.042,
            ego_half_width: 0.925,
            ego_start_heading: 3.14 / 2.0,
            heading_hold_distance: 0.1,
            hard_gap: 0.3,
            soft_gap: 0.05,
            max_accel: 3.75,
            max_brake: 9.0,
            step_dt: 0.2,
            preferred_candidate: None,
            close_loop: true,
        }
    }
}

impl SelectionConfig {
    /// Every rule of the section as `(key, message)` problems (empty when valid); for a
    /// section built in code rather than read from a file.
    pub fn problems(&self) -> Vec<(String, String)> {
        let mut p = Vec::new();
        self.validate(&mut p);
        p
    }

    pub(crate) fn validate(&self, p: &mut Vec<(String, String)>) {
        let mut bad = |k: &str, m: String| p.push((format!("selection.{k}"), m));
        for (k, v) in [
            ("ego_half_length", self.ego_half_length),
            ("ego_half_width", self.ego_half_width),
            ("step_dt", self.step_dt),
            ("max_accel", self.max_accel),
            ("max_brake", self.max_brake),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bad(k, format!("must be a positive number, got {v}"));
            }
        }
        for (k, v) in [
            ("hard_gap", self.hard_gap),
            ("soft_gap", self.soft_gap),
            ("heading_hold_distance", self.heading_hold_distance),
            ("not_turning_lateral", self.not_turning_lateral),
            ("light_boost", self.light_boost),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                bad(k, format!("must be a finite number >= 0, got {v}"));
            }
        }
        if !(self.rule_threshold.is_finite() && (0.0..=1.0).contains(&self.rule_threshold)) {
            bad(
                "rule_threshold",
                format!(
                    "must lie in [0, 1] (rule scores do), got {}",
                    self.rule_threshold
                ),
            );
        }
        if !(0.0..=1.0).contains(&self.agent_min_confidence) {
            bad(
                "agent_min_confidence",
                format!("must lie in [0, 1], got {}", self.agent_min_confidence),
            );
        }
        if self.soft_gap > self.hard_gap {
            bad(
                "soft_gap",
                format!(
                    "must not exceed hard_gap ({}), got {}",
                    self.hard_gap, self.soft_gap
                ),
            );
        }
        if !self.ego_start_heading.is_finite() {
            bad(
                "ego_start_heading",
                format!("must be finite, got {}", self.ego_start_heading),
            );
        }
    }

    /// Checks the keys that depend on the candidate and path sizes (the longitudinal head's):
    /// `candidates` per path and `path_points` per drive path.
    pub fn validate_sizes(
        &self,
        candidates: usize,
        path_points: usize,
        p: &mut Vec<(String, String)>,
    ) {
        if self.light_boost_candidates > candidates {
            p.push((
                "selection.light_boost_candidates".into(),
                format!(
                    "must not exceed the candidates per path ({candidates}), got {}",
                    self.light_boost_candidates
                ),
            ));
        }
        if let Some(c) = self.preferred_candidate
            && c >= candidates
        {
            p.push((
                "selection.preferred_candidate".into(),
                format!("must be below the candidates per path ({candidates}), got {c}"),
            ));
        }
        if self.not_turning_waypoint >= path_points {
            p.push((
                "selection.not_turning_waypoint".into(),
                format!(
                    "must be below the drive-path points ({path_points}), got {}",
                    self.not_turning_waypoint
                ),
            ));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_a_bad_value_names_key_value_and_bound() {
        assert!(SelectionConfig::default().problems().is_empty());
        let bad = SelectionConfig {
            rule_threshold: 1.5,
            soft_gap: 0.5,
            ..SelectionConfig::default()
        };
        let p = bad.problems();
        assert!(
            p.iter().any(|(k, m)| k == "selection.rule_threshold"
                && m.contains("1.5")
                && m.contains("[0, 1]")),
            "{p:?}"
        );
        assert!(
            p.iter()
                .any(|(k, m)| k == "selection.soft_gap" && m.contains("hard_gap (0.3)")),
            "{p:?}"
        );
        let mut sizes = Vec::new();
        SelectionConfig {
            preferred_candidate: Some(7),
            ..SelectionConfig::default()
        }
        .validate_sizes(5, 15, &mut sizes);
        assert_eq!(sizes[0].0, "selection.preferred_candidate");
    }
}
