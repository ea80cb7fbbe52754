//! The drive-path predictor: the official `head.motion_plan_head` (class
//! `LongitudinalPlanningModule`, `models/longitudinal_planning/longitudinal_planning_module.py`)
//! as `UnifiedHead.forward` (`models/unified_head.py`) drives it at inference, plus the plan side
//! of the query fusion (`head.fusion_model` temp_cross_gnn / cross_gnn, [`FusionInputs`]).
//! `docs/drive-path.md` lists every choice with its official source.
//!
//! Q = 4·M plan queries (M = 6 modes × the granularities 2 m path, 5 m path, 5 Hz, 2 Hz),
//! learned `instance_feature [Q, C]` and per-step anchors `[Q, 2S]`. Per decoder layer `i`
//! (the official op lists, split at `deformable` into stage 0 and stage 1 with the fusion
//! between them):
//!
//! 1. stage 0: `temp_gnn` (i ≥ 1: each query attends to its own H-frame history, FlashMHA
//!    `in_proj`), `add_navigation` (`+ cmd_codebook[cmd] + tp_encoder(tp_line)`), LN;
//! 2. fusion (i ≥ 1): temp_cross_gnn + LN, cross_gnn + LN ([`FusionInputs`] row `i−1`);
//! 3. stage 1: deformable aggregation on the **cumsum** of the anchors (polyline key points,
//!    `add` residual: `f = output_proj(DFA) + f`), FFN (with `identity_fc`), LN, refine
//!    (mode-averaged offsets, mode logits, ego status), re-encode the new anchors.
//!
//! After the last layer the final queries are cached in the history ([`history`]).
//!
//! Zero copy: [`DrivePath::forward`] reads the perception tensors in place
//! ([`DrivePathInputs`]) and writes every output into caller slices ([`DrivePathOutputs`],
//! usually carved from one shared-memory sample by [`DrivePathLayout::split`]). All buffers are
//! allocated in [`DrivePath::load`]; kernels' scratch grows once on the first frame.

mod anchors;
mod fusion;
mod history;
mod navigation;
mod refine;

use aligndrive_config::model::FPN_LEVELS;
use aligndrive_config::{DrivePathConfig, ModelConfig};
use aligndrive_nn::{
    AsymmetricFfn, AttnMask, AttnScratch, FeatureMaps, FfnScratch, Init, LayerNorm,
    MultiheadAttention, SeqScratch, Tensor, Vb, sincos_1d_table_vec,
};

use crate::perception::deformable::{Cameras, Dfa, DfaScratch, Residual};
use crate::perception::keypoints::KeyPoints;

pub use anchors::default_plan_anchors;
use anchors::{AnchorEncScratch, AnchorEncoder, cumsum_steps};
pub use fusion::FusionInputs;
use fusion::{FusionScratch, PlanFusion};
use history::PlanHistory;
use navigation::Navigation;
pub use navigation::target_line;
pub use refine::EGO_STATUS_DIM;
use refine::{PlanRefine, RefineScratch};

/// Weight prefix of the drive-path head.
pub const HEAD_PREFIX: &str = "head.motion_plan_head";
/// Weight prefix of the query fusion (the drive-path process loads its plan ops).
pub const FUSION_PREFIX: &str = "head.fusion_model";
/// Granularities per mode (2 m path, 5 m path, 5 Hz, 2 Hz).
pub const GRANULARITIES: usize = aligndrive_config::drive_path::GRANULARITIES;

/// Grows `v` to at least `n` values (allocation only while buffers grow).
pub(crate) fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

/// Every size the drive path needs, from `[model]` and `[drive_path]`.
#[derive(Clone, Debug, PartialEq)]
pub struct DrivePathShape {
    /// Embedding width C (`[model].embed_dims`).
    pub embed_dims: usize,
    /// Attention heads (`[model].num_heads`).
    pub num_heads: usize,
    /// Deformable groups (`[model].num_groups`).
    pub num_groups: usize,
    /// Cameras (`[model].cameras`).
    pub cameras: usize,
    /// Decoder layers L (`[model].decoder_layers`).
    pub layers: usize,
    /// Agents the plan attends to per fusion layer, F_a (`[model].plan_num_det`, official
    /// `fusion_model.plan_num_det`): the rows of perception's `fusion.agent_*`.
    pub fusion_agents: usize,
    /// Map elements the plan attends to per fusion layer, F_m (`[model].plan_num_map`, official
    /// `fusion_model.plan_num_map`): the rows of perception's `fusion.map_*`.
    pub fusion_map: usize,
    /// The `[drive_path]` section.
    pub dp: DrivePathConfig,
    /// `[model].precision`, resolved: the FFNs run at it.
    pub precision: aligndrive_nn::Precision,
}

