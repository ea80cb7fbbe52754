//! Perception: camera images to agents, map and the fusion tensors of the drive-path head.
//!
//! The official AlignDrive graph up to and including the query fusion
//! (`YanhaoWu/AlignDrive projects_sp/mmdet3d_plugin/models/unified_head.py UnifiedHead.forward`):
//! ResNet + FPN (`img_backbone`, `img_neck`), then L decoder layers of the agent head
//! `head.det_head` ([`det_head`]) and the map head `head.map_head` ([`map_head`]), each split at
//! its deformable op, with the perception side of `head.fusion_model` ([`fusion`]) between the
//! halves of layers 1..L−1. `docs/perception-graph.md` lists the op order, shapes, names,
//! sources and every quirk reproduced.
//!
//! Zero-copy contract: [`Perception::forward`] writes every output into caller-provided slices
//! ([`PerceptionOutputs`], usually carved from one shared-memory sample by
//! [`OutputLayout::split`]); the FPN writes its features straight into `features`, the fusion its
//! selections straight into `fusion.*`. All other buffers are allocated in [`Perception::load`];
//! `forward` allocates nothing in steady state (the kernels' scratch buffers grow once on the
//! first frame).

mod anchor_encoder;
mod anchors;
mod attention;
mod backbone;
pub(crate) mod deformable;
mod det_head;
mod fpn;
mod fusion;
mod instance_bank;
pub(crate) mod keypoints;
mod map_head;
mod outputs;
mod refine;
mod trace;
mod unified;

use aligndrive_config::ModelConfig;
use aligndrive_config::model::{DET_TRAJ_STEPS, FPN_LEVELS};
use aligndrive_nn::{FeatureGeometry, FfnScratch, Precision, Vb, WinogradTile};

pub use anchors::{default_det_anchors, default_map_anchors};
pub use outputs::{OUTPUT_NAMES, OutputEntry, OutputLayout, PerceptionOutputs};
pub use trace::{PerceptionTrace, TraceEntry};

use anchor_encoder::EncScratch;
use attention::AttnBufs;
use backbone::{Backbone, BackboneScratch};
use deformable::DfaScratch;
use fpn::{Fpn, FpnScratch};
use refine::RefineScratch;
use unified::Heads;

/// Box state width (`X,Y,Z,W,L,H,SIN_YAW,COS_YAW,VX,VY,VZ`).
pub const BOX_DIM: usize = 11;
/// Decoded box width (`x,y,z,w,l,h,yaw,vx,vy,vz`).
pub const DECODED_BOX_DIM: usize = 10;
/// Fixed key points of the box key-point generator.
pub const BOX_FIXED_POINTS: usize = 7;
/// Fixed heights × learnable points per polyline sample of the map key-point generator.
pub const MAP_POINTS_PER_SAMPLE: usize = 15;
/// Steps of `det.traj` (re-exported from the config: the official 6 × 0.5 s).
pub const TRAJ_STEPS: usize = DET_TRAJ_STEPS;

/// Whether checkpoint tensor `name` belongs to the perception process: `img_backbone.*`,
/// `img_neck.*`, `head.det_head.*`, `head.map_head.*` and the fusion's agent_cross_map and its
/// norm, `head.fusion_model.layers.{6(b−1)+4, 6(b−1)+5}.*` (the rest of `head.fusion_model` is
/// the drive-path process's).
pub fn is_perception_tensor(name: &str) -> bool {
    const PREFIXES: [&str; 4] = [
        "img_backbone.",
        "img_neck.",
        "head.det_head.",
        "head.map_head.",
    ];
    if PREFIXES.iter().any(|p| name.starts_with(p)) {
        return true;
    }
    name.strip_prefix("head.fusion_model.layers.")
        .and_then(|r| r.split('.').next())
        .and_then(|i| i.parse::<usize>().ok())
        .is_some_and(|i| i % 6 == 4 || i % 6 == 5)
}

/// Errors of [`Perception::load`], [`Perception::forward`] and [`OutputLayout::split`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PerceptionError {
    /// A model size the graph cannot run with (config validation refuses it too).
    #[error("model.{key} = {value} is out of range: {bound}")]
    Config {
        /// `[model]` key.
        key: &'static str,
        /// Its value.
        value: usize,
        /// The rule it breaks.
        bound: String,
    },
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
    /// Seconds (the camera's; the det bank uses differences: 0.1 s at the official 10 Hz).
    pub timestamp: f64,
}

