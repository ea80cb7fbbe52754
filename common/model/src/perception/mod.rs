//! Perception: camera images to agents, map and per-layer queries.
//!
//! The graph follows HiP-AD's unified decoder (spec §8, perception half): ResNet + FPN, then
//! `decoder_layers` blocks over the det and map queries sharing one op list
//! (`head.onedecoder_head.layers.i`), with SparseDrive's temporal instance banks and HiP-AD's
//! motion head at the last block. `docs/perception-graph.md` lists the op order, the shapes,
//! the tensor names and every choice the paper leaves open.
//!
//! Zero-copy contract: [`Perception::forward`] writes every output into caller-provided slices
//! ([`PerceptionOutputs`], usually carved from one shared-memory sample by
//! [`OutputLayout::split`]); the FPN writes its features straight into `features`. All other
//! buffers are allocated in [`Perception::load`]; `forward` allocates nothing in steady state
//! (the kernels' scratch buffers grow once on the first frame).

mod anchor_encoder;
mod anchors;
mod attention;
mod backbone;
mod decoder;
pub(crate) mod deformable;
mod fpn;
mod instance_bank;
pub(crate) mod keypoints;
mod refine;

use aligndrive_config::ModelConfig;
use aligndrive_config::model::FPN_LEVELS;
use aligndrive_nn::{FeatureMaps, Vb};

pub use anchors::{default_det_anchors, default_map_anchors, default_motion_anchors};
use backbone::{Backbone, BackboneScratch};
use decoder::Decoder;
use fpn::{Fpn, FpnScratch};

/// Box state width (`X,Y,Z,W,L,H,SIN_YAW,COS_YAW,VX,VY,VZ`).
pub const BOX_DIM: usize = 11;
/// Decoded box width (`x,y,z,w,l,h,yaw,vx,vy,vz`).
pub const DECODED_BOX_DIM: usize = 10;
/// Fixed key points of the box key-point generator.
pub const BOX_FIXED_POINTS: usize = 7;
/// Fixed heights × learnable points per polyline sample of the map key-point generator.
pub const MAP_POINTS_PER_SAMPLE: usize = 15;

/// Options of the perception graph that come from outside `[model]`.
#[derive(Clone, Debug, PartialEq)]
pub struct PerceptionOptions {
    /// Steps of `motion.traj_5hz` (planning's `horizon + 1`; 16).
    pub traj_steps: usize,
    /// Seconds between `motion.traj_5hz` steps (planning's `step_dt`; 0.2).
    pub traj_dt: f32,
}

impl Default for PerceptionOptions {
    fn default() -> Self {
        Self {
            traj_steps: 16,
            traj_dt: 0.2,
        }
    }
}

impl PerceptionOptions {
    /// From the planning section: `traj_steps = horizon + 1`, `traj_dt = step_dt`.
    pub fn from_planning(p: &aligndrive_config::PlanningConfig) -> Self {
        Self {
            traj_steps: p.steps(),
            traj_dt: p.step_dt,
        }
    }
}

/// Errors of [`Perception::forward`] and [`OutputLayout::split`]: bad caller buffers or inputs.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PerceptionError {
    /// An input slice has the wrong length.
    #[error("input `{name}` has {got} values, expected {expected} (shape {shape:?})")]
    InputSize {
        /// Input name.
        name: &'static str,
        /// Values given.
        got: usize,
        /// Values expected.
        expected: usize,
        /// Expected shape.
        shape: Vec<usize>,
    },
    /// An output slice has the wrong length.
    #[error("output `{name}` has {got} values, expected {expected} (shape {shape:?})")]
    OutputSize {
        /// Output name.
        name: &'static str,
        /// Values given.
        got: usize,
        /// Values expected.
        expected: usize,
        /// Expected shape.
        shape: Vec<usize>,
    },
    /// The flat output buffer is shorter than the layout.
    #[error("output buffer has {got} values, the layout needs {expected}")]
    BufferSize {
        /// Values given.
        got: usize,
        /// Values needed.
        expected: usize,
    },
    /// `lidar2global` is not finite or not invertible.
    #[error("lidar2global is not a finite invertible 4x4 matrix")]
    BadPose,
    /// The timestamp is NaN or infinite.
    #[error("timestamp {0} is not finite")]
    BadTimestamp(f64),
}