impl DrivePathShape {
    /// From the two config sections.
    pub fn new(model: &ModelConfig, dp: &DrivePathConfig) -> Self {
        Self {
            embed_dims: model.embed_dims,
            num_heads: model.num_heads,
            num_groups: model.num_groups,
            cameras: model.cameras,
            layers: model.decoder_layers,
            fusion_agents: model.plan_num_det,
            fusion_map: model.plan_num_map,
            dp: dp.clone(),
            precision: crate::precision(model),
        }
    }

    /// Plan queries Q = 4·M.
    pub fn queries(&self) -> usize {
        self.dp.queries()
    }

    /// Anchor values per query (2S).
    pub fn anchor_dim(&self) -> usize {
        self.dp.anchor_dim()
    }

    /// Fusion layers (L − 1).
    pub fn fusion_layers(&self) -> usize {
        self.layers.saturating_sub(1)
    }

    /// FFN hidden width (4C; the official 1024 at C = 256).
    pub fn ffn_dims(&self) -> usize {
        4 * self.embed_dims
    }
}

/// Errors of [`DrivePath::forward`] and [`DrivePathLayout::split`]: bad inputs or buffers. The
/// frame is rejected before any state changes.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DrivePathError {
    /// An input slice has the wrong length.
    #[error("drive path input `{name}` has {got} values, expected {expected} (shape {shape:?})")]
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
    #[error("drive path output `{name}` has {got} values, expected {expected} (shape {shape:?})")]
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
    #[error("drive path output buffer has {got} values, the layout needs {expected}")]
    BufferSize {
        /// Values given.
        got: usize,
        /// Values needed.
        expected: usize,
    },
    /// An input holds NaN or infinity.
    #[error("drive path input `{0}` is not finite (reject the sample upstream)")]
    NonFinite(&'static str),
    /// The command is not a codebook row.
    #[error("nav.command {got} is not a command (0..{max}); pass the official command index")]
    Command {
        /// The command given.
        got: usize,
        /// Codebook rows.
        max: usize,
    },
    /// The feature maps do not have the configured layout.
    #[error(
        "feature maps have {cams} cameras, {channels} channels, {levels} levels; the config \
         needs {want_cams}, {want_channels}, {want_levels} (same [model] as perception)"
    )]
    FeatureMaps {
        /// Cameras given.
        cams: usize,
        /// Channels given.
        channels: usize,
        /// Levels given.
        levels: usize,
        /// Cameras expected.
        want_cams: usize,
        /// Channels expected.
        want_channels: usize,
        /// Levels expected.
        want_levels: usize,
    },
    /// The image size is not positive and finite.
    #[error("image_wh {0:?} must be positive and finite")]
    ImageSize((f32, f32)),
}

/// One frame's inputs, as views of the perception sample and the navigation inputs.
#[derive(Clone, Copy, Debug)]
pub struct DrivePathInputs<'a> {
    /// The FPN feature maps (`features`), sampled in place by the deformable aggregation.
    pub features: FeatureMaps<'a>,
    /// Projection matrices `[Ncam, 4, 4]` (lidar → network-size image).
    pub projection: &'a [f32],
    /// Network input `(width, height)` in pixels (`image_wh`).
    pub image_wh: (f32, f32),
    /// The `fusion.*` tensors.
    pub fusion: FusionInputs<'a>,
    /// `nav.command`: the official command index (codebook row, 0..5).
    pub command: usize,
    /// `nav.tp_near` (ego frame, metres, x right, y forward).
    pub tp_near: [f32; 2],
    /// `nav.tp_far`.
    pub tp_far: [f32; 2],
    /// Camera timestamp (s): the history's time check.
    pub timestamp: f64,
}

/// Where [`DrivePath::forward`] writes (contract "Drive path writes", see [`OUTPUT_NAMES`]).
#[derive(Debug)]
pub struct DrivePathOutputs<'a> {
    /// `path.step [M, S, 2]`: each mode's 2 m path, per-step (`prediction[-1]` of granularity
    /// 0, the longitudinal head's drive-path anchor).
    pub path_step: &'a mut [f32],
    /// `path.abs [M, S, 2]`: the same, absolute (cumulative) points.
    pub path_abs: &'a mut [f32],
    /// `path.logits [M]`: mode logits of the last layer (`classification[-1]`).
    pub logits: &'a mut [f32],
    /// `path.mode_feat [M, C]`: final plan feature averaged over the 4 granularities (the
    /// longitudinal head's `reference_feature`).
    pub mode_feat: &'a mut [f32],
    /// `path.prediction [Q, 2S]`: final per-step anchors of every query (`prediction[-1]`).
    pub prediction: &'a mut [f32],
    /// `path.ego_status [M, 10]`: `plan_status_branch` of the last layer (unused downstream by
    /// the official inference).
    pub ego_status: &'a mut [f32],
}

