//! `[model]` and `[weights]`: the perception graph's sizes and where the weights come from.
//!
//! `config/default.toml` is the official SOTA inference config
//! (`YanhaoWu/AlignDrive projects_sp/configs/inference/aligndrive_sota.py`, `model.head.det_head`,
//! `map_head`, `fusion_model`); every key's doc names the official key it mirrors. Keys that
//! the official code hard-codes (op lists, the 6x2 `traj_layers`, the 7 fixed box key points,
//! the 5 map key-point heights with 3 learnable points each) are constants of the graph, not configurable.

use std::path::PathBuf;

use serde::Deserialize;

/// Steps of the per-layer single-mode agent trajectory (`traj_layers` → `Linear(C, 12)` reshaped
/// to `[6, 2]`, hard-coded in `SparseBox3DRefinementModule`; 0.5 s per step).
pub const DET_TRAJ_STEPS: usize = 6;

/// Sizes and hyper-parameters of the perception graph (shared by every stage).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// ResNet depth: 18, 34 or 50 (`img_backbone.depth`).
    pub backbone_depth: usize,
    /// Number of camera views (`num_cams`; official order FRONT, FRONT_RIGHT, FRONT_LEFT, BACK,
    /// BACK_LEFT, BACK_RIGHT).
    pub cameras: usize,
    /// Network input width in pixels (multiple of 32; official `image_wh[0]` = 640).
    pub image_width: usize,
    /// Network input height in pixels (multiple of 32; official 352 after the crop).
    pub image_height: usize,
    /// Feature width C of the FPN and of every query (`embed_dims`).
    pub embed_dims: usize,
    /// Attention heads of every multi-head attention (`num_heads`).
    pub num_heads: usize,
    /// Groups of the deformable aggregation (`deformable_model.num_groups`).
    pub num_groups: usize,
    /// Hidden width of every `AsymmetricFFN` (`ffn.feedforward_channels`).
    pub ffn_dims: usize,
    /// Decoder layers L of every head (`head.num_decoder`, the length of each op list).
    pub decoder_layers: usize,
    /// Agent (detection) queries N_a (`det_head.instance_bank.num_anchor`).
    pub det_queries: usize,
    /// Agent queries cached between frames (`det_head.instance_bank.num_temp_instances`).
    pub det_temporal: usize,
    /// Agent classes (`det_head.refine_layer.num_cls`).
    pub det_classes: usize,
    /// Learnable box key points (`det_head.deformable_model.kps_generator.num_learnable_pts`),
    /// plus the 7 fixed ones.
    #[serde(default = "default_det_learnable_points")]
    pub det_learnable_points: usize,
    /// Map queries N_m (`map_head.instance_bank.num_anchor`); the map has no temporal memory
    /// (`num_temp_instances = 0`, `temp_graph_model = None`).
    pub map_queries: usize,
    /// Points per map polyline (`map_head.*.num_sample`).
    pub map_points: usize,
    /// Map element classes (`map_head.refine_layer.num_cls`).
    pub map_classes: usize,
    /// Agents the fusion hands to the plan per layer, F_a (`fusion_model.plan_num_det`).
    pub plan_num_det: usize,
    /// Map queries the fusion selects per layer, F_m (`fusion_model.plan_num_map`).
    pub plan_num_map: usize,
    /// Det instance-bank confidence decay per frame (`det_head.instance_bank.confidence_decay`).
    #[serde(default = "default_bank_decay")]
    pub bank_decay: f32,
    /// Largest frame gap (s) over which the det bank keeps its memory (`max_time_interval`).
    #[serde(default = "default_bank_max_time_interval")]
    pub bank_max_time_interval: f32,
    /// Time interval (s) for the velocity refinement when the bank knows none
    /// (`default_time_interval`).
    #[serde(default = "default_bank_default_time_interval")]
    pub bank_default_time_interval: f32,
    /// Arithmetic of the trunk and FPN convolutions and of the large linears (every FFN, the
    /// longitudinal BlockAR MLPs): `"fp32"` (default, the reference) or `"bf16"` (bf16
    /// inputs, fp32 accumulation; not an official key). Any other value is
    /// refused naming the key and both allowed values.
    #[serde(default)]
    pub precision: Precision,
    /// Winograd tile of the fp32 3×3 stride-1 convs: `"f4"` (default: F(4×4, 3×3) on the
    /// 1/4- and 1/8-resolution maps, where it is 1.03-1.48x faster, F(2×2) on the smaller
    /// ones; ~5e-6 relative error per conv) or `"f2"` (F(2×2) everywhere; ~1e-6). Not an
    /// official key. Any other value is refused naming the key and both allowed values.
    #[serde(default)]
    pub winograd: Winograd,
}

