//! The official longitudinal planning module, `head.longitudinal_head` (official class
//! `DrivePathPredictor` in `projects_sp/mmdet3d_plugin/models/drive_path/drive_path_predictor.py`,
//! driven by `models/unified_head.py UnifiedHead.forward` after the six decoder layers;
//! `docs/longitudinal.md` documents every choice and quirk with its official source).
//!
//! One frame: 30 query sets (M = 6 drive-path modes × S = 5 constant speeds, index
//! `S·mode + speed`) of 16 step queries. Anchors are built at run time from the speeds along
//! each mode's 2 m path ([`path`]); the perceived agents are prepared ([`agents`]); then K
//! layers of `reference_cross_gnn, norm, cross_gnn, norm, map_cross_gnn, norm,
//! mutil_step_fusion, norm, ffn, refine` (weights `layers.{10k + 0..9}`). Outputs:
//! [`LongitudinalOutputs`].
//!
//! Everything is sized at load; [`LongitudinalHead::forward`] allocates nothing once its
//! kernel scratch has grown (first frame).
//!
//! Tracing spans (timed per block by `examples/bench_planning`): `longitudinal` (the frame
//! after validation), `longitudinal_layer{layer}` and, inside it, one span per op group:
//! `longitudinal_reference`, `_agents`, `_map`, `_temporal`, `_ffn`, `_refine`.

pub mod agents;
pub mod block_ar;
pub mod path;
pub mod refine;

use aligndrive_config::{LongitudinalConfig, ModelConfig};
use aligndrive_nn::{
    AsymmetricFfn, AttnMask, AttnScratch, DistanceAttention, DistanceAttnScratch, FfnScratch, Init,
    LayerNorm, Linear, MultiheadAttention, Precision, Seq, SeqScratch, Tensor, Vb,
    gen_sineembed_for_position, relu_inplace, sigmoid, sincos_1d_table_vec, topk_indices_into,
};

pub use agents::{AgentDims, Agents, BOX_DIM, LightRule};
pub use block_ar::{BlockAr, BlockArScratch};
pub use path::PathGeometry;
pub use refine::SpeedAwareRefine;

/// The weight prefix of the longitudinal head.
pub const HEAD_PREFIX: &str = "head.longitudinal_head";
/// Weights per layer in the official flat op list.
pub const OPS_PER_LAYER: usize = 10;
/// Sine-embedding width per corner coordinate pair (official `hidden_dim=16`).
pub const CORNER_EMBED: usize = 16;
/// Corners per box.
pub const CORNERS: usize = 4;

/// Errors of the longitudinal head.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LongitudinalError {
    /// An input or output slice has the wrong length.
    #[error(
        "longitudinal: `{name}` has {got} values, expected {expected} (check the producer and the [model]/[longitudinal] sizes)"
    )]
    Shape {
        /// Which tensor.
        name: &'static str,
        /// Values expected.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// An input holds NaN or ±inf.
    #[error(
        "longitudinal: input `{name}` holds a non-finite value at flat index {index} (the producer emitted garbage; the frame is rejected)"
    )]
    NonFinite {
        /// Which input.
        name: &'static str,
        /// First bad index.
        index: usize,
    },
    /// The sizes cannot build this head.
    #[error("longitudinal: {0}")]
    Config(String),
    /// An output came out non-finite (inputs far outside the trained range, e.g. a huge
    /// log-size in `det.anchor`); the frame is rejected rather than published.
    #[error(
        "longitudinal: output `{name}` is non-finite at flat index {index}; the inputs are out of range (check det.anchor sizes and the drive paths)"
    )]
    NonFiniteOutput {
        /// Which output.
        name: &'static str,
        /// First bad index.
        index: usize,
    },
    /// The output buffer is too short for [`LongitudinalLayout`].
    #[error(
        "longitudinal: output buffer holds {got} values, the layout needs {expected} (size the sample with LongitudinalLayout::len)"
    )]
    BufferSize {
        /// Values given.
        got: usize,
        /// Values needed.
        expected: usize,
    },
}

/// Input sizes the head is built for (from the producers' configs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LongitudinalDims {
    /// Embedding width C.
    pub embed_dims: usize,
    /// Detection queries Na.
    pub num_det: usize,
    /// Detection classes (must equal `longitudinal.agent_classes`).
    pub det_classes: usize,
    /// Steps of `det.traj` (2 Hz).
    pub det_traj_steps: usize,
    /// Map queries Nm.
    pub num_map: usize,
    /// Map classes.
    pub map_classes: usize,
    /// Points per map polyline P.
    pub map_points: usize,
    /// `[model].precision`, resolved: the FFNs and the BlockAR MLPs run at it.
    pub precision: Precision,
}

impl LongitudinalDims {
    /// From `[model]` (`det.traj` has the official 6 steps at 2 Hz; [`LongitudinalHead::load`]
    /// checks that the detection classes equal `longitudinal.agent_classes`, the rows of
    /// `agents_class_embedding`).
    pub fn from_config(model: &ModelConfig) -> Self {
        Self {
            embed_dims: model.embed_dims,
            num_det: model.det_queries,
            det_classes: model.det_classes,
            det_traj_steps: crate::perception::TRAJ_STEPS,
            num_map: model.map_queries,
            map_classes: model.map_classes,
            map_points: model.map_points,
            precision: crate::precision(model),
        }
    }
}