/// Sizes derived once from [`ModelConfig`] (plain numbers, shared by every head).
#[derive(Clone, Debug)]
pub(crate) struct Dims {
    pub c: usize,
    pub heads: usize,
    pub groups: usize,
    pub ffn: usize,
    pub layers: usize,
    pub ncam: usize,
    pub img_h: usize,
    pub img_w: usize,
    pub level_hw: [(usize, usize); FPN_LEVELS],
    pub na: usize,
    pub det_temporal: usize,
    pub det_classes: usize,
    pub det_learnable: usize,
    pub nm: usize,
    pub map_points: usize,
    pub map_classes: usize,
    pub fa: usize,
    pub fm: usize,
    pub decay: f32,
    pub max_dt: f32,
    pub default_dt: f32,
    /// `[model].precision`, resolved: the convs and the heads' FFNs run at it.
    pub precision: Precision,
}

impl Dims {
    /// Checks the sizes the graph relies on (the config's validation checks the same rules;
    /// this guards a hand-built [`ModelConfig`]) and derives the dims.
    pub(crate) fn new(cfg: &ModelConfig) -> Result<Self, PerceptionError> {
        let bad = |key: &'static str, value: usize, bound: String| {
            Err(PerceptionError::Config { key, value, bound })
        };
        let c = cfg.embed_dims;
        if c == 0 || !c.is_multiple_of(8) {
            return bad("embed_dims", c, "a positive multiple of 8".into());
        }
        for (key, v) in [("num_heads", cfg.num_heads), ("num_groups", cfg.num_groups)] {
            if v == 0 || !c.is_multiple_of(v) {
                return bad(key, v, format!("must divide embed_dims = {c}"));
            }
        }
        if cfg.decoder_layers < 2 {
            return bad("decoder_layers", cfg.decoder_layers, "at least 2".into());
        }
        for (key, v) in [
            ("cameras", cfg.cameras),
            ("ffn_dims", cfg.ffn_dims),
            ("det_classes", cfg.det_classes),
            ("map_classes", cfg.map_classes),
            ("map_points", cfg.map_points),
            ("plan_num_det", cfg.plan_num_det),
            ("plan_num_map", cfg.plan_num_map),
        ] {
            if v == 0 {
                return bad(key, v, "must be positive".into());
            }
        }
        for (key, v) in [
            ("image_width", cfg.image_width),
            ("image_height", cfg.image_height),
        ] {
            if v == 0 || !v.is_multiple_of(32) {
                return bad(key, v, "a positive multiple of 32".into());
            }
        }
        if cfg.det_temporal == 0 || cfg.det_temporal >= cfg.det_queries {
            return bad(
                "det_temporal",
                cfg.det_temporal,
                format!("1..det_queries (= {})", cfg.det_queries),
            );
        }
        if cfg.plan_num_det > cfg.det_temporal {
            return bad(
                "plan_num_det",
                cfg.plan_num_det,
                format!("at most det_temporal = {}", cfg.det_temporal),
            );
        }
        if cfg.plan_num_map > cfg.map_queries {
            return bad(
                "plan_num_map",
                cfg.plan_num_map,
                format!("at most map_queries = {}", cfg.map_queries),
            );
        }
        Ok(Self {
            c,
            heads: cfg.num_heads,
            groups: cfg.num_groups,
            ffn: cfg.ffn_dims,
            layers: cfg.decoder_layers,
            ncam: cfg.cameras,
            img_h: cfg.image_height,
            img_w: cfg.image_width,
            level_hw: std::array::from_fn(|l| cfg.level_hw(l)),
            na: cfg.det_queries,
            det_temporal: cfg.det_temporal,
            det_classes: cfg.det_classes,
            det_learnable: cfg.det_learnable_points,
            nm: cfg.map_queries,
            map_points: cfg.map_points,
            map_classes: cfg.map_classes,
            fa: cfg.plan_num_det,
            fm: cfg.plan_num_map,
            decay: cfg.bank_decay,
            max_dt: cfg.bank_max_time_interval,
            default_dt: cfg.bank_default_time_interval,
            precision: crate::precision(cfg),
        })
    }
}