/// `model.winograd`: the Winograd tile of the fp32 3×3 convolutions.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Winograd {
    /// F(4×4, 3×3) on the large maps, F(2×2, 3×3) on the others.
    #[default]
    F4,
    /// F(2×2, 3×3) everywhere: the smaller error.
    F2,
}

/// `model.precision`: the arithmetic of the convolutions and the large linears.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// fp32 inputs and sums: the reference.
    #[default]
    Fp32,
    /// bf16 inputs (weights rounded once at load), fp32 sums.
    Bf16,
}

fn default_det_learnable_points() -> usize {
    6
}
fn default_bank_decay() -> f32 {
    0.6
}
fn default_bank_max_time_interval() -> f32 {
    2.0
}
fn default_bank_default_time_interval() -> f32 {
    0.5
}

/// FPN levels (C2..C5, strides 4..32).
pub const FPN_LEVELS: usize = 4;

impl ModelConfig {
    /// Spatial size `(h, w)` of FPN level `l` (stride 4·2^l).
    pub fn level_hw(&self, l: usize) -> (usize, usize) {
        let s = 4usize << l;
        (self.image_height / s, self.image_width / s)
    }

    /// Floats of the FPN features of all cameras and levels.
    pub fn feature_len(&self) -> usize {
        (0..FPN_LEVELS)
            .map(|l| {
                let (h, w) = self.level_hw(l);
                h * w
            })
            .sum::<usize>()
            * self.embed_dims
            * self.cameras
    }

    /// Width of each anchor-encoder branch (pos, size, yaw, vel): SparseDrive's [128,32,32,64] at C=256.
    pub fn box_encoder_dims(&self) -> [usize; 4] {
        let c = self.embed_dims;
        [c / 2, c / 8, c / 8, c / 4]
    }

    /// Layers at which the query fusion runs (`1..L`), i.e. the leading dimension of the
    /// per-layer `fusion.*` tensors.
    pub fn fusion_layers(&self) -> usize {
        self.decoder_layers.saturating_sub(1)
    }

    pub(crate) fn validate(&self, p: &mut Vec<(String, String)>) {
        let mut bad = |k: &str, m: String| p.push((format!("model.{k}"), m));
        if ![18, 34, 50].contains(&self.backbone_depth) {
            bad(
                "backbone_depth",
                format!("must be 18, 34 or 50, got {}", self.backbone_depth),
            );
        }
        if self.cameras == 0 || self.cameras > 6 {
            bad("cameras", format!("must be 1..=6, got {}", self.cameras));
        }
        for (k, v) in [
            ("image_width", self.image_width),
            ("image_height", self.image_height),
        ] {
            if v == 0 || v % 32 != 0 {
                bad(k, format!("must be a positive multiple of 32, got {v}"));
            }
        }
        if self.embed_dims == 0 || !self.embed_dims.is_multiple_of(8) {
            bad(
                "embed_dims",
                format!("must be a positive multiple of 8, got {}", self.embed_dims),
            );
        }
        if self.num_heads == 0 || !self.embed_dims.is_multiple_of(self.num_heads) {
            bad(
                "num_heads",
                format!(
                    "must divide embed_dims ({}), got {}",
                    self.embed_dims, self.num_heads
                ),
            );
        }
        if self.num_groups == 0 || !self.embed_dims.is_multiple_of(self.num_groups) {
            bad(
                "num_groups",
                format!(
                    "must divide embed_dims ({}), got {}",
                    self.embed_dims, self.num_groups
                ),
            );
        }
        if self.decoder_layers < 2 {
            bad(
                "decoder_layers",
                format!(
                    "must be at least 2 (the query fusion runs in layers 1..L), got {}",
                    self.decoder_layers
                ),
            );
        }
        for (k, v) in [
            ("ffn_dims", self.ffn_dims),
            ("det_queries", self.det_queries),
            ("det_temporal", self.det_temporal),
            ("det_classes", self.det_classes),
            ("map_queries", self.map_queries),
            ("map_classes", self.map_classes),
            ("map_points", self.map_points),
            ("plan_num_det", self.plan_num_det),
            ("plan_num_map", self.plan_num_map),
        ] {
            if v == 0 {
                bad(k, "must be positive, got 0".into());
            }
        }
        if self.det_temporal >= self.det_queries {
            bad(
                "det_temporal",
                format!(
                    "must be smaller than det_queries ({}), got {}",
                    self.det_queries, self.det_temporal
                ),
            );
        }
        // torch.topk(k) over the cached agents (temp_cross_gnn) and over all agents (cross_gnn).
        if self.plan_num_det > self.det_temporal {
            bad(
                "plan_num_det",
                format!(
                    "must not exceed det_temporal ({}), the cached agents it selects from, got {}",
                    self.det_temporal, self.plan_num_det
                ),
            );
        }
        if self.plan_num_map > self.map_queries {
            bad(
                "plan_num_map",
                format!(
                    "must not exceed map_queries ({}), got {}",
                    self.map_queries, self.plan_num_map
                ),
            );
        }
        for (k, v) in [
            ("bank_max_time_interval", self.bank_max_time_interval),
            (
                "bank_default_time_interval",
                self.bank_default_time_interval,
            ),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bad(k, format!("must be a positive number of seconds, got {v}"));
            }
        }
        if !(0.0..=1.0).contains(&self.bank_decay) {
            bad(
                "bank_decay",
                format!("must lie in [0, 1], got {}", self.bank_decay),
            );
        }
    }
}