/// One frame's inputs, read in place (row-major slices; shapes in the field docs).
#[derive(Clone, Copy, Debug)]
pub struct LongitudinalInputs<'a> {
    /// `det.anchor [Na, 11]` (final det prediction).
    pub det_anchor: &'a [f32],
    /// `det.cls [Na, classes]` (final det logits).
    pub det_cls: &'a [f32],
    /// `det.traj [Na, Td, 2]` (final per-step trajectory, 2 Hz).
    pub det_traj: &'a [f32],
    /// `map.anchor [Nm, 2P]`.
    pub map_anchor: &'a [f32],
    /// `map.cls [Nm, map classes]` (logits).
    pub map_cls: &'a [f32],
    /// `map.final_feat [Nm, C]`.
    pub map_feat: &'a [f32],
    /// `map.final_embed [Nm, C]`.
    pub map_embed: &'a [f32],
    /// The 2 m path of each mode, per-step `[M, 2T]` (drive-path head, final layer).
    pub drive_paths: &'a [f32],
    /// The mean final plan feature of each mode over its 4 granularities `[M, C]`.
    pub mode_feature: &'a [f32],
}

/// Where [`LongitudinalHead::forward`] writes: views into one flat `[f32]` buffer (usually the
/// loaned shared-memory sample), carved by [`LongitudinalLayout::split`]. Names in
/// [`OUTPUT_NAMES`] order; indices and the light state are stored as exact f32 integers.
#[derive(Debug)]
pub struct LongitudinalOutputs<'a> {
    /// `long.candidates [M, S, T, 2]`: final per-step candidates (5 Hz, on the mode's path).
    pub candidates: &'a mut [f32],
    /// `long.candidates_abs [M, S, T, 2]`: their cumulative positions (ego frame, m).
    pub candidates_abs: &'a mut [f32],
    /// `long.scores [M, S]`: final logits (mean over the step queries of `score_layer`).
    pub scores: &'a mut [f32],
    /// `long.distances [M, S, T]`: final `predicted_distance` (per step, before projection).
    pub distances: &'a mut [f32],
    /// `long.anchors [M, S, T, 2]`: the run-time speed anchors, per step.
    pub anchors: &'a mut [f32],
    /// `long.agent_index [K]`: selected det query indices (top-K order).
    pub agent_index: &'a mut [f32],
    /// `long.agent_confidence [K]`: their max σ(cls) (not zeroed).
    pub agent_confidence: &'a mut [f32],
    /// `long.agent_class [K]`: their argmax class.
    pub agent_class: &'a mut [f32],
    /// `long.agent_corners [K, T+1, 4, 2]`: box corners at 5 Hz (t = 0 … T·0.2 s).
    pub agent_corners: &'a mut [f32],
    /// `long.agent_centers [K, T+1, 2]`: box centres at 5 Hz.
    pub agent_centers: &'a mut [f32],
    /// `long.light_state [1]`: 0 none, 1/2/3 = `traffic_light_0/1/2`.
    pub light_state: &'a mut [f32],
}

/// Output names, in [`LongitudinalLayout`] order (the reference export's `f{k}.<name>`).
pub const OUTPUT_NAMES: [&str; 11] = [
    "long.candidates",
    "long.candidates_abs",
    "long.scores",
    "long.distances",
    "long.anchors",
    "long.agent_index",
    "long.agent_confidence",
    "long.agent_class",
    "long.agent_corners",
    "long.agent_centers",
    "long.light_state",
];

/// One named tensor of a [`LongitudinalLayout`].
pub type LongitudinalEntry = crate::layout::TensorEntry;

/// Named offsets of every longitudinal output inside one flat `[f32]` buffer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LongitudinalLayout {
    entries: Vec<LongitudinalEntry>,
    total: usize,
}

impl LongitudinalLayout {
    /// The layout of `head`'s outputs.
    pub fn new(head: &LongitudinalHead) -> Self {
        Self::from_sizes(head.modes, head.speeds.len(), head.points, head.top_k)
    }

    /// The layout a head built from `cfg` writes (for consumers that load no head).
    pub fn from_config(cfg: &LongitudinalConfig) -> Self {
        Self::from_sizes(
            cfg.modes,
            cfg.speed_range.len(),
            cfg.path_points,
            cfg.agents_top_k,
        )
    }

    fn from_sizes(m: usize, s: usize, t: usize, k: usize) -> Self {
        let u = t + 1;
        let shapes = [
            vec![m, s, t, 2],
            vec![m, s, t, 2],
            vec![m, s],
            vec![m, s, t],
            vec![m, s, t, 2],
            vec![k],
            vec![k],
            vec![k],
            vec![k, u, CORNERS, 2],
            vec![k, u, 2],
            vec![1],
        ];
        let (entries, total) = crate::layout::pack(OUTPUT_NAMES.iter().copied().zip(shapes));
        Self { entries, total }
    }

    /// Every entry, in order.
    pub fn entries(&self) -> &[LongitudinalEntry] {
        &self.entries
    }

    /// Total values.
    pub fn len(&self) -> usize {
        self.total
    }

    /// Whether the layout is empty (never, for a loaded head).
    pub fn is_empty(&self) -> bool {
        self.total == 0
    }

    /// Carves the output views out of one flat buffer (no allocation).
    pub fn split<'a>(
        &self,
        buf: &'a mut [f32],
    ) -> Result<LongitudinalOutputs<'a>, LongitudinalError> {
        if buf.len() < self.total {
            return Err(LongitudinalError::BufferSize {
                got: buf.len(),
                expected: self.total,
            });
        }
        let mut rest = buf;
        let mut take = |i: usize| {
            let (a, b) = std::mem::take(&mut rest).split_at_mut(self.entries[i].len);
            rest = b;
            a
        };
        Ok(LongitudinalOutputs {
            candidates: take(0),
            candidates_abs: take(1),
            scores: take(2),
            distances: take(3),
            anchors: take(4),
            agent_index: take(5),
            agent_confidence: take(6),
            agent_class: take(7),
            agent_corners: take(8),
            agent_centers: take(9),
            light_state: take(10),
        })
    }
}