/// Output names, in [`DrivePathLayout`] order.
pub const OUTPUT_NAMES: [&str; 6] = [
    "path.step",
    "path.abs",
    "path.logits",
    "path.mode_feat",
    "path.prediction",
    "path.ego_status",
];

/// One named tensor of a [`DrivePathLayout`].
pub type DrivePathEntry = crate::layout::TensorEntry;

/// Named offsets of every drive-path output inside one flat `[f32]` buffer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DrivePathLayout {
    entries: Vec<DrivePathEntry>,
    total: usize,
}

impl DrivePathLayout {
    /// The layout at `shape`.
    pub fn new(shape: &DrivePathShape) -> Self {
        let (m, s, c, q) = (
            shape.dp.modes,
            shape.dp.path_points,
            shape.embed_dims,
            shape.queries(),
        );
        let shapes = [
            vec![m, s, 2],
            vec![m, s, 2],
            vec![m],
            vec![m, c],
            vec![q, 2 * s],
            vec![m, EGO_STATUS_DIM],
        ];
        let (entries, total) = crate::layout::pack(OUTPUT_NAMES.iter().copied().zip(shapes));
        Self { entries, total }
    }

    /// Every entry, in order.
    pub fn entries(&self) -> &[DrivePathEntry] {
        &self.entries
    }

    /// Total values.
    pub fn len(&self) -> usize {
        self.total
    }

    /// Whether the layout is empty (never, for a valid config).
    pub fn is_empty(&self) -> bool {
        self.total == 0
    }

    /// Carves the output views out of one flat buffer (no allocation).
    pub fn split<'a>(&self, buf: &'a mut [f32]) -> Result<DrivePathOutputs<'a>, DrivePathError> {
        if buf.len() < self.total {
            return Err(DrivePathError::BufferSize {
                got: buf.len(),
                expected: self.total,
            });
        }
        let (step, rest) = buf.split_at_mut(self.entries[0].len);
        let (abs, rest) = rest.split_at_mut(self.entries[1].len);
        let (logits, rest) = rest.split_at_mut(self.entries[2].len);
        let (mode_feat, rest) = rest.split_at_mut(self.entries[3].len);
        let (prediction, rest) = rest.split_at_mut(self.entries[4].len);
        let (ego_status, _) = rest.split_at_mut(self.entries[5].len);
        Ok(DrivePathOutputs {
            path_step: step,
            path_abs: abs,
            logits,
            mode_feat,
            prediction,
            ego_status,
        })
    }
}

/// What a frame did besides its outputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameInfo {
    /// The plan history was (re)started this frame: first frame, or a gap longer than
    /// `max_time_interval` with `force_check_timeinterval`.
    pub history_cleared: bool,
}

/// Per-layer intermediates of one layer (parity trace).
#[derive(Clone, Debug, Default)]
pub struct LayerTrace {
    /// `[Q, C]` after stage 0 (temp_gnn, add_navigation, LN).
    pub stage0: Vec<f32>,
    /// `[Q, C]` after temp_cross_gnn + LN (empty at layer 0).
    pub temp_cross: Vec<f32>,
    /// `[Q, C]` after cross_gnn + LN (empty at layer 0).
    pub cross: Vec<f32>,
    /// `[Q, C]` after the deformable aggregation.
    pub dfa: Vec<f32>,
    /// `[Q, C]` after FFN + LN (the layer's output feature).
    pub feature: Vec<f32>,
    /// `[Q, 2S]` refined anchors.
    pub prediction: Vec<f32>,
    /// `[M]` mode logits.
    pub cls: Vec<f32>,
    /// `[M, 10]` ego status.
    pub status: Vec<f32>,
    /// `[Q, C]` embedding of the refined anchors.
    pub anchor_embed: Vec<f32>,
}

/// Intermediates of one frame for the parity test ([`DrivePath::forward_traced`]).
#[derive(Clone, Debug, Default)]
pub struct DrivePathTrace {
    /// `[P, 2]` target line.
    pub tp_line: Vec<f32>,
    /// `[C]` codebook row + target-line embedding.
    pub nav_embed: Vec<f32>,
    /// `[Q, H, C]` history features + slot embedding (temp_gnn value).
    pub history_value: Vec<f32>,
    /// `[Q, H, C]` anchor embeddings of the history entries.
    pub history_embed: Vec<f32>,
    /// Per layer.
    pub layers: Vec<LayerTrace>,
}

/// One decoder layer of the head.
#[derive(Debug)]
struct PlanLayer {
    temp_gnn: Option<MultiheadAttention>,
    norm0: LayerNorm,
    dfa: Dfa,
    ffn: AsymmetricFfn,
    norm1: LayerNorm,
    refine: PlanRefine,
}

