//! `[longitudinal]`: the official longitudinal planning module (`head.longitudinal_head`,
//! official class `DrivePathPredictor`, `projects_sp/configs/inference/aligndrive_sota.py`
//! `longitudinal_head`). Defaults are the SOTA inference config; `docs/longitudinal.md` cites
//! the official source of every key.

use serde::Deserialize;

use crate::ModelConfig;

/// How the run-time speed anchors pick the path segment a target arc length falls in
/// (official `datasets/utils.py obtain_traj_given_speed`).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum AnchorSegments {
    /// The official code: the segment index is clamped to `[1, 6]` (written for 6-point
    /// paths), so on the 15-point path a target beyond the 6th vertex is extrapolated along
    /// segment 6, and one beyond the 14th vertex snaps to the path end.
    #[default]
    Official,
    /// Interpolate within the segment that holds the target (all 15 segments), snap to the
    /// path end only beyond its total length.
    Fixed,
}

/// How a cumulative distance is placed on the drive path (official
/// `models/utils.py project_distance_to_drivepath`).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum PathProjection {
    /// The official code: a segment counts when `start <= d <= end` (both inclusive) and the
    /// counted points are summed, so a distance exactly on a shared vertex is counted twice
    /// (the point lands at twice the vertex); a negative distance maps to the origin.
    #[default]
    Official,
    /// Each distance lands in exactly one segment (half-open `[start, end)`, the last one
    /// closed); negative distances still map to the origin.
    Fixed,
}

/// Sizes and rules of the longitudinal head.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LongitudinalConfig {
    /// Decoder layers K (official `longitudinal_layer_range`, 6 op lists).
    pub layers: usize,
    /// Attention heads of every attention op (official `graph_model.num_heads`).
    pub num_heads: usize,
    /// Hidden width of the FFN (official `ffn.feedforward_channels`).
    pub ffn_dims: usize,
    /// Drive-path modes M (official `DrivePathBank.num_modal`).
    pub modes: usize,
    /// Constant-speed ranges (m/s); the anchors use the mean of each (official `speed_range`).
    pub speed_range: Vec<[f64; 2]>,
    /// Seconds per candidate step (official `timeinterval · 0.1` = 0.2 s, 5 Hz).
    pub step_dt: f64,
    /// Points of the 2 m drive path and steps of a candidate T (official `num_sample`); the
    /// head uses T+1 step queries (official `mutil_step_query`).
    pub path_points: usize,
    /// Perceived agents attended to (official `num_det`, top-k by max sigmoid).
    pub agents_top_k: usize,
    /// Map instances attended to (official `num_map`).
    pub map_top_k: usize,
    /// Detection classes (rows of `agents_class_embedding`).
    pub agent_classes: usize,
    /// Agents below this confidence get a zero box and trajectory (official
    /// `confidence_thrhold`); they stay in the attention.
    pub agent_confidence: f32,
    /// Detection classes that are traffic lights, in state order (official class names
    /// `traffic_light_0/1/2`).
    pub light_classes: Vec<usize>,
    /// Largest |bearing| of the chosen light (degrees).
    pub light_max_angle_deg: f32,
    /// Nearest distance of the chosen light (m).
    pub light_min_dist: f32,
    /// Farthest distance of the chosen light (m).
    pub light_max_dist: f32,
    /// Slots of `HistoryPlanBank.temporal_posi_embedding` (official `queue_length`; loaded,
    /// never read by the SOTA op list).
    pub history_slots: usize,
    /// Segment rule of the speed anchors (official quirk by default).
    pub anchor_segments: AnchorSegments,
    /// Vertex rule of the distance-to-path projection (official quirk by default).
    pub path_projection: PathProjection,
}

impl Default for LongitudinalConfig {
    fn default() -> Self {
        Self {
            layers: 6,
            num_heads: 8,
            ffn_dims: 1024,
            modes: 6,
            speed_range: vec![[0.1, 0.4], [0.4, 3.0], [3.0, 5.0], [5.0, 7.0], [7.0, 10.0]],
            step_dt: 0.2,
            path_points: 15,
            agents_top_k: 30,
            map_top_k: 25,
            agent_classes: 12,
            agent_confidence: 0.3,
            light_classes: vec![6, 7, 8],
            light_max_angle_deg: 15.0,
            light_min_dist: 1.0,
            light_max_dist: 40.0,
            history_slots: 50,
            anchor_segments: AnchorSegments::Official,
            path_projection: PathProjection::Official,
        }
    }
}