/// Per-layer intermediates for parity (allocated by [`LongitudinalTrace::new`]).
#[derive(Clone, Debug, Default)]
pub struct LongitudinalTrace {
    /// Per layer: features after each op stage, `[Q, T+1, C]` each:
    /// `[reference (normed), cross (normed), map (normed), temporal (normed), ffn]`.
    pub feat: Vec<[Vec<f32>; 5]>,
    /// Per layer: the refined per-step anchors `[Q, 2T]`.
    pub prediction: Vec<Vec<f32>>,
    /// Per layer: scores `[M, S]`.
    pub scores: Vec<Vec<f32>>,
    /// Per layer: predicted distances `[Q, T]`.
    pub distance: Vec<Vec<f32>>,
    /// Agent step embeddings (traj encoder + class) `[K, T+1, C]`.
    pub agent_embed: Vec<f32>,
    /// Agent distances `[K]`.
    pub agent_dist: Vec<f32>,
    /// Map top-k indices `[Fm]`.
    pub map_index: Vec<u32>,
    /// Map distances `[Fm]`.
    pub map_dist: Vec<f32>,
    /// Reference-attention key per query set (path embedding + mode feature) `[Q, C]`.
    pub path_embed: Vec<f32>,
}

impl LongitudinalTrace {
    /// Buffers for `head`.
    pub fn new(head: &LongitudinalHead) -> Self {
        let (q, t, u, e) = (head.queries(), head.points, head.steps(), head.e);
        let n = head.layers.len();
        let feat = q * u * e;
        Self {
            feat: (0..n)
                .map(|_| std::array::from_fn(|_| vec![0.0; feat]))
                .collect(),
            prediction: vec![vec![0.0; q * 2 * t]; n],
            scores: vec![vec![0.0; q]; n],
            distance: vec![vec![0.0; q * t]; n],
            agent_embed: vec![0.0; head.top_k * u * e],
            agent_dist: vec![0.0; head.top_k],
            map_index: vec![0; head.map_k],
            map_dist: vec![0.0; head.map_k],
            path_embed: vec![0.0; q * e],
        }
    }
}

/// One decoder layer's weights (official ops `layers.{10k + i}`).
#[derive(Clone, Debug)]
struct Layer {
    reference: MultiheadAttention,
    reference_norm: LayerNorm,
    cross: DistanceAttention,
    cross_norm: LayerNorm,
    map: DistanceAttention,
    map_norm: LayerNorm,
    temporal: BlockAr,
    temporal_norm: LayerNorm,
    ffn: AsymmetricFfn,
    refine: SpeedAwareRefine,
}

/// Scratch of one forward (sized at load; kernel scratch grows on the first frame).
#[derive(Clone, Debug)]
struct State {
    anchor: Vec<f32>,
    embed: Vec<f32>,
    path_kv: Vec<f32>,
    f: Vec<f32>,
    q: Vec<f32>,
    out: Vec<f32>,
    agent_embed: Vec<f32>,
    agent_kv: Vec<f32>,
    agent_dist: Vec<f32>,
    corner_embed: Vec<f32>,
    map_conf: Vec<f32>,
    map_order: Vec<usize>,
    map_key: Vec<f32>,
    map_val: Vec<f32>,
    map_dist: Vec<f32>,
    reg: Vec<f32>,
    score: Vec<f32>,
    dist: Vec<f32>,
    mode_embed: Vec<f32>,
    geo: Vec<PathGeometry>,
    anchor_geo: PathGeometry,
    agents: Agents,
    mha: AttnScratch,
    da: DistanceAttnScratch,
    ar: BlockArScratch,
    ffn: FfnScratch,
    seq: SeqScratch,
}

/// The official longitudinal head (see the module docs).
#[derive(Clone, Debug)]
pub struct LongitudinalHead {
    cfg: LongitudinalConfig,
    dims: LongitudinalDims,
    e: usize,
    modes: usize,
    speeds: Vec<f32>,
    points: usize,
    top_k: usize,
    map_k: usize,
    light: LightRule,
    class_embed: Tensor,
    instance_feature: Tensor,
    anchor_encoder: Seq,
    traj_encoder: Linear,
    history_embedding: Tensor,
    agent_pe: Vec<f32>,
    step_pe: Vec<f32>,
    layers: Vec<Layer>,
    st: State,
}