/// Frame buffers (allocated at load).
#[derive(Debug, Default)]
struct Buffers {
    f: Vec<f32>,
    e: Vec<f32>,
    anchor: Vec<f32>,
    anchor_abs: Vec<f32>,
    query: Vec<f32>,
    tmp: Vec<f32>,
    dfa_out: Vec<f32>,
    hist_k: Vec<f32>,
    hist_v: Vec<f32>,
    nav: Vec<f32>,
    tp_line: Vec<f32>,
    fbar: Vec<f32>,
    pred: Vec<f32>,
    cls: Vec<f32>,
    status: Vec<f32>,
}

/// Kernel scratch.
#[derive(Debug, Default)]
struct Scratch {
    attn: AttnScratch,
    dfa: DfaScratch,
    ffn: FfnScratch,
    fusion: FusionScratch,
    refine: RefineScratch,
    enc: AnchorEncScratch,
    seq: SeqScratch,
}

/// The drive-path predictor with its plan history.
#[derive(Debug)]
pub struct DrivePath {
    shape: DrivePathShape,
    instance_feature: Tensor,
    anchor: Tensor,
    encoder: AnchorEncoder,
    navigation: Navigation,
    layers: Vec<PlanLayer>,
    fusion: PlanFusion,
    history: PlanHistory,
    buf: Buffers,
    scratch: Scratch,
}

impl DrivePath {
    /// Builds the head from the ROOT vb (`head.motion_plan_head.*` and the plan part of
    /// `head.fusion_model.*`, official names and shapes). Generator inits: xavier-uniform
    /// `instance_feature`, [`default_plan_anchors`], the exact sin-cos
    /// `temporal_posi_embedding`, torch defaults elsewhere. Problems are recorded in the weight
    /// source (see `Vb::finish`), never panics on a checkpoint.
    pub fn load(root: &Vb, shape: &DrivePathShape) -> Self {
        let (c, q, a) = (shape.embed_dims, shape.queries(), shape.anchor_dim());
        let dp = &shape.dp;
        let head = root.pp(HEAD_PREFIX);
        let bank = head.pp("instance_bank");
        let bound = (6.0 / (q + c) as f32).sqrt();
        let instance_feature = bank.get(&[q, c], "instance_feature", Init::Uniform { bound });
        let anchor = bank.get(
            &[q, a],
            "anchor",
            Init::Values(default_plan_anchors(
                dp.modes,
                dp.path_points,
                dp.low_frequency_points,
            )),
        );
        let pe = bank.get(
            &[dp.history_frames, c],
            "temporal_posi_embedding",
            Init::Values(sincos_1d_table_vec(c, dp.history_frames)),
        );
        let encoder = AnchorEncoder::load(&head, c, dp.path_points, dp.low_frequency_points);
        let navigation = Navigation::load(&head, c, dp.commands, dp.target_line_points);
        let layers = (0..shape.layers)
            .map(|i| {
                let (base, off) = if i == 0 { (0, 0) } else { (6 + 7 * (i - 1), 1) };
                let l = |k: usize| head.pp("layers").pp(base + k);
                let dfa_vb = l(2 + off);
                let kps = KeyPoints::load_polyline(&dfa_vb.pp("kps_generator"), c, dp.path_points);
                PlanLayer {
                    temp_gnn: (i > 0)
                        .then(|| MultiheadAttention::load(&l(0).pp("attn"), c, shape.num_heads)),
                    norm0: LayerNorm::load(&l(1 + off), c),
                    dfa: Dfa::load(&dfa_vb, kps, c, shape.num_groups, Residual::Add),
                    ffn: AsymmetricFfn::load(&l(3 + off), c, shape.ffn_dims(), c)
                        .with_precision(shape.precision),
                    norm1: LayerNorm::load(&l(4 + off), c),
                    refine: PlanRefine::load(&l(5 + off), c, a),
                }
            })
            .collect();
        let fusion = PlanFusion::load(
            &root.pp(FUSION_PREFIX),
            c,
            shape.num_heads,
            shape.layers,
            shape.fusion_agents,
            shape.fusion_map,
            dp.fusion_position_rows,
        );
        let mut scratch = Scratch::default();
        let history = PlanHistory::new(dp.history_frames, q, c, a, pe, &encoder, &mut scratch.enc);
        let (m, h) = (dp.modes, dp.history_frames);
        let buf = Buffers {
            f: vec![0.0; q * c],
            e: vec![0.0; q * c],
            anchor: vec![0.0; q * a],
            anchor_abs: vec![0.0; q * a],
            query: vec![0.0; q * c],
            tmp: vec![0.0; q * c],
            dfa_out: vec![0.0; q * c],
            hist_k: vec![0.0; q * h * c],
            hist_v: vec![0.0; q * h * c],
            nav: vec![0.0; c],
            tp_line: vec![0.0; 2 * dp.target_line_points],
            fbar: vec![0.0; m * c],
            pred: vec![0.0; q * a],
            cls: vec![0.0; m],
            status: vec![0.0; m * EGO_STATUS_DIM],
        };
        Self {
            shape: shape.clone(),
            instance_feature,
            anchor,
            encoder,
            navigation,
            layers,
            fusion,
            history,
            buf,
            scratch,
        }
    }