/// `[weights]`: a checkpoint file, or weights generated deterministically from a seed.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct WeightsConfig {
    /// A `.safetensors` checkpoint; when absent the weights are generated from `seed`.
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// Seed of the deterministic weight generator (`aligndrive gen-weights`).
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Accept tensors in the checkpoint that the graph does not use.
    #[serde(default)]
    pub allow_unexpected: bool,
}

fn default_seed() -> u64 {
    20_260_101
}

impl Default for WeightsConfig {
    fn default() -> Self {
        Self {
            path: None,
            seed: default_seed(),
            allow_unexpected: false,
        }
    }
}

impl WeightsConfig {
    pub(crate) fn validate(&self, p: &mut Vec<(String, String)>) {
        if let Some(path) = &self.path
            && path.as_os_str().is_empty()
        {
            p.push((
                "weights.path".into(),
                "is empty: remove the key to use generated weights".into(),
            ));
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::{Config, DEFAULT_TOML, TINY_TOML};

    fn error(text: &str) -> String {
        Config::from_toml_str(text, "t.toml")
            .expect_err("must be refused")
            .to_string()
    }

    #[test]
    fn default_is_the_official_sota_config() {
        let m = Config::from_toml_str(DEFAULT_TOML, "default")
            .unwrap()
            .model;
        assert_eq!(
            (
                m.det_queries,
                m.det_temporal,
                m.det_classes,
                m.det_learnable_points
            ),
            (900, 600, 12, 6)
        );
        assert_eq!((m.map_queries, m.map_points, m.map_classes), (100, 20, 6));
        assert_eq!((m.plan_num_det, m.plan_num_map), (50, 25));
        assert_eq!((m.embed_dims, m.ffn_dims, m.decoder_layers), (256, 1024, 6));
        assert_eq!(m.fusion_layers(), 5);
    }

    #[test]
    fn fusion_selection_bounds_name_key_value_and_bound() {
        let e = error(&TINY_TOML.replacen("plan_num_det = 8", "plan_num_det = 17", 1));
        assert!(e.contains("model.plan_num_det"), "{e}");
        assert!(
            e.contains("det_temporal (16)") && e.contains("got 17"),
            "{e}"
        );
        let e = error(&TINY_TOML.replacen("plan_num_map = 4", "plan_num_map = 9", 1));
        assert!(
            e.contains("model.plan_num_map") && e.contains("map_queries (8)"),
            "{e}"
        );
        assert!(e.contains("got 9"), "{e}");
    }

    #[test]
    fn one_decoder_layer_is_refused() {
        let e = error(&TINY_TOML.replacen("decoder_layers = 3", "decoder_layers = 1", 1));
        assert!(e.contains("model.decoder_layers"), "{e}");
        assert!(e.contains("at least 2") && e.contains("got 1"), "{e}");
    }

    #[test]
    fn removed_hip_ad_keys_are_unknown() {
        for key in [
            "map_temporal = 3",
            "det_static_classes = [4]",
            "motion_modes = 6",
        ] {
            let e = error(&TINY_TOML.replacen("[model]\n", &format!("[model]\n{key}\n"), 1));
            let name = key.split(' ').next().unwrap_or_default();
            assert!(e.contains(name), "{e}");
        }
    }
}