impl LongitudinalHead {
    /// Builds the head from the checkpoint root `vb_root` (it requests every tensor under
    /// [`HEAD_PREFIX`]; the caller finishes the weight source strictly).
    pub fn load(
        vb_root: &Vb,
        cfg: &LongitudinalConfig,
        dims: LongitudinalDims,
    ) -> Result<Self, LongitudinalError> {
        let e = dims.embed_dims;
        let (m, t, k, fm) = (cfg.modes, cfg.path_points, cfg.agents_top_k, cfg.map_top_k);
        let s = cfg.speed_range.len();
        let u = t + 1;
        let bad = |m: String| Err(LongitudinalError::Config(m));
        if e == 0 || !e.is_multiple_of(2) || cfg.num_heads == 0 || !e.is_multiple_of(cfg.num_heads)
        {
            return bad(format!(
                "embed_dims {e} must be even and divisible by longitudinal.num_heads ({})",
                cfg.num_heads
            ));
        }
        if dims.det_classes != cfg.agent_classes {
            return bad(format!(
                "detection classes ({}) differ from longitudinal.agent_classes ({})",
                dims.det_classes, cfg.agent_classes
            ));
        }
        if k > dims.num_det || k == 0 {
            return bad(format!(
                "longitudinal.agents_top_k ({k}) must lie in 1..={} (detection queries)",
                dims.num_det
            ));
        }
        if fm > dims.num_map || fm == 0 {
            return bad(format!(
                "longitudinal.map_top_k ({fm}) must lie in 1..={} (map queries)",
                dims.num_map
            ));
        }
        let adims = AgentDims {
            num_det: dims.num_det,
            classes: dims.det_classes,
            traj_steps: dims.det_traj_steps,
            top_k: k,
            steps: u,
        };
        if adims.interpolated_points() < u {
            return bad(format!(
                "{} detection trajectory steps at 2 Hz give {} points at 5 Hz, fewer than the {u} step queries (longitudinal.path_points + 1)",
                dims.det_traj_steps,
                adims.interpolated_points()
            ));
        }
        if m == 0 || s == 0 || t < 2 {
            return bad("modes, speed_range and path_points (>= 2) must be non-empty".into());
        }
        let vb = vb_root.pp(HEAD_PREFIX);
        let table = |rows: usize| sincos_1d_table_vec(e, rows);
        let class_embed = vb.get(
            &[cfg.agent_classes, e],
            "agents_class_embedding",
            Init::Values(table(cfg.agent_classes)),
        );
        let instance_feature = vb.pp("instance_bank").get(
            &[m * s, u, e],
            "instance_feature",
            Init::Normal {
                mean: 0.0,
                std: 1.0,
            },
        );
        let anchor_encoder = Seq::lrl(&vb.pp("anchor_encoder").pp("pos_fc"), e, 1, 2, 2 * t);
        let traj_encoder = Linear::load(
            &vb.pp("traj_encoder").pp(0),
            CORNERS * CORNER_EMBED,
            e,
            true,
        );
        let history_embedding = vb.pp("HistoryPlanBank").get(
            &[cfg.history_slots, e],
            "temporal_posi_embedding",
            Init::Values(table(cfg.history_slots)),
        );
        let layers = (0..cfg.layers)
            .map(|l| {
                let at = |i: usize| vb.pp("layers").pp(OPS_PER_LAYER * l + i);
                Layer {
                    reference: MultiheadAttention::load(&at(0).pp("attn"), e, cfg.num_heads),
                    reference_norm: LayerNorm::load(&at(1), e),
                    cross: DistanceAttention::load(&at(2).pp("attn"), e, cfg.num_heads),
                    cross_norm: LayerNorm::load(&at(3), e),
                    map: DistanceAttention::load(&at(4).pp("attn"), e, cfg.num_heads),
                    map_norm: LayerNorm::load(&at(5), e),
                    temporal: BlockAr::load(&at(6), e, cfg.num_heads, dims.precision),
                    temporal_norm: LayerNorm::load(&at(7), e),
                    ffn: AsymmetricFfn::load(&at(8), e, cfg.ffn_dims, e)
                        .with_precision(dims.precision),
                    refine: SpeedAwareRefine::load(&at(9), e),
                }
            })
            .collect();
        // Official speeds: numpy means (f64) × speed_scale (f64), cast to f32 by
        // `speed_set.to(drive_path.dtype)`.
        let speeds = cfg
            .speeds()
            .iter()
            .map(|v| (v * cfg.step_dt) as f32)
            .collect();
        let q = m * s;
        let st = State {
            anchor: vec![0.0; q * 2 * t],
            embed: vec![0.0; q * e],
            path_kv: vec![0.0; q * e],
            f: vec![0.0; q * u * e],
            q: vec![0.0; q * u * e],
            out: vec![0.0; q * u * e],
            agent_embed: vec![0.0; k * u * e],
            agent_kv: vec![0.0; u * k * e],
            agent_dist: vec![0.0; u * k],
            corner_embed: vec![0.0; k * u * CORNERS * CORNER_EMBED],
            map_conf: vec![0.0; dims.num_map],
            map_order: Vec::with_capacity(dims.num_map),
            map_key: vec![0.0; fm * e],
            map_val: vec![0.0; fm * e],
            map_dist: vec![0.0; fm],
            reg: vec![0.0; q * u],
            score: vec![0.0; q * u],
            dist: vec![0.0; q * t],
            mode_embed: vec![0.0; m * e],
            geo: (0..m).map(|_| PathGeometry::new(t)).collect(),
            anchor_geo: PathGeometry::new(t),
            agents: Agents::new(adims),
            mha: AttnScratch::default(),
            da: DistanceAttnScratch::default(),
            ar: BlockArScratch::default(),
            ffn: FfnScratch::default(),
            seq: SeqScratch::default(),
        };
        Ok(Self {
            light: LightRule {
                classes: cfg.light_classes.clone(),
                max_angle_deg: cfg.light_max_angle_deg,
                min_dist: cfg.light_min_dist,
                max_dist: cfg.light_max_dist,
            },
            cfg: cfg.clone(),
            dims,
            e,
            modes: m,
            speeds,
            points: t,
            top_k: k,
            map_k: fm,
            class_embed,
            instance_feature,
            anchor_encoder,
            traj_encoder,
            history_embedding,
            agent_pe: table(k),
            step_pe: table(u),
            layers,
            st,
        })
    }

    /// Query sets Q = M·S.
    pub fn queries(&self) -> usize {
        self.modes * self.speeds.len()
    }