/// Kernel scratch shared by every op of both heads (grown once on the first frame).
#[derive(Debug, Default)]
pub(crate) struct Scratch {
    pub attn: AttnBufs,
    pub dfa: DfaScratch,
    pub enc: EncScratch,
    pub refine: RefineScratch,
    pub ffn: FfnScratch,
}

/// The perception graph with its instance-bank state and every work buffer.
#[derive(Debug)]
pub struct Perception {
    dims: Dims,
    layout: OutputLayout,
    backbone: Backbone,
    fpn: Fpn,
    heads: Heads,
    backbone_scratch: BackboneScratch,
    fpn_scratch: FpnScratch,
    /// Where each camera's and level's channels-last map sits in the `features` output.
    geometry: FeatureGeometry,
}

impl Perception {
    /// Builds the graph from the checkpoint ROOT `vb`: `img_backbone.*`, `img_neck.*`,
    /// `head.det_head.*`, `head.map_head.*` and `head.fusion_model.layers.{6(b−1)+4,+5}.*`
    /// (official names and shapes at `cfg`). Traces the number of tensors and parameters it
    /// requested.
    ///
    /// Weight problems are collected by `vb` and reported by `vb.finish(..)`, which the caller
    /// must check before running the graph; an `Err` here means sizes the graph cannot run with.
    pub fn load(vb: &Vb, cfg: &ModelConfig) -> Result<Self, PerceptionError> {
        let dims = Dims::new(cfg)?;
        let precision = dims.precision;
        let large_map_tile = match cfg.winograd {
            aligndrive_config::Winograd::F4 => WinogradTile::F4,
            aligndrive_config::Winograd::F2 => WinogradTile::F2,
        };
        let backbone = Backbone::load(
            &vb.pp("img_backbone"),
            cfg.backbone_depth,
            precision,
            large_map_tile,
        );
        let fpn = Fpn::load(
            &vb.pp("img_neck"),
            &backbone.out_channels(),
            dims.c,
            precision,
            large_map_tile,
        );
        let heads = Heads::load(vb, &dims);
        let (tensors, parameters) = vb.source().resolved_count(is_perception_tensor);
        tracing::info!(
            tensors,
            parameters,
            "perception loaded (img_backbone, img_neck, head.det_head, head.map_head, \
             head.fusion_model agent_cross_map)"
        );
        let backbone_scratch = BackboneScratch::new(&backbone, dims.ncam, dims.img_h, dims.img_w);
        let fpn_scratch = FpnScratch::new(&dims);
        let geometry = FeatureGeometry::new(dims.ncam, dims.c, &dims.level_hw);
        Ok(Self {
            layout: OutputLayout::new(cfg),
            dims,
            backbone,
            fpn,
            heads,
            backbone_scratch,
            fpn_scratch,
            geometry,
        })
    }

    /// Where each camera's and level's channels-last FPN map sits in the `features` output.
    pub fn feature_geometry(&self) -> &FeatureGeometry {
        &self.geometry
    }

    /// The output layout this graph writes.
    pub fn layout(&self) -> &OutputLayout {
        &self.layout
    }

    /// Forgets the temporal memory (next frame behaves like the first).
    pub fn reset(&mut self) {
        self.heads.reset();
    }

    /// Runs one frame: writes every output into `out` and updates the det instance bank.
    ///
    /// Allocates nothing in steady state. On error nothing is computed and the bank is left
    /// untouched.
    pub fn forward(
        &mut self,
        input: &PerceptionInput<'_>,
        out: &mut PerceptionOutputs<'_>,
    ) -> Result<(), PerceptionError> {
        self.run(input, out, None, true)
    }

    /// [`Self::forward`] that, with `learn = false`, leaves the temporal memory exactly as it
    /// was (the frame is computed on the memory, then the memory is put back): the stage's
    /// rule for an invalid input, so that the next frame equals a run without this one.
    /// Allocates nothing.
    pub fn forward_learning(
        &mut self,
        input: &PerceptionInput<'_>,
        out: &mut PerceptionOutputs<'_>,
        learn: bool,
    ) -> Result<(), PerceptionError> {
        self.run(input, out, None, learn)
    }

    /// [`Self::forward`] that also records the per-layer intermediates into `trace` (cleared
    /// first; allocates): the `dbg.*` keys of the reference export.
    pub fn forward_traced(
        &mut self,
        input: &PerceptionInput<'_>,
        out: &mut PerceptionOutputs<'_>,
        trace: &mut PerceptionTrace,
    ) -> Result<(), PerceptionError> {
        trace.clear();
        self.run(input, out, Some(trace), true)
    }