    /// The sizes this head was built for.
    pub fn shape(&self) -> &DrivePathShape {
        &self.shape
    }

    /// Forgets the plan history (as before the first frame; e.g. on a scenario restart).
    pub fn reset(&mut self) {
        self.history.reset();
    }

    /// Runs one frame and caches its queries in the history. Validates every input and output
    /// first; on error nothing changes. Allocates nothing after the first frame.
    pub fn forward(
        &mut self,
        inp: &DrivePathInputs<'_>,
        out: &mut DrivePathOutputs<'_>,
    ) -> Result<FrameInfo, DrivePathError> {
        self.run(inp, out, None)
    }

    /// [`DrivePath::forward`] that, with `learn = false`, leaves the plan history exactly as
    /// it was (neither the time check's clearing nor this frame's entry stays): the stage's
    /// rule for an invalid input, so that the next frame equals a run without this one.
    /// Allocates nothing after the first frame.
    pub fn forward_learning(
        &mut self,
        inp: &DrivePathInputs<'_>,
        out: &mut DrivePathOutputs<'_>,
        learn: bool,
    ) -> Result<FrameInfo, DrivePathError> {
        if learn {
            return self.run(inp, out, None);
        }
        self.history.save();
        let r = self.run(inp, out, None);
        self.history.restore();
        r
    }

    /// [`DrivePath::forward`] that also records the per-layer intermediates into `trace`
    /// (which allocates: for the parity test).
    pub fn forward_traced(
        &mut self,
        inp: &DrivePathInputs<'_>,
        out: &mut DrivePathOutputs<'_>,
        trace: &mut DrivePathTrace,
    ) -> Result<FrameInfo, DrivePathError> {
        self.run(inp, out, Some(trace))
    }