    /// Step queries per set (T+1).
    pub fn steps(&self) -> usize {
        self.points + 1
    }

    /// The input sizes the head was built for.
    pub fn dims(&self) -> LongitudinalDims {
        self.dims
    }

    /// The configuration it was built from.
    pub fn config(&self) -> &LongitudinalConfig {
        &self.cfg
    }

    /// `HistoryPlanBank.temporal_posi_embedding [history_slots, C]`: loaded because the
    /// checkpoint holds it, never read (the SOTA op list has no temporal op; the official
    /// `HistoryPlanBank.get` output is unused).
    pub fn history_embedding(&self) -> &Tensor {
        &self.history_embedding
    }

    fn validate(&self, x: &LongitudinalInputs<'_>) -> Result<(), LongitudinalError> {
        let d = &self.dims;
        let e = self.e;
        let t = self.points;
        for (name, v, n) in [
            ("det.anchor", x.det_anchor, d.num_det * BOX_DIM),
            ("det.cls", x.det_cls, d.num_det * d.det_classes),
            ("det.traj", x.det_traj, d.num_det * d.det_traj_steps * 2),
            ("map.anchor", x.map_anchor, d.num_map * d.map_points * 2),
            ("map.cls", x.map_cls, d.num_map * d.map_classes),
            ("map.final_feat", x.map_feat, d.num_map * e),
            ("map.final_embed", x.map_embed, d.num_map * e),
            ("path.step", x.drive_paths, self.modes * 2 * t),
            ("path.mode_feat", x.mode_feature, self.modes * e),
        ] {
            if v.len() != n {
                return Err(LongitudinalError::Shape {
                    name,
                    expected: n,
                    got: v.len(),
                });
            }
            if let Some(index) = v.iter().position(|a| !a.is_finite()) {
                return Err(LongitudinalError::NonFinite { name, index });
            }
        }
        Ok(())
    }

    fn check_outputs(&self, o: &LongitudinalOutputs<'_>) -> Result<(), LongitudinalError> {
        let (q, t, k) = (self.queries(), self.points, self.top_k);
        let u = t + 1;
        for (name, got, expected) in [
            ("long.candidates", o.candidates.len(), q * t * 2),
            ("long.candidates_abs", o.candidates_abs.len(), q * t * 2),
            ("long.scores", o.scores.len(), q),
            ("long.distances", o.distances.len(), q * t),
            ("long.anchors", o.anchors.len(), q * t * 2),
            ("long.agent_index", o.agent_index.len(), k),
            ("long.agent_confidence", o.agent_confidence.len(), k),
            ("long.agent_class", o.agent_class.len(), k),
            (
                "long.agent_corners",
                o.agent_corners.len(),
                k * u * CORNERS * 2,
            ),
            ("long.agent_centers", o.agent_centers.len(), k * u * 2),
            ("long.light_state", o.light_state.len(), 1),
        ] {
            if got != expected {
                return Err(LongitudinalError::Shape {
                    name,
                    expected,
                    got,
                });
            }
        }
        Ok(())
    }

    /// Runs one frame into `out`. Allocates nothing once the kernel scratch has grown.
    pub fn forward(
        &mut self,
        x: &LongitudinalInputs<'_>,
        out: &mut LongitudinalOutputs<'_>,
    ) -> Result<(), LongitudinalError> {
        self.forward_traced(x, out, None)
    }

