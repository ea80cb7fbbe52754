//! `[model]` and `[weights]`: the perception graph's sizes and where the weights come from.
//!
//! Defaults are the paper's (AlignDrive, ResNet-50, 6 cameras of 640x352, C=256, 900 agent and
//! 100 map queries, L=6) with the spec's choices where the paper is silent (see
//! `docs/perception-graph.md`).

use std::path::PathBuf;

use serde::Deserialize;

/// Sizes and hyper-parameters of the perception graph (shared by every stage).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// ResNet depth: 18, 34 or 50.
    pub backbone_depth: usize,
    /// Number of camera views (order FRONT, FRONT_LEFT, FRONT_RIGHT, BACK, BACK_LEFT, BACK_RIGHT).
    pub cameras: usize,
    /// Network input width in pixels (multiple of 32).
    pub image_width: usize,
    /// Network input height in pixels (multiple of 32).
    pub image_height: usize,
    /// Feature width C of the FPN and of every query.
    pub embed_dims: usize,
    /// Attention heads of every multi-head attention.
    pub num_heads: usize,
    /// Groups of the deformable aggregation (channels per group = C / groups).
    pub num_groups: usize,
    /// Decoder blocks L (shared by perception and the drive-path predictor).
    pub decoder_layers: usize,
    /// Agent (detection) queries N_a.
    pub det_queries: usize,
    /// Agent queries carried over between frames by the instance bank.
    pub det_temporal: usize,
    /// Agent classes.
    pub det_classes: usize,
    /// Classes whose cached velocity is zeroed (HiP-AD: traffic sign, cone, light).
    #[serde(default)]
    pub det_static_classes: Vec<usize>,
    /// Learnable key points per agent in the deformable aggregation (plus 7 fixed ones).
    #[serde(default = "default_det_learnable_points")]
    pub det_learnable_points: usize,
    /// Map queries N_m.
    pub map_queries: usize,
    /// Map queries carried over between frames.
    pub map_temporal: usize,
    /// Points per map polyline.
    pub map_points: usize,
    /// Map element classes.
    pub map_classes: usize,
    /// Motion modes per agent.
    pub motion_modes: usize,
    /// Motion steps per mode (at `motion_interval` seconds).
    pub motion_steps: usize,
    /// Seconds between motion steps (HiP-AD: 0.5 s, 2 Hz).
    #[serde(default = "default_motion_interval")]
    pub motion_interval: f32,
    /// Instance-bank confidence decay per frame.
    #[serde(default = "default_bank_decay")]
    pub bank_decay: f32,
    /// Largest frame gap (s) over which the bank keeps its memory.
    #[serde(default = "default_bank_max_time_interval")]
    pub bank_max_time_interval: f32,
    /// Time interval (s) used for the velocity refinement when none is known.
    #[serde(default = "default_bank_default_time_interval")]
    pub bank_default_time_interval: f32,
}

fn default_det_learnable_points() -> usize {
    6
}
fn default_motion_interval() -> f32 {
    0.5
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
        if self.decoder_layers < 1 {
            bad("decoder_layers", "must be at least 1".into());
        }
        for (k, n, t) in [
            ("det_temporal", self.det_queries, self.det_temporal),
            ("map_temporal", self.map_queries, self.map_temporal),
        ] {
            if t >= n {
                bad(
                    k,
                    format!("must be smaller than the query count {n}, got {t}"),
                );
            }
        }
        for (k, v) in [
            ("det_queries", self.det_queries),
            ("map_queries", self.map_queries),
            ("det_classes", self.det_classes),
            ("map_classes", self.map_classes),
            ("map_points", self.map_points),
            ("motion_modes", self.motion_modes),
            ("motion_steps", self.motion_steps),
        ] {
            if v == 0 {
                bad(k, "must be positive".into());
            }
        }
        if let Some(c) = self
            .det_static_classes
            .iter()
            .find(|&&c| c >= self.det_classes)
        {
            bad(
                "det_static_classes",
                format!("class {c} is out of range 0..{}", self.det_classes),
            );
        }
        for (k, v) in [
            ("motion_interval", self.motion_interval),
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