    fn validate(
        &self,
        inp: &DrivePathInputs<'_>,
        out: &DrivePathOutputs<'_>,
    ) -> Result<(), DrivePathError> {
        let s = &self.shape;
        let (c, m, q, a) = (s.embed_dims, s.dp.modes, s.queries(), s.anchor_dim());
        let (fl, fa, fm) = (s.fusion_layers(), s.fusion_agents, s.fusion_map);
        let maps = inp.features;
        if maps.num_cams() != s.cameras || maps.channels() != c || maps.levels().len() != FPN_LEVELS
        {
            return Err(DrivePathError::FeatureMaps {
                cams: maps.num_cams(),
                channels: maps.channels(),
                levels: maps.levels().len(),
                want_cams: s.cameras,
                want_channels: c,
                want_levels: FPN_LEVELS,
            });
        }
        let (w, h) = inp.image_wh;
        if !(w.is_finite() && h.is_finite() && w > 0.0 && h > 0.0) {
            return Err(DrivePathError::ImageSize(inp.image_wh));
        }
        let f = &inp.fusion;
        let (pc, fl3a, fl2a, fl3m, fl2m, t2, t1) = (
            [s.cameras, 4, 4],
            [fl, fa, c],
            [fl, fa],
            [fl, fm, c],
            [fl, fm],
            [fa, c],
            [fa],
        );
        let inputs: [(&'static str, &[f32], &[usize]); 10] = [
            ("projection", inp.projection, &pc),
            ("fusion.agent_feat", f.agent_feat, &fl3a),
            ("fusion.agent_embed", f.agent_embed, &fl3a),
            ("fusion.agent_dist", f.agent_dist, &fl2a),
            ("fusion.map_feat", f.map_feat, &fl3m),
            ("fusion.map_embed", f.map_embed, &fl3m),
            ("fusion.map_dist", f.map_dist, &fl2m),
            ("fusion.temp_feat", f.temp_feat, &t2),
            ("fusion.temp_embed", f.temp_embed, &t2),
            ("fusion.temp_dist", f.temp_dist, &t1),
        ];
        for &(name, data, shape) in &inputs {
            let expected: usize = shape.iter().product();
            if data.len() != expected {
                return Err(DrivePathError::InputSize {
                    name,
                    got: data.len(),
                    expected,
                    shape: shape.to_vec(),
                });
            }
        }
        for &(name, data, _) in &inputs {
            // The temporal rows are not read without memory (the official None branch).
            let unused = name.starts_with("fusion.temp") && !f.temp_valid;
            if !unused && !data.iter().all(|v| v.is_finite()) {
                return Err(DrivePathError::NonFinite(name));
            }
        }
        if !(inp.tp_near.iter().all(|v| v.is_finite())) {
            return Err(DrivePathError::NonFinite("nav.tp_near"));
        }
        if !(inp.tp_far.iter().all(|v| v.is_finite())) {
            return Err(DrivePathError::NonFinite("nav.tp_far"));
        }
        if !inp.timestamp.is_finite() {
            return Err(DrivePathError::NonFinite("timestamp"));
        }
        if inp.command >= self.navigation.commands() {
            return Err(DrivePathError::Command {
                got: inp.command,
                max: self.navigation.commands(),
            });
        }
        let sp = s.dp.path_points;
        let (path, ms, mc, qa, st) = ([m, sp, 2], [m], [m, c], [q, a], [m, EGO_STATUS_DIM]);
        let outputs: [(&'static str, usize, &[usize]); 6] = [
            ("path.step", out.path_step.len(), &path),
            ("path.abs", out.path_abs.len(), &path),
            ("path.logits", out.logits.len(), &ms),
            ("path.mode_feat", out.mode_feat.len(), &mc),
            ("path.prediction", out.prediction.len(), &qa),
            ("path.ego_status", out.ego_status.len(), &st),
        ];
        for (name, got, shape) in outputs {
            let expected: usize = shape.iter().product();
            if got != expected {
                return Err(DrivePathError::OutputSize {
                    name,
                    got,
                    expected,
                    shape: shape.to_vec(),
                });
            }
        }
        Ok(())
    }

    fn run(
        &mut self,
        inp: &DrivePathInputs<'_>,
        out: &mut DrivePathOutputs<'_>,
        mut trace: Option<&mut DrivePathTrace>,
    ) -> Result<FrameInfo, DrivePathError> {
        self.validate(inp, out)?;
        let _span = tracing::info_span!("drive_path").entered();
        let s = &self.shape;
        let (c, m, q, a) = (s.embed_dims, s.dp.modes, s.queries(), s.anchor_dim());
        let h = s.dp.history_frames;
        let b = &mut self.buf;
        let sc = &mut self.scratch;

        // get_feature: the bank's time check, the queries, the navigation embedding.
        let history_cleared = self.history.begin_frame(
            inp.timestamp,
            s.dp.max_time_interval,
            s.dp.force_check_timeinterval,
        );
        self.history.keys_values(&mut b.hist_k, &mut b.hist_v);
        b.f.copy_from_slice(&self.instance_feature.data);
        b.anchor.copy_from_slice(&self.anchor.data);
        self.encoder.forward(&b.anchor, q, &mut b.e, &mut sc.enc);
        target_line(
            inp.tp_near,
            inp.tp_far,
            s.dp.target_line_points,
            &mut b.tp_line,
        );
        self.navigation
            .embed(inp.command, &b.tp_line, &mut b.nav, &mut sc.seq);
        if let Some(t) = trace.as_deref_mut() {
            t.tp_line = b.tp_line.clone();
            t.nav_embed = b.nav.clone();
            t.history_value = b.hist_v.clone();
            t.history_embed = vec![0.0; q * h * c];
            self.history.embeds_query_major(&mut t.history_embed);
            t.layers.clear();
        }
        let cams = Cameras {
            projection: inp.projection,
            ncam: s.cameras,
            image_wh: inp.image_wh,
        };

        for (i, layer) in self.layers.iter().enumerate() {
            let _layer_span = tracing::info_span!("drive_path_layer", layer = i).entered();
            let mut lt = trace.as_ref().map(|_| LayerTrace::default());
            // Stage 0.
            if let Some(mha) = &layer.temp_gnn {
                for ((o, f), e) in b.query.iter_mut().zip(&b.f).zip(&b.e) {
                    *o = f + e;
                }
                mha.forward_batched(
                    q,
                    1,
                    h,
                    &b.query,
                    &b.hist_k,
                    &b.hist_v,
                    AttnMask::None,
                    &mut b.tmp,
                    &mut sc.attn,
                );
                b.f.iter_mut().zip(&b.tmp).for_each(|(f, t)| *f += t);
            }
            for row in b.f.chunks_exact_mut(c) {
                row.iter_mut().zip(&b.nav).for_each(|(f, n)| *f += n);
            }
            layer.norm0.forward_inplace(&mut b.f, q);
            if let Some(t) = lt.as_mut() {
                t.stage0 = b.f.clone();
            }
            // Fusion (layers 1..L−1).
            if i > 0 {
                let (mut tc, mut cr) = match lt.as_ref() {
                    Some(_) => (vec![0.0; q * c], vec![0.0; q * c]),
                    None => (Vec::new(), Vec::new()),
                };
                let traced = lt.is_some();
                self.fusion.forward(
                    i,
                    q,
                    &mut b.f,
                    &b.e,
                    &inp.fusion,
                    &mut sc.fusion,
                    traced.then_some(tc.as_mut_slice()),
                    traced.then_some(cr.as_mut_slice()),
                );
                if let Some(t) = lt.as_mut() {
                    t.temp_cross = tc;
                    t.cross = cr;
                }
            }
            // Stage 1: deformable on the cumsum'd anchors, `add` residual (`Residual::Add`).
            cumsum_steps(&b.anchor, q, s.dp.path_points, &mut b.anchor_abs);
            layer.dfa.forward(
                &b.f,
                &b.anchor_abs,
                &b.e,
                q,
                &inp.features,
                &cams,
                &mut b.dfa_out,
                &mut sc.dfa,
            );
            std::mem::swap(&mut b.f, &mut b.dfa_out);
            if let Some(t) = lt.as_mut() {
                t.dfa = b.f.clone();
            }
            layer.ffn.forward(&b.f, q, &mut b.tmp, &mut sc.ffn);
            std::mem::swap(&mut b.f, &mut b.tmp);
            layer.norm1.forward_inplace(&mut b.f, q);
            if let Some(t) = lt.as_mut() {
                t.feature = b.f.clone();
            }
            layer.refine.forward(
                m,
                &b.f,
                &b.e,
                &b.anchor,
                &mut b.pred,
                &mut b.cls,
                &mut b.status,
                &mut b.fbar,
                &mut sc.refine,
            );
            std::mem::swap(&mut b.anchor, &mut b.pred);
            self.encoder.forward(&b.anchor, q, &mut b.e, &mut sc.enc);
            if let (Some(t), Some(tr)) = (lt, trace.as_deref_mut()) {
                let t = LayerTrace {
                    prediction: b.anchor.clone(),
                    cls: b.cls.clone(),
                    status: b.status.clone(),
                    anchor_embed: b.e.clone(),
                    ..t
                };
                tr.layers.push(t);
            }
        }

        // Outputs.
        let sp = s.dp.path_points;
        for mi in 0..m {
            let src = &b.anchor[(GRANULARITIES * mi) * a..(GRANULARITIES * mi + 1) * a];
            out.path_step[mi * a..(mi + 1) * a].copy_from_slice(src);
        }
        cumsum_steps(&*out.path_step, m, sp, out.path_abs);
        out.logits.copy_from_slice(&b.cls);
        out.mode_feat.copy_from_slice(&b.fbar);
        out.prediction.copy_from_slice(&b.anchor);
        out.ego_status.copy_from_slice(&b.status);

        // cache: the final queries become the newest history entry.
        self.history
            .push(inp.timestamp, &b.f, &b.anchor, &self.encoder, &mut sc.enc);
        Ok(FrameInfo { history_cleared })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_config::{Config, TINY_TOML};
    use aligndrive_nn::{FeatureGeometry, WeightSource};

    struct Owned {
        geometry: FeatureGeometry,
        data: Vec<f32>,
        proj: Vec<f32>,
        fusion: Vec<Vec<f32>>,
    }

    fn setup() -> (DrivePath, DrivePathLayout, Owned) {
        let cfg = Config::from_toml_str(TINY_TOML, "tiny").expect("tiny");
        let shape = DrivePathShape::new(&cfg.model, &cfg.drive_path);
        let src = WeightSource::generator(5);
        let model = DrivePath::load(&src.root(), &shape);
        src.finish(false).expect("strict");
        let levels: Vec<_> = (0..FPN_LEVELS).map(|l| cfg.model.level_hw(l)).collect();
        let geometry = FeatureGeometry::new(shape.cameras, shape.embed_dims, &levels);
        let data = vec![0.0; geometry.len()];
        let mut proj = vec![0.0; shape.cameras * 16];
        for cam in 0..shape.cameras {
            for d in 0..4 {
                proj[cam * 16 + d * 5] = 1.0;
            }
        }
        let (fl, fa, fm, c) = (
            shape.fusion_layers(),
            shape.fusion_agents,
            shape.fusion_map,
            shape.embed_dims,
        );
        let fusion = vec![
            vec![0.1; fl * fa * c],
            vec![0.2; fl * fa * c],
            vec![5.0; fl * fa],
            vec![0.1; fl * fm * c],
            vec![0.2; fl * fm * c],
            vec![7.0; fl * fm],
            vec![0.3; fa * c],
            vec![0.4; fa * c],
            vec![3.0; fa],
        ];
        let layout = DrivePathLayout::new(&shape);
        (
            model,
            layout,
            Owned {
                geometry,
                data,
                proj,
                fusion,
            },
        )
    }

    fn inputs(o: &Owned, t: f64) -> DrivePathInputs<'_> {
        let f = &o.fusion;
        DrivePathInputs {
            features: o.geometry.view(&o.data).expect("sized by the geometry"),
            projection: &o.proj,
            image_wh: (128.0, 64.0),
            fusion: FusionInputs {
                agent_feat: &f[0],
                agent_embed: &f[1],
                agent_dist: &f[2],
                map_feat: &f[3],
                map_embed: &f[4],
                map_dist: &f[5],
                temp_feat: &f[6],
                temp_embed: &f[7],
                temp_dist: &f[8],
                temp_valid: true,
            },
            command: 3,
            tp_near: [0.5, 10.0],
            tp_far: [-2.0, 40.0],
            timestamp: t,
        }
    }

    #[test]
    fn bad_inputs_are_named_and_change_nothing() {
        let (mut model, layout, o) = setup();
        let mut buf = vec![0.0; layout.len()];
        let mut out = layout.split(&mut buf).expect("layout");
        let mut i = inputs(&o, 0.0);
        i.command = 7;
        let e = model.forward(&i, &mut out).unwrap_err().to_string();
        assert!(e.contains("nav.command 7"), "{e}");
        let mut i = inputs(&o, 0.0);
        i.tp_far = [f32::NAN, 1.0];
        assert!(matches!(
            model.forward(&i, &mut out),
            Err(DrivePathError::NonFinite("nav.tp_far"))
        ));
        let short = vec![0.0; 3];
        let mut i = inputs(&o, 0.0);
        i.fusion.map_dist = &short;
        let e = model.forward(&i, &mut out).unwrap_err().to_string();
        assert!(e.contains("fusion.map_dist") && e.contains("[2, 4]"), "{e}");
        let mut nan = o.fusion[6].clone();
        nan[3] = f32::INFINITY;
        let mut i = inputs(&o, 0.0);
        i.fusion.temp_feat = &nan;
        assert!(matches!(
            model.forward(&i, &mut out),
            Err(DrivePathError::NonFinite("fusion.temp_feat"))
        ));
        // without det memory the temporal rows are not read, so they are not checked
        i.fusion.temp_valid = false;
        let first = model.forward(&i, &mut out).expect("valid frame");
        assert!(
            first.history_cleared,
            "the rejected frames never reached the history"
        );
        let mut small = vec![0.0; 4];
        let e = layout.split(&mut small).unwrap_err().to_string();
        assert!(e.contains("layout needs"), "{e}");
    }

    #[test]
    fn history_restarts_after_a_gap_and_outputs_are_consistent() {
        let (mut model, layout, o) = setup();
        let mut buf = vec![0.0; layout.len()];
        let mut run = |t: f64| {
            let mut out = layout.split(&mut buf).expect("layout");
            let info = model.forward(&inputs(&o, t), &mut out).expect("frame");
            (info.history_cleared, buf.clone())
        };
        assert!(run(0.0).0);
        assert!(!run(0.1).0);
        let (cleared, b) = run(2.5);
        assert!(cleared, "a 2.4 s gap clears the history");
        // path.abs is the cumsum of path.step, and path.step is granularity 0 of path.prediction
        let e = layout.entries();
        let (step, abs, pred) = (&b[e[0].offset..], &b[e[1].offset..], &b[e[4].offset..]);
        let (mut x, mut y) = (0.0, 0.0);
        for k in 0..15 {
            x += step[2 * k];
            y += step[2 * k + 1];
            assert_eq!((abs[2 * k], abs[2 * k + 1]), (x, y));
            assert_eq!(step[2 * k], pred[2 * k]);
        }
        assert!(b.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn a_frame_not_learned_from_leaves_the_history_as_if_dropped() {
        let (mut model, layout, o) = setup();
        let mut buf = vec![0.0; layout.len()];
        let mut run = |model: &mut DrivePath, frames: &[(f64, bool)]| {
            model.reset();
            for &(t, learn) in frames {
                let mut out = layout.split(&mut buf).expect("layout");
                model
                    .forward_learning(&inputs(&o, t), &mut out, learn)
                    .expect("frame");
            }
            buf.clone()
        };
        // Frame 2 (0.2 s) invalid: not learned from, so frame 3 equals the run without it.
        let skipped = run(
            &mut model,
            &[(0.0, true), (0.1, true), (0.2, false), (0.3, true)],
        );
        let dropped = run(&mut model, &[(0.0, true), (0.1, true), (0.3, true)]);
        assert_eq!(skipped, dropped);
        // The check can fail: learning frame 2 gives another frame 3 (one more history entry).
        let learned = run(
            &mut model,
            &[(0.0, true), (0.1, true), (0.2, true), (0.3, true)],
        );
        assert_ne!(learned, dropped);
        // A frame not learned from after a gap does not clear the history either.
        let gap = run(
            &mut model,
            &[(0.0, true), (0.1, true), (9.0, false), (0.3, true)],
        );
        assert_eq!(gap, dropped);
    }
}