    /// [`LongitudinalHead::forward`] that also copies the per-layer intermediates into
    /// `trace` (parity).
    pub fn forward_traced(
        &mut self,
        x: &LongitudinalInputs<'_>,
        out: &mut LongitudinalOutputs<'_>,
        mut trace: Option<&mut LongitudinalTrace>,
    ) -> Result<(), LongitudinalError> {
        self.validate(x)?;
        self.check_outputs(out)?;
        let _span = tracing::info_span!("longitudinal").entered();
        let (e, t, u, k, fm) = (self.e, self.points, self.steps(), self.top_k, self.map_k);
        let (m, s) = (self.modes, self.speeds.len());
        let q = m * s;
        let st = &mut self.st;

        // Anchors (DrivePathBank.get): per mode and speed, from the vertex-differenced path.
        for mi in 0..m {
            let path = &x.drive_paths[mi * 2 * t..(mi + 1) * 2 * t];
            st.anchor_geo.set(path, true);
            st.geo[mi].set(path, false);
            for (si, &step) in self.speeds.iter().enumerate() {
                let qi = mi * s + si;
                st.anchor_geo.speed_anchor(
                    step,
                    self.cfg.anchor_segments,
                    &mut st.anchor[qi * 2 * t..(qi + 1) * 2 * t],
                );
            }
        }
        out.anchors.copy_from_slice(&st.anchor);
        self.anchor_encoder
            .forward(&st.anchor, q, &mut st.embed, &mut st.seq);
        // Reference key: anchor_encoder(drive path) + the mode's mean plan feature.
        self.anchor_encoder
            .forward(x.drive_paths, m, &mut st.mode_embed, &mut st.seq);
        for qi in 0..q {
            let mi = qi / s;
            let dst = &mut st.path_kv[qi * e..(qi + 1) * e];
            let (mf, me) = (&x.mode_feature[mi * e..], &st.mode_embed[mi * e..]);
            for ((d, a), b) in dst.iter_mut().zip(mf).zip(me) {
                *d = a + b;
            }
        }
        st.f.copy_from_slice(&self.instance_feature.data);

        // Agents (obtain_perception_object_features).
        st.agents.prepare(
            x.det_anchor,
            x.det_cls,
            x.det_traj,
            self.cfg.agent_confidence,
            &self.light,
        );
        let ag = &st.agents;
        gen_sineembed_for_position(
            &ag.corners,
            k * u * CORNERS,
            2,
            CORNER_EMBED,
            &mut st.corner_embed,
        );
        self.traj_encoder
            .forward(&st.corner_embed, k * u, &mut st.agent_embed);
        relu_inplace(&mut st.agent_embed);
        for j in 0..k {
            let cls = ag.class[j] as usize;
            let ce = &self.class_embed.data[cls * e..(cls + 1) * e];
            for ti in 0..u {
                let row = &mut st.agent_embed[(j * u + ti) * e..(j * u + ti + 1) * e];
                row.iter_mut().zip(ce).for_each(|(a, b)| *a += b);
                // cross_gnn key/value: step-t embedding + the agent's sin-cos index, t-major
                let kv = &mut st.agent_kv[(ti * k + j) * e..(ti * k + j + 1) * e];
                let pe = &self.agent_pe[j * e..(j + 1) * e];
                for ((d, a), b) in kv.iter_mut().zip(row.iter()).zip(pe) {
                    *d = a + b;
                }
                st.agent_dist[ti * k + j] = ag.dist[j];
            }
        }

        // Map (perception_cross_gnn): top-Fm by max σ(cls).
        let (nm, cm, p) = (
            self.dims.num_map,
            self.dims.map_classes,
            self.dims.map_points,
        );
        for i in 0..nm {
            st.map_conf[i] = x.map_cls[i * cm..(i + 1) * cm]
                .iter()
                .map(|&v| sigmoid(v))
                .fold(f32::NEG_INFINITY, f32::max);
        }
        topk_indices_into(&st.map_conf, fm, &mut st.map_order);
        for (j, &i) in st.map_order.iter().enumerate() {
            for c in 0..e {
                let (f, em) = (x.map_feat[i * e + c], x.map_embed[i * e + c]);
                st.map_key[j * e + c] = f + em;
                st.map_val[j * e + c] = f;
            }
            let pts = &x.map_anchor[i * 2 * p..(i + 1) * 2 * p];
            let (mut sx, mut sy) = (0.0f32, 0.0f32);
            for pt in pts.chunks_exact(2) {
                sx += pt[0];
                sy += pt[1];
            }
            let (mx, my) = (sx / p as f32, sy / p as f32);
            st.map_dist[j] = (mx * mx + my * my).sqrt();
        }
        if let Some(tr) = trace.as_deref_mut() {
            tr.agent_embed.copy_from_slice(&st.agent_embed);
            tr.agent_dist.copy_from_slice(&st.agents.dist);
            for (d, &i) in tr.map_index.iter_mut().zip(&st.map_order) {
                *d = i as u32;
            }
            tr.map_dist.copy_from_slice(&st.map_dist);
            tr.path_embed.copy_from_slice(&st.path_kv);
        }

        let rows = q * u;
        for (li, layer) in self.layers.iter().enumerate() {
            let _layer_span = tracing::info_span!("longitudinal_layer", layer = li).entered();
            // (1) reference_cross_gnn: each set's 16 queries attend to its path key.
            let op = tracing::info_span!("longitudinal_reference").entered();
            layer.reference.forward_batched(
                q,
                u,
                1,
                &st.f,
                &st.path_kv,
                &st.path_kv,
                AttnMask::None,
                &mut st.out,
                &mut st.mha,
            );
            add_into(&mut st.f, &st.out);
            layer.reference_norm.forward_inplace(&mut st.f, rows);
            trace_feat(&mut trace, li, 0, &st.f);
            drop(op);

            // (2) cross_gnn per step t: the Q queries (f + e) attend to the K agents' step-t
            // embeddings; the residual is the query with e.
            let op = tracing::info_span!("longitudinal_agents").entered();
            for qi in 0..q {
                for ti in 0..u {
                    let src = &st.f[(qi * u + ti) * e..(qi * u + ti + 1) * e];
                    let em = &st.embed[qi * e..(qi + 1) * e];
                    let dst = &mut st.q[(ti * q + qi) * e..(ti * q + qi + 1) * e];
                    for ((d, a), b) in dst.iter_mut().zip(src).zip(em) {
                        *d = a + b;
                    }
                }
            }
            layer.cross.forward_batched(
                u,
                q,
                k,
                &st.q,
                &st.agent_kv,
                &st.agent_kv,
                Some(&st.agent_dist),
                &mut st.out,
                &mut st.da,
            );
            for qi in 0..q {
                for ti in 0..u {
                    let a = (ti * q + qi) * e;
                    let dst = &mut st.f[(qi * u + ti) * e..(qi * u + ti + 1) * e];
                    let (qa, oa) = (&st.q[a..a + e], &st.out[a..a + e]);
                    for ((d, x), y) in dst.iter_mut().zip(qa).zip(oa) {
                        *d = x + y;
                    }
                }
            }
            layer.cross_norm.forward_inplace(&mut st.f, rows);
            trace_feat(&mut trace, li, 1, &st.f);
            drop(op);

            // (3) map_cross_gnn: all Q·16 queries (query_pos = e) attend to the top-Fm map.
            let op = tracing::info_span!("longitudinal_map").entered();
            add_embed(&st.f, &st.embed, u, e, &mut st.q);
            layer.map.forward_batched(
                1,
                rows,
                fm,
                &st.q,
                &st.map_key,
                &st.map_val,
                Some(&st.map_dist),
                &mut st.out,
                &mut st.da,
            );
            add_into(&mut st.f, &st.out);
            layer.map_norm.forward_inplace(&mut st.f, rows);
            trace_feat(&mut trace, li, 2, &st.f);
            drop(op);

            // (4) mutil_step_fusion: x = f + PE_t + e, BlockAR over the 16 steps of each set.
            let op = tracing::info_span!("longitudinal_temporal").entered();
            for qi in 0..q {
                for ti in 0..u {
                    let row = &mut st.f[(qi * u + ti) * e..(qi * u + ti + 1) * e];
                    let pe = &self.step_pe[ti * e..(ti + 1) * e];
                    let em = &st.embed[qi * e..(qi + 1) * e];
                    for ((r, p), m) in row.iter_mut().zip(pe).zip(em) {
                        *r = *r + p + m;
                    }
                }
            }
            layer.temporal.forward(&mut st.f, q, u, &mut st.ar);
            layer.temporal_norm.forward_inplace(&mut st.f, rows);
            trace_feat(&mut trace, li, 3, &st.f);
            drop(op);

            // (5) ffn (AsymmetricFFN with identity_fc).
            let op = tracing::info_span!("longitudinal_ffn").entered();
            layer.ffn.forward(&st.f, rows, &mut st.out, &mut st.ffn);
            std::mem::swap(&mut st.f, &mut st.out);
            trace_feat(&mut trace, li, 4, &st.f);
            drop(op);

            // (6) refine (and the re-encoded anchors).
            let _op = tracing::info_span!("longitudinal_refine").entered();
            add_embed(&st.f, &st.embed, u, e, &mut st.q);
            layer
                .refine
                .heads(&st.q, &st.f, rows, &mut st.reg, &mut st.score, &mut st.seq);
            for qi in 0..q {
                let mi = qi / s;
                let sc = &st.score[qi * u..(qi + 1) * u];
                out.scores[qi] = sc.iter().sum::<f32>() / u as f32;
                for ti in 0..t {
                    let (ax, ay) = (
                        st.anchor[qi * 2 * t + 2 * ti],
                        st.anchor[qi * 2 * t + 2 * ti + 1],
                    );
                    st.dist[qi * t + ti] = st.reg[qi * u + ti + 1] + (ax * ax + ay * ay).sqrt();
                }
                st.geo[mi].project_distances(
                    &st.dist[qi * t..(qi + 1) * t],
                    self.cfg.path_projection,
                    &mut st.anchor[qi * 2 * t..(qi + 1) * 2 * t],
                );
            }
            self.anchor_encoder
                .forward(&st.anchor, q, &mut st.embed, &mut st.seq);
            if let Some(tr) = trace.as_deref_mut() {
                tr.prediction[li].copy_from_slice(&st.anchor);
                tr.scores[li].copy_from_slice(out.scores);
                tr.distance[li].copy_from_slice(&st.dist);
            }
        }

        out.candidates.copy_from_slice(&st.anchor);
        out.distances.copy_from_slice(&st.dist);
        for qi in 0..q {
            let (mut cx, mut cy) = (0.0f64, 0.0f64);
            for ti in 0..t {
                let i = qi * 2 * t + 2 * ti;
                cx += f64::from(st.anchor[i]);
                cy += f64::from(st.anchor[i + 1]);
                out.candidates_abs[i] = cx as f32;
                out.candidates_abs[i + 1] = cy as f32;
            }
        }
        let ag = &st.agents;
        for j in 0..k {
            out.agent_index[j] = ag.index[j] as f32;
            out.agent_class[j] = ag.class[j] as f32;
        }
        out.agent_confidence.copy_from_slice(&ag.confidence);
        out.agent_corners.copy_from_slice(&ag.corners);
        out.agent_centers.copy_from_slice(&ag.centers);
        out.light_state[0] = ag.light_state as f32;
        for (name, v) in [
            ("long.candidates", &*out.candidates),
            ("long.scores", &*out.scores),
            ("long.agent_corners", &*out.agent_corners),
        ] {
            if let Some(index) = v.iter().position(|a| !a.is_finite()) {
                return Err(LongitudinalError::NonFiniteOutput { name, index });
            }
        }
        Ok(())
    }
}