/// One frame's inputs, as flat row-major views (batch size 1).
#[derive(Clone, Copy, Debug)]
pub struct PerceptionInput<'a> {
    /// Normalised images `[Ncam, 3, H, W]` (RGB, `(x − mean)/std`).
    pub images: &'a [f32],
    /// `projection_mat` per camera `[Ncam, 4, 4]`: lidar → image pixels of the network input.
    pub projection: &'a [f32],
    /// Ego pose `lidar2global [4, 4]`.
    pub lidar2global: &'a [f32],
    /// Seconds (monotonic); the instance bank uses differences.
    pub timestamp: f64,
}

/// Names of the outputs, in layout order (`features` first so it can sit at the sample start).
pub const OUTPUT_NAMES: [&str; 20] = [
    "features",
    "det.layer_feat",
    "det.layer_embed",
    "map.layer_feat",
    "map.layer_embed",
    "det.anchor",
    "det.cls",
    "det.quality",
    "det.score",
    "det.boxes",
    "det.final_feat",
    "det.final_embed",
    "motion.traj",
    "motion.cls",
    "motion.traj_5hz",
    "map.polylines",
    "map.cls",
    "map.score",
    "map.final_feat",
    "map.final_embed",
];

/// One named tensor of an [`OutputLayout`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OutputEntry {
    /// Name (see [`OUTPUT_NAMES`]).
    pub name: &'static str,
    /// Shape, outermost first.
    pub shape: Vec<usize>,
    /// Offset (in f32 values) into the flat buffer.
    pub offset: usize,
    /// Number of values.
    pub len: usize,
}

/// Named offsets of every perception output inside one flat `[f32]` buffer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OutputLayout {
    entries: Vec<OutputEntry>,
    total: usize,
}

impl OutputLayout {
    /// The layout for a model config (shapes in `docs/perception-graph.md`).
    pub fn new(cfg: &ModelConfig, opts: &PerceptionOptions) -> Self {
        let c = cfg.embed_dims;
        let (na, nm, l) = (cfg.det_queries, cfg.map_queries, cfg.decoder_layers);
        let shapes: [Vec<usize>; 20] = [
            vec![cfg.feature_len()],
            vec![l, na, c],
            vec![l, na, c],
            vec![l, nm, c],
            vec![l, nm, c],
            vec![na, BOX_DIM],
            vec![na, cfg.det_classes],
            vec![na, 2],
            vec![na],
            vec![na, DECODED_BOX_DIM],
            vec![na, c],
            vec![na, c],
            vec![na, cfg.motion_modes, cfg.motion_steps, 2],
            vec![na, cfg.motion_modes],
            vec![na, opts.traj_steps, 2],
            vec![nm, cfg.map_points, 2],
            vec![nm, cfg.map_classes],
            vec![nm],
            vec![nm, c],
            vec![nm, c],
        ];
        let mut offset = 0;
        let entries = OUTPUT_NAMES
            .iter()
            .zip(shapes)
            .map(|(&name, shape)| {
                let len = shape.iter().product();
                let e = OutputEntry {
                    name,
                    shape,
                    offset,
                    len,
                };
                offset += len;
                e
            })
            .collect();
        Self {
            entries,
            total: offset,
        }
    }

    /// Total number of f32 values.
    pub fn total_len(&self) -> usize {
        self.total
    }

    /// Every output in layout order.
    pub fn entries(&self) -> &[OutputEntry] {
        &self.entries
    }

    /// The entry called `name`.
    pub fn entry(&self, name: &str) -> Option<&OutputEntry> {
        self.entries.iter().find(|e| e.name == name)
    }