impl LongitudinalConfig {
    /// Time the plan spans (ms): `path_points` steps of `step_dt` (3 s at the official 5 Hz;
    /// the runtime bounds the plan's deadline and age by it).
    pub fn horizon_ms(&self) -> f64 {
        self.path_points as f64 * self.step_dt * 1000.0
    }

    /// Constant speeds S (official `DrivePathBank`: `np.array(range).mean()` per range).
    pub fn speeds(&self) -> Vec<f64> {
        self.speed_range
            .iter()
            .map(|r| (r[0] + r[1]) / 2.0)
            .collect()
    }

    /// Step queries per query set, T+1.
    pub fn step_queries(&self) -> usize {
        self.path_points + 1
    }

    pub(crate) fn validate(&self, model: &ModelConfig, p: &mut Vec<(String, String)>) {
        let mut bad = |k: &str, m: String| p.push((format!("longitudinal.{k}"), m));
        for (k, v) in [
            ("layers", self.layers),
            ("num_heads", self.num_heads),
            ("ffn_dims", self.ffn_dims),
            ("modes", self.modes),
            ("agents_top_k", self.agents_top_k),
            ("map_top_k", self.map_top_k),
            ("agent_classes", self.agent_classes),
            ("history_slots", self.history_slots),
        ] {
            if v == 0 {
                bad(k, "must be positive".into());
            }
        }
        if self.path_points < 2 {
            bad(
                "path_points",
                format!("must be at least 2, got {}", self.path_points),
            );
        }
        if self.num_heads > 0 && !model.embed_dims.is_multiple_of(self.num_heads) {
            bad(
                "num_heads",
                format!(
                    "must divide model.embed_dims ({}), got {}",
                    model.embed_dims, self.num_heads
                ),
            );
        }
        if !model.embed_dims.is_multiple_of(2) {
            bad(
                "num_heads",
                format!(
                    "the sin-cos tables need an even model.embed_dims, got {}",
                    model.embed_dims
                ),
            );
        }
        if self.speed_range.is_empty() {
            bad("speed_range", "needs at least one [low, high] range".into());
        }
        for (i, r) in self.speed_range.iter().enumerate() {
            if !(r[0].is_finite() && r[1].is_finite() && 0.0 <= r[0] && r[0] <= r[1]) {
                bad(
                    "speed_range",
                    format!("range {i} must satisfy 0 <= low <= high, got {r:?}"),
                );
            }
        }
        if !(self.step_dt.is_finite() && self.step_dt > 0.0) {
            bad(
                "step_dt",
                format!("must be a positive number, got {}", self.step_dt),
            );
        }
        if !(self.agent_confidence.is_finite() && (0.0..=1.0).contains(&self.agent_confidence)) {
            bad(
                "agent_confidence",
                format!("must lie in [0, 1], got {}", self.agent_confidence),
            );
        }
        if self.light_classes.is_empty() {
            bad("light_classes", "needs at least one class".into());
        }
        if let Some(c) = self
            .light_classes
            .iter()
            .find(|&&c| c >= self.agent_classes)
        {
            bad(
                "light_classes",
                format!(
                    "class {c} is not below agent_classes ({})",
                    self.agent_classes
                ),
            );
        }
        for (k, v) in [
            ("light_max_angle_deg", self.light_max_angle_deg),
            ("light_min_dist", self.light_min_dist),
            ("light_max_dist", self.light_max_dist),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                bad(k, format!("must be a non-negative number, got {v}"));
            }
        }
        if self.light_min_dist > self.light_max_dist {
            bad(
                "light_min_dist",
                format!(
                    "must not exceed light_max_dist ({}), got {}",
                    self.light_max_dist, self.light_min_dist
                ),
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sota_speeds_are_the_range_means() {
        let c = LongitudinalConfig::default();
        assert_eq!(c.speeds(), [0.25, 1.7, 4.0, 6.0, 8.5]);
        assert_eq!(c.step_queries(), 16);
    }

    #[test]
    fn bad_values_name_the_key() {
        let model = crate::Config::from_toml_str(crate::TINY_TOML, "tiny")
            .expect("tiny config")
            .model;
        let mut c = LongitudinalConfig {
            speed_range: vec![[3.0, 1.0]],
            light_classes: vec![12],
            ..Default::default()
        };
        c.num_heads = 7;
        let mut p = Vec::new();
        c.validate(&model, &mut p);
        let keys: Vec<&str> = p.iter().map(|(k, _)| k.as_str()).collect();
        assert!(keys.contains(&"longitudinal.speed_range"), "{p:?}");
        assert!(keys.contains(&"longitudinal.light_classes"), "{p:?}");
        assert!(keys.contains(&"longitudinal.num_heads"), "{p:?}");
    }
}