fn add_into(dst: &mut [f32], src: &[f32]) {
    dst.iter_mut().zip(src).for_each(|(a, b)| *a += b);
}

/// `out[(q, t)] = f[(q, t)] + embed[q]` for `u` steps per set.
fn add_embed(f: &[f32], embed: &[f32], u: usize, e: usize, out: &mut [f32]) {
    for (r, (o, x)) in out.chunks_exact_mut(e).zip(f.chunks_exact(e)).enumerate() {
        let em = &embed[(r / u) * e..(r / u + 1) * e];
        for c in 0..e {
            o[c] = x[c] + em[c];
        }
    }
}

fn trace_feat(trace: &mut Option<&mut LongitudinalTrace>, layer: usize, stage: usize, f: &[f32]) {
    if let Some(tr) = trace.as_deref_mut() {
        tr.feat[layer][stage].copy_from_slice(f);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_config::Config;
    use aligndrive_nn::WeightSource;

    fn tiny() -> (LongitudinalConfig, LongitudinalDims) {
        let cfg = Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").expect("tiny");
        let mut d = LongitudinalDims::from_config(&cfg.model);
        d.det_traj_steps = 6;
        (cfg.longitudinal, d)
    }

    #[test]
    fn loads_the_official_names_and_rejects_bad_inputs() {
        let (cfg, dims) = tiny();
        let src = WeightSource::generator(1);
        let head = LongitudinalHead::load(&src.root(), &cfg, dims).expect("head");
        let names: Vec<String> = src.resolved_tensors().into_iter().map(|t| t.0).collect();
        for n in [
            "head.longitudinal_head.agents_class_embedding",
            "head.longitudinal_head.HistoryPlanBank.temporal_posi_embedding",
            "head.longitudinal_head.layers.16.temporal_attn.scale",
            "head.longitudinal_head.layers.18.identity_fc.weight",
            "head.longitudinal_head.layers.19.regress_layers.11.scale",
            "head.longitudinal_head.layers.12.attn.dist_mlp.2.weight",
        ] {
            assert!(names.iter().any(|x| x == n), "missing {n}");
        }
        let mut head = head;
        let layout = LongitudinalLayout::new(&head);
        let mut buf = vec![0.0; layout.len()];
        let err = layout.split(&mut buf[1..]).unwrap_err().to_string();
        assert!(err.contains("LongitudinalLayout::len"), "{err}");
        let mut out = layout.split(&mut buf).expect("layout");
        let z = |n: usize| vec![0.0f32; n];
        let (e, d) = (dims.embed_dims, dims);
        let (a, c, tr) = (z(d.num_det * 11), z(d.num_det * 12), z(d.num_det * 12));
        let (ma, mc, mf) = (
            z(d.num_map * d.map_points * 2),
            z(d.num_map * d.map_classes),
            z(d.num_map * e),
        );
        let mut paths = z(6 * 30);
        let mf6 = z(6 * e);
        paths[3] = f32::NAN;
        let inputs = LongitudinalInputs {
            det_anchor: &a,
            det_cls: &c,
            det_traj: &tr,
            map_anchor: &ma,
            map_cls: &mc,
            map_feat: &mf,
            map_embed: &mf,
            drive_paths: &paths,
            mode_feature: &mf6,
        };
        let err = head.forward(&inputs, &mut out).unwrap_err().to_string();
        assert!(
            err.contains("path.step") && err.contains("index 3"),
            "{err}"
        );
        let short = &c[1..];
        let bad = LongitudinalInputs {
            det_cls: short,
            ..inputs
        };
        let err = head.forward(&bad, &mut out).unwrap_err().to_string();
        assert!(err.contains("det.cls"), "{err}");
        // finite but absurd inputs: a confident agent with a log-size of 200 (exp overflows)
        let mut big = a.clone();
        big[3] = 200.0;
        let mut conf = c.clone();
        conf[0] = 5.0;
        let ok_paths = z(6 * 30);
        let absurd = LongitudinalInputs {
            det_anchor: &big,
            det_cls: &conf,
            drive_paths: &ok_paths,
            ..inputs
        };
        let err = head.forward(&absurd, &mut out).unwrap_err().to_string();
        assert!(err.contains("non-finite"), "{err}");
    }

    #[test]
    fn default_config_runs_on_a_plausible_frame() {
        let cfg =
            Config::from_toml_str(aligndrive_config::DEFAULT_TOML, "default").expect("default");
        let mut dims = LongitudinalDims::from_config(&cfg.model);
        dims.det_classes = cfg.longitudinal.agent_classes;
        dims.det_traj_steps = 6;
        let src = WeightSource::generator(cfg.weights.seed);
        let mut head = LongitudinalHead::load(&src.root(), &cfg.longitudinal, dims).expect("head");
        src.finish(false).expect("weights");
        let e = dims.embed_dims;
        let wave = |n: usize, a: f32| -> Vec<f32> {
            (0..n).map(|i| a * (i as f32 * 0.37).sin()).collect()
        };
        let mut anchor = wave(dims.num_det * BOX_DIM, 1.0);
        for i in 0..dims.num_det {
            anchor[i * BOX_DIM] *= 20.0;
            anchor[i * BOX_DIM + 1] *= 30.0;
        }
        let mut paths = Vec::new();
        for m in 0..6 {
            for t in 0..15 {
                let th = (m as f32 - 2.5) * 0.03 * t as f32;
                paths.extend([2.0 * th.sin(), 2.0 * th.cos()]);
            }
        }
        let (cls, traj) = (
            wave(dims.num_det * dims.det_classes, 3.0),
            wave(dims.num_det * 12, 0.5),
        );
        let (ma, mc) = (
            wave(dims.num_map * dims.map_points * 2, 15.0),
            wave(dims.num_map * dims.map_classes, 2.0),
        );
        let (mf, mm) = (wave(dims.num_map * e, 1.0), wave(6 * e, 1.0));
        let x = LongitudinalInputs {
            det_anchor: &anchor,
            det_cls: &cls,
            det_traj: &traj,
            map_anchor: &ma,
            map_cls: &mc,
            map_feat: &mf,
            map_embed: &mf,
            drive_paths: &paths,
            mode_feature: &mm,
        };
        let layout = LongitudinalLayout::new(&head);
        assert_eq!(layout.entries()[0].shape, [6, 5, 15, 2]);
        assert_eq!(layout.entries()[8].shape, [30, 16, 4, 2]);
        let mut buf = vec![f32::NAN; layout.len()];
        let mut out = layout.split(&mut buf).expect("layout");
        head.forward(&x, &mut out).expect("forward");
        assert!(buf.iter().all(|v| v.is_finite()), "non-finite output");
        // the slowest anchor of the straightest mode covers 15 · 0.05 m
        let a = &buf[layout.entries()[4].offset..];
        let y: f32 = (0..15).map(|t| a[2 * 5 * 15 * 2 + 2 * t + 1]).sum();
        assert!((y - 0.75).abs() < 1e-3, "{y}");
    }
}