    /// Carves the named views out of `buf` (which must hold at least [`Self::total_len`] values).
    pub fn split<'a>(&self, buf: &'a mut [f32]) -> Result<PerceptionOutputs<'a>, PerceptionError> {
        if buf.len() < self.total {
            return Err(PerceptionError::BufferSize {
                got: buf.len(),
                expected: self.total,
            });
        }
        // Carve the views off the front one entry at a time (no per-frame allocation). The
        // order below is OUTPUT_NAMES's; `new` builds exactly 20 entries, whose lengths sum to
        // `total`, so every `split_at_mut` is in bounds.
        let mut rest = &mut buf[..self.total];
        let mut lens = self.entries.iter().map(|e| e.len);
        let mut next = || -> &'a mut [f32] {
            let len = lens.next().unwrap_or(0);
            let (head, tail) = std::mem::take(&mut rest).split_at_mut(len);
            rest = tail;
            head
        };
        Ok(PerceptionOutputs {
            features: next(),
            det_layer_feat: next(),
            det_layer_embed: next(),
            map_layer_feat: next(),
            map_layer_embed: next(),
            det_anchor: next(),
            det_cls: next(),
            det_quality: next(),
            det_score: next(),
            det_boxes: next(),
            det_final_feat: next(),
            det_final_embed: next(),
            motion_traj: next(),
            motion_cls: next(),
            motion_traj_5hz: next(),
            map_polylines: next(),
            map_cls: next(),
            map_score: next(),
            map_final_feat: next(),
            map_final_embed: next(),
        })
    }
}

/// Caller-provided output views (row-major; shapes in [`OutputLayout`]).
#[derive(Debug, Default)]
pub struct PerceptionOutputs<'a> {
    /// FPN features of every camera and level: per camera, per level `[C, H_l, W_l]`.
    pub features: &'a mut [f32],
    /// Det features before each block's inter_gnn `[L, Na, C]` (the plan attends to them).
    pub det_layer_feat: &'a mut [f32],
    /// Det anchor embeddings before each block's inter_gnn `[L, Na, C]`.
    pub det_layer_embed: &'a mut [f32],
    /// Map features before each block's inter_gnn `[L, Nm, C]`.
    pub map_layer_feat: &'a mut [f32],
    /// Map anchor embeddings before each block's inter_gnn `[L, Nm, C]`.
    pub map_layer_embed: &'a mut [f32],
    /// Final box states `[Na, 11]`.
    pub det_anchor: &'a mut [f32],
    /// Final class logits `[Na, det_classes]`.
    pub det_cls: &'a mut [f32],
    /// Final quality logits (centerness, yawness) `[Na, 2]`.
    pub det_quality: &'a mut [f32],
    /// `max σ(cls) · σ(centerness)` `[Na]`.
    pub det_score: &'a mut [f32],
    /// Decoded boxes `[Na, 10]`: xyz, exp(wlh), yaw, vxyz.
    pub det_boxes: &'a mut [f32],
    /// Final det features `[Na, C]`.
    pub det_final_feat: &'a mut [f32],
    /// Anchor embedding of the final boxes `[Na, C]`.
    pub det_final_embed: &'a mut [f32],
    /// Agent trajectories in the lidar frame `[Na, modes, steps, 2]` (absolute positions).
    pub motion_traj: &'a mut [f32],
    /// Mode logits `[Na, modes]`.
    pub motion_cls: &'a mut [f32],
    /// Top-1 mode resampled at `traj_dt` with t=0 the box centre `[Na, traj_steps, 2]`.
    pub motion_traj_5hz: &'a mut [f32],
    /// Final polylines `[Nm, map_points, 2]`.
    pub map_polylines: &'a mut [f32],
    /// Map class logits `[Nm, map_classes]`.
    pub map_cls: &'a mut [f32],
    /// `max σ(cls)` `[Nm]`.
    pub map_score: &'a mut [f32],
    /// Final map features `[Nm, C]`.
    pub map_final_feat: &'a mut [f32],
    /// Anchor embedding of the final polylines `[Nm, C]`.
    pub map_final_embed: &'a mut [f32],
}