    fn run(
        &mut self,
        input: &PerceptionInput<'_>,
        out: &mut PerceptionOutputs<'_>,
        trace: Option<&mut PerceptionTrace>,
        learn: bool,
    ) -> Result<(), PerceptionError> {
        let d = &self.dims;
        let checks: [(&'static str, usize, &[usize]); 3] = [
            ("images", input.images.len(), &[d.ncam, 3, d.img_h, d.img_w]),
            ("projection", input.projection.len(), &[d.ncam, 4, 4]),
            ("lidar2global", input.lidar2global.len(), &[4, 4]),
        ];
        for (name, got, shape) in checks {
            let expected = shape.iter().product();
            if got != expected {
                return Err(PerceptionError::InputSize {
                    name,
                    got,
                    expected,
                    shape: shape.to_vec(),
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
        // The FPN writes the sample's `features` once, channels-last (the sampler's layout);
        // the heads then sample that memory in place.
        let features = std::mem::take(&mut out.features);
        // The early trunk camera by camera, the late trunk on all cameras at once
        // (`backbone::BATCHED_FROM`), then the FPN camera by camera.
        for cam in 0..d.ncam {
            let _s = tracing::info_span!("backbone", cam).entered();
            let img = &input.images[cam * per_img..(cam + 1) * per_img];
            self.backbone
                .forward_camera(img, d.img_h, d.img_w, cam, &mut self.backbone_scratch);
        }
        {
            let _s = tracing::info_span!("backbone", cam = "all").entered();
            self.backbone
                .forward_batched(d.ncam, &mut self.backbone_scratch);
        }
        for cam in 0..d.ncam {
            let _s = tracing::info_span!("fpn", cam).entered();
            self.fpn.forward(
                &self.backbone_scratch,
                &mut self.fpn_scratch,
                &self.geometry,
                cam,
                features,
            );
        }
        let r = match self.geometry.view(features) {
            Some(maps) => {
                if !learn {
                    self.heads.save_memory();
                }
                self.heads.forward(&maps, input, &l2g, out, trace);
                if !learn {
                    self.heads.restore_memory();
                }
                Ok(())
            }
            None => Err(PerceptionError::OutputSize {
                name: "features",
                got: features.len(),
                expected: self.geometry.len(),
                shape: vec![self.geometry.len()],
            }),
        };
        out.features = features;
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> ModelConfig {
        aligndrive_config::Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny")
            .expect("tiny")
            .model
    }

    #[test]
    fn unusable_sizes_are_refused_at_load_by_name() {
        let src = aligndrive_nn::WeightSource::generator(1);
        let mut m = tiny();
        m.plan_num_det = m.det_temporal + 1;
        let e = Perception::load(&src.root(), &m).expect_err("refused");
        let msg = e.to_string();
        assert!(msg.contains("model.plan_num_det = 17"), "{msg}");
        assert!(msg.contains("det_temporal = 16"), "{msg}");
        let mut m = tiny();
        m.decoder_layers = 1;
        assert!(matches!(
            Perception::load(&src.root(), &m),
            Err(PerceptionError::Config {
                key: "decoder_layers",
                value: 1,
                ..
            })
        ));
    }

    #[test]
    fn loads_exactly_the_official_tensor_set_at_tiny() {
        let src = aligndrive_nn::WeightSource::generator(1);
        let m = tiny();
        let p = Perception::load(&src.root(), &m).expect("load");
        let report = src.finish(false).expect("weights");
        let names: Vec<String> = src.resolved_tensors().into_iter().map(|t| t.0).collect();
        assert!(names.iter().all(|n| is_perception_tensor(n)), "{names:?}");
        assert!(!is_perception_tensor(
            "head.fusion_model.layers.2.attn.proj.weight"
        ));
        assert!(!is_perception_tensor(
            "head.fusion_model.class_embed.weight"
        ));
        assert!(is_perception_tensor("head.fusion_model.layers.11.weight"));
        // agent_cross_map (+ norm) only: layers 6(b-1)+4 and +5 for b = 1..L-1.
        let fusion: Vec<&String> = names
            .iter()
            .filter(|n| n.starts_with("head.fusion_model."))
            .collect();
        assert_eq!(fusion.len(), 6 * (m.decoder_layers - 1));
        assert!(fusion.iter().all(|n| {
            let i: usize = n
                .split('.')
                .nth(3)
                .and_then(|x| x.parse().ok())
                .unwrap_or(0);
            i % 6 == 4 || i % 6 == 5
        }));
        // Every head op list: det 4 + 7(L-1) ops, map 6 + 7(L-1) (the map temp_gnn slots are empty).
        let max_op = |head: &str| {
            names
                .iter()
                .filter_map(|n| n.strip_prefix(head))
                .filter_map(|r| r.split('.').next()?.parse::<usize>().ok())
                .max()
        };
        let l = m.decoder_layers;
        assert_eq!(max_op("head.det_head.layers."), Some(4 + 7 * (l - 1) - 1));
        assert_eq!(max_op("head.map_head.layers."), Some(6 + 7 * (l - 1) - 1));
        for n in [
            "head.det_head.instance_bank.anchor_handler.fix_scale",
            "head.det_head.layers.3.traj_layers.10.weight",
            "head.det_head.layers.7.kps_generator.fix_scale",
            "head.det_head.layers.8.identity_fc.weight",
            "head.map_head.layers.3.identity_fc.weight",
            "head.det_head.fc_before.weight",
        ] {
            assert!(names.iter().any(|x| x == n), "missing {n}");
        }
        assert_eq!(report.tensors, names.len());
        assert_eq!(p.layout().entries().len(), OUTPUT_NAMES.len());
    }

    #[test]
    fn a_frame_not_learned_from_leaves_the_det_bank_as_if_dropped() {
        let m = tiny();
        let src = aligndrive_nn::WeightSource::generator(3);
        let mut p = Perception::load(&src.root(), &m).expect("load");
        let layout = OutputLayout::new(&m);
        let per_img = 3 * m.image_height * m.image_width;
        // Seeded images per frame; one pinhole for every camera (lidar x right, y forward,
        // z up); the ego drives 0.5 m forward per frame.
        let images: Vec<Vec<f32>> = (0..4u32)
            .map(|k| {
                (0..m.cameras * per_img)
                    .map(|i| ((i as u32).wrapping_mul(2_654_435_761) ^ k) as f32 / u32::MAX as f32)
                    .collect()
            })
            .collect();
        let (fx, cx, cy) = (
            32.0,
            m.image_width as f32 / 2.0,
            m.image_height as f32 / 2.0,
        );
        let cam = [
            fx, cx, 0.0, 0.0, 0.0, cy, -fx, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        let projection: Vec<f32> = (0..m.cameras).flat_map(|_| cam).collect();
        let pose = |k: usize| {
            let mut l2g = [0.0f32; 16];
            for i in 0..4 {
                l2g[i * 5] = 1.0;
            }
            l2g[3] = 0.5 * k as f32;
            l2g
        };
        let poses: Vec<[f32; 16]> = (0..4).map(pose).collect();
        let mut buf = vec![0.0; layout.total_len()];
        let mut run = |p: &mut Perception, frames: &[(usize, bool)]| {
            p.reset();
            for &(k, learn) in frames {
                let input = PerceptionInput {
                    images: &images[k],
                    projection: &projection,
                    lidar2global: &poses[k],
                    timestamp: 0.1 * k as f64,
                };
                let mut out = layout.split(&mut buf).expect("layout");
                p.forward_learning(&input, &mut out, learn).expect("frame");
            }
            buf.clone()
        };
        let valid = layout.entry("fusion.temp_valid").expect("entry").offset;
        // Frame 2 invalid: not learned from, so frame 3 equals the run without it.
        let skipped = run(&mut p, &[(0, true), (1, true), (2, false), (3, true)]);
        let dropped = run(&mut p, &[(0, true), (1, true), (3, true)]);
        assert_eq!(skipped[valid], 1.0, "frame 3 merges the bank's memory");
        assert_eq!(skipped, dropped);
        // The check can fail: learning frame 2 gives another frame 3.
        let learned = run(&mut p, &[(0, true), (1, true), (2, true), (3, true)]);
        assert_ne!(learned, dropped);
        // Frame 1 alone, not learned from: frame 3 starts from frame 0's memory only.
        let only0 = run(&mut p, &[(0, true), (1, false), (3, true)]);
        assert_eq!(only0, run(&mut p, &[(0, true), (3, true)]));
    }
}