impl PerceptionOutputs<'_> {
    /// The view called `name` (read-only), if any.
    pub fn get(&self, name: &str) -> Option<&[f32]> {
        self.views()
            .into_iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v)
    }

    fn views(&self) -> [(&'static str, &[f32]); 20] {
        [
            ("features", self.features),
            ("det.layer_feat", self.det_layer_feat),
            ("det.layer_embed", self.det_layer_embed),
            ("map.layer_feat", self.map_layer_feat),
            ("map.layer_embed", self.map_layer_embed),
            ("det.anchor", self.det_anchor),
            ("det.cls", self.det_cls),
            ("det.quality", self.det_quality),
            ("det.score", self.det_score),
            ("det.boxes", self.det_boxes),
            ("det.final_feat", self.det_final_feat),
            ("det.final_embed", self.det_final_embed),
            ("motion.traj", self.motion_traj),
            ("motion.cls", self.motion_cls),
            ("motion.traj_5hz", self.motion_traj_5hz),
            ("map.polylines", self.map_polylines),
            ("map.cls", self.map_cls),
            ("map.score", self.map_score),
            ("map.final_feat", self.map_final_feat),
            ("map.final_embed", self.map_final_embed),
        ]
    }

    /// Checks every view's length against `layout`.
    pub fn check(&self, layout: &OutputLayout) -> Result<(), PerceptionError> {
        for ((name, v), e) in self.views().into_iter().zip(layout.entries()) {
            if v.len() != e.len {
                return Err(PerceptionError::OutputSize {
                    name,
                    got: v.len(),
                    expected: e.len,
                    shape: e.shape.clone(),
                });
            }
        }
        Ok(())
    }
}

/// Sizes derived once from [`ModelConfig`] (plain numbers, shared by every block).
#[derive(Clone, Debug)]
pub(crate) struct Dims {
    pub c: usize,
    pub heads: usize,
    pub groups: usize,
    pub layers: usize,
    pub ncam: usize,
    pub img_h: usize,
    pub img_w: usize,
    pub level_hw: [(usize, usize); FPN_LEVELS],
    pub na: usize,
    pub det_temporal: usize,
    pub det_classes: usize,
    pub det_static: Vec<usize>,
    pub det_learnable: usize,
    pub nm: usize,
    pub map_temporal: usize,
    pub map_points: usize,
    pub map_classes: usize,
    pub modes: usize,
    pub steps: usize,
    pub motion_interval: f32,
    pub decay: f32,
    pub max_dt: f32,
    pub default_dt: f32,
    pub traj_steps: usize,
    pub traj_dt: f32,
}

impl Dims {
    pub(crate) fn new(cfg: &ModelConfig, opts: &PerceptionOptions) -> Self {
        Self {
            c: cfg.embed_dims,
            heads: cfg.num_heads,
            groups: cfg.num_groups,
            layers: cfg.decoder_layers,
            ncam: cfg.cameras,
            img_h: cfg.image_height,
            img_w: cfg.image_width,
            level_hw: std::array::from_fn(|l| cfg.level_hw(l)),
            na: cfg.det_queries,
            det_temporal: cfg.det_temporal,
            det_classes: cfg.det_classes,
            det_static: cfg.det_static_classes.clone(),
            det_learnable: cfg.det_learnable_points,
            nm: cfg.map_queries,
            map_temporal: cfg.map_temporal,
            map_points: cfg.map_points,
            map_classes: cfg.map_classes,
            modes: cfg.motion_modes,
            steps: cfg.motion_steps,
            motion_interval: cfg.motion_interval,
            decay: cfg.bank_decay,
            max_dt: cfg.bank_max_time_interval,
            default_dt: cfg.bank_default_time_interval,
            traj_steps: opts.traj_steps,
            traj_dt: opts.traj_dt,
        }
    }

    /// Floats of one camera's FPN features (all levels).
    pub(crate) fn features_per_camera(&self) -> usize {
        self.level_hw.iter().map(|&(h, w)| h * w).sum::<usize>() * self.c
    }
}

/// The perception graph with its instance-bank state and every work buffer.
#[derive(Debug)]
pub struct Perception {
    dims: Dims,
    layout: OutputLayout,
    backbone: Backbone,
    fpn: Fpn,
    decoder: Decoder,
    backbone_scratch: BackboneScratch,
    fpn_scratch: FpnScratch,
    maps: FeatureMaps,
}

impl Perception {
    /// Builds the graph from `vb` (the checkpoint root) with default [`PerceptionOptions`].
    ///
    /// Never fails: weight problems are collected by `vb` and reported by `vb.finish(..)`,
    /// which the caller must check before running the graph.
    pub fn load(cfg: &ModelConfig, vb: &Vb) -> Self {
        Self::load_with(cfg, &PerceptionOptions::default(), vb)
    }

    /// [`Self::load`] with explicit options.
    pub fn load_with(cfg: &ModelConfig, opts: &PerceptionOptions, vb: &Vb) -> Self {
        let dims = Dims::new(cfg, opts);
        let backbone = Backbone::load(&vb.pp("img_backbone"), cfg.backbone_depth);
        let fpn = Fpn::load(&vb.pp("img_neck"), &backbone.out_channels(), dims.c);
        let decoder = Decoder::load(&vb.pp("head").pp("onedecoder_head"), &dims);
        let backbone_scratch = BackboneScratch::new(&backbone, dims.img_h, dims.img_w);
        let fpn_scratch = FpnScratch::new(&dims);
        let maps = FeatureMaps::new(dims.ncam, dims.c, &dims.level_hw);
        Self {
            layout: OutputLayout::new(cfg, opts),
            dims,
            backbone,
            fpn,
            decoder,
            backbone_scratch,
            fpn_scratch,
            maps,
        }
    }

    /// The output layout this graph writes.
    pub fn layout(&self) -> &OutputLayout {
        &self.layout
    }

    /// Forgets the temporal memory (next frame behaves like the first).
    pub fn reset(&mut self) {
        self.decoder.reset();
    }

    /// Runs one frame: writes every output into `out` and updates the instance banks.
    ///
    /// Allocates nothing in steady state. On error nothing is computed and the banks are left
    /// untouched.
    pub fn forward(
        &mut self,
        input: &PerceptionInput<'_>,
        out: &mut PerceptionOutputs<'_>,
    ) -> Result<(), PerceptionError> {
        let d = &self.dims;
        let checks: [(&'static str, usize, [usize; 4]); 3] = [
            ("images", input.images.len(), [d.ncam, 3, d.img_h, d.img_w]),
            ("projection", input.projection.len(), [d.ncam, 4, 4, 1]),
            ("lidar2global", input.lidar2global.len(), [4, 4, 1, 1]),
        ];
        for (name, got, shape) in checks {
            let expected = shape.iter().product();
            if got != expected {
                let rank = if name == "images" {
                    4
                } else if name == "projection" {
                    3
                } else {
                    2
                };
                return Err(PerceptionError::InputSize {
                    name,
                    got,
                    expected,
                    shape: shape[..rank].to_vec(),
                });
            }
        }
        if !input.timestamp.is_finite() {
            return Err(PerceptionError::BadTimestamp(input.timestamp));
        }
        out.check(&self.layout)?;
        let l2g =
            instance_bank::Pose::from_slice(input.lidar2global).ok_or(PerceptionError::BadPose)?;

        let per_img = 3 * d.img_h * d.img_w;
        let per_cam = d.features_per_camera();
        for cam in 0..d.ncam {
            {
                let _s = tracing::info_span!("backbone", cam).entered();
                let img = &input.images[cam * per_img..(cam + 1) * per_img];
                self.backbone
                    .forward(img, d.img_h, d.img_w, &mut self.backbone_scratch);
            }
            let _s = tracing::info_span!("fpn", cam).entered();
            let dst = &mut out.features[cam * per_cam..(cam + 1) * per_cam];
            self.fpn
                .forward(&self.backbone_scratch, &mut self.fpn_scratch, dst);
            let mut off = 0;
            for (l, &(h, w)) in d.level_hw.iter().enumerate() {
                let n = d.c * h * w;
                self.maps.set_camera_level(cam, l, &dst[off..off + n]);
                off += n;
            }
        }
        self.decoder.forward(&self.maps, input, &l2g, out);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_contiguous_and_split_matches() {
        let cfg = aligndrive_config::Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny")
            .expect("tiny");
        let layout = OutputLayout::new(&cfg.model, &PerceptionOptions::default());
        let mut off = 0;
        for e in layout.entries() {
            assert_eq!(e.offset, off, "{}", e.name);
            assert_eq!(e.len, e.shape.iter().product::<usize>());
            off += e.len;
        }
        assert_eq!(off, layout.total_len());
        assert_eq!(
            layout.entry("features").map(|e| e.len),
            Some(cfg.model.feature_len())
        );
        let mut buf = vec![0.0; layout.total_len()];
        let out = layout.split(&mut buf).expect("split");
        out.check(&layout).expect("lengths");
        assert_eq!(
            out.get("motion.traj_5hz").map(<[f32]>::len),
            Some(32 * 16 * 2)
        );
        let mut short = vec![0.0; 3];
        assert!(matches!(
            layout.split(&mut short),
            Err(PerceptionError::BufferSize { .. })
        ));
    }
}
