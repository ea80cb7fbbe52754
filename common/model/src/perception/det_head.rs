//! The agent decoder `head.det_head` (official `models/detection3d/detection3d_head.py
//! Sparse4DHead` with `decouple_attn=True`, SOTA op list).
//!
//! Op list `layers.i` (39 entries at L = 6): layer 0 = deformable 0, ffn 1, norm 2, refine 3;
//! layer b ≥ 1 = temp_gnn 7b−3, gnn 7b−2, norm 7b−1, deformable 7b, ffn 7b+1, norm 7b+2,
//! refine 7b+3. `UnifiedHead.forward` runs every layer in two stages split at the deformable op
//! (`Sparse4DHead.forward_one_layer(stage=0|1)`): stage 0 = the ops before it, stage 1 = the
//! deformable op and the rest. Per-head modules: `fc_before [2C, C]`, `fc_after [C, 2C]` (no
//! bias), `anchor_encoder` (SparseBox3DEncoder, `cat`), `instance_bank` (900 anchors, 600
//! cached).
//!
//! Quirks reproduced (`docs/perception-graph.md` §4):
//! - the temporal anchor embedding is encoded once per frame from the projected cached anchors
//!   (`prepare_anchors`) and used by every layer's temp_gnn (`UnifiedHead._forward_task_layer`
//!   re-reads `features['temp_anchor_embed']`, so the per-layer replacement inside
//!   `forward_one_layer` never takes effect);
//! - the refinement's time interval is the det bank's own (`get`'s `time_interval`);
//! - the bank update runs after layer 0's refine (`num_single_frame_decoder = 1`), after that
//!   refine's `prediction` / `classification` were recorded: [`DetState::pred`] keeps the
//!   pre-update anchors that the next layer's fusion reads as `prediction[-1]`.

use aligndrive_nn::{AsymmetricFfn, FeatureMaps, LayerNorm, Linear, MultiheadAttention, Vb};

use super::anchor_encoder::BoxEncoder;
use super::attention::{DecoupledKv, Decoupler};
use super::deformable::{Cameras, Dfa, Residual};
use super::instance_bank::{BankKind, BankSpec, InstanceBank, Pose};
use super::keypoints::KeyPoints;
use super::refine::{BoxRefine, TRAJ_VALUES};
use super::{BOX_DIM, Dims, Scratch, anchors};

/// Index of the deformable op of layer `b` (layer 0 has no op before it).
pub(crate) fn deformable_index(b: usize) -> usize {
    7 * b
}

/// temp_gnn, gnn and norm of a layer b ≥ 1 (stage 0).
#[derive(Debug)]
struct Stage0 {
    temp_gnn: MultiheadAttention,
    gnn: MultiheadAttention,
    norm: LayerNorm,
}

/// One decoder layer.
#[derive(Debug)]
struct DetLayer {
    stage0: Option<Stage0>,
    dfa: Dfa,
    ffn: AsymmetricFfn,
    norm: LayerNorm,
    refine: BoxRefine,
}

/// The det head's per-frame state (the official `det_features` dict).
#[derive(Debug)]
pub(crate) struct DetState {
    /// `instance_feature [Na, C]`.
    pub f: Vec<f32>,
    /// `anchor [Na, 11]`.
    pub a: Vec<f32>,
    /// `anchor_embed [Na, C]`.
    pub e: Vec<f32>,
    /// `temp_anchor_embed [T, C]` (valid when `has_temp`).
    pub temp_e: Vec<f32>,
    /// `prediction[-1] [Na, 11]`: the last refine's output before any bank update.
    pub pred: Vec<f32>,
    /// `classification[-1] [Na, classes]`.
    pub cls: Vec<f32>,
    /// `quality[-1] [Na, 2]`.
    pub quality: Vec<f32>,
    /// `traj[-1] [Na, 12]`.
    pub traj: Vec<f32>,
    /// Deformable output `[Na, 2C]`.
    cat: Vec<f32>,
    /// The bank had memory this frame.
    pub has_temp: bool,
    /// The bank's time interval for the velocity refinement.
    pub dt: f32,
}

impl DetState {
    pub(crate) fn new(d: &Dims) -> Self {
        let (c, na) = (d.c, d.na);
        Self {
            f: vec![0.0; na * c],
            a: vec![0.0; na * BOX_DIM],
            e: vec![0.0; na * c],
            temp_e: vec![0.0; d.det_temporal * c],
            pred: vec![0.0; na * BOX_DIM],
            cls: vec![0.0; na * d.det_classes],
            quality: vec![0.0; na * 2],
            traj: vec![0.0; na * TRAJ_VALUES],
            cat: vec![0.0; na * 2 * c],
            has_temp: false,
            dt: d.default_dt,
        }
    }
}

/// `head.det_head`.
#[derive(Debug)]
pub(crate) struct DetHead {
    layers: Vec<DetLayer>,
    decoupler: Decoupler,
    encoder: BoxEncoder,
    /// The det instance bank (the fusion reads its cache).
    pub bank: InstanceBank,
    na: usize,
    classes: usize,
}

impl DetHead {
    /// Loads `head.det_head.*` from the checkpoint root.
    pub(crate) fn load(root: &Vb, d: &Dims) -> Self {
        let vb = root.pp("head").pp("det_head");
        let (c, h) = (d.c, d.heads);
        let ops = vb.pp("layers");
        let layers = (0..d.layers)
            .map(|b| {
                let k = deformable_index(b);
                let stage0 = (b > 0).then(|| Stage0 {
                    temp_gnn: MultiheadAttention::load(&ops.pp(k - 3).pp("attn"), 2 * c, h),
                    gnn: MultiheadAttention::load(&ops.pp(k - 2).pp("attn"), 2 * c, h),
                    norm: LayerNorm::load(&ops.pp(k - 1), c),
                });
                let dvb = ops.pp(k);
                let kps = KeyPoints::load_box(&dvb.pp("kps_generator"), c, d.det_learnable);
                DetLayer {
                    stage0,
                    dfa: Dfa::load(&dvb, kps, c, d.groups, Residual::Cat),
                    ffn: AsymmetricFfn::load(&ops.pp(k + 1), 2 * c, d.ffn, c)
                        .with_precision(d.precision),
                    norm: LayerNorm::load(&ops.pp(k + 2), c),
                    refine: BoxRefine::load(&ops.pp(k + 3), c, d.det_classes),
                }
            })
            .collect();
        let bank = InstanceBank::load(
            &vb.pp("instance_bank"),
            BankSpec {
                kind: BankKind::Box,
                n: d.na,
                n_temp: d.det_temporal,
                dim: BOX_DIM,
                c,
                decay: d.decay,
                max_dt: d.max_dt,
                default_dt: d.default_dt,
                learned_feature: false,
            },
            anchors::default_det_anchors(d.na),
        );
        Self {
            layers,
            decoupler: Decoupler {
                fc_before: Linear::load(&vb.pp("fc_before"), c, 2 * c, false),
                fc_after: Linear::load(&vb.pp("fc_after"), 2 * c, c, false),
                c,
            },
            encoder: BoxEncoder::load(&vb.pp("anchor_encoder"), c),
            bank,
            na: d.na,
            classes: d.det_classes,
        }
    }

    /// Drops the bank's memory.
    pub(crate) fn reset(&mut self) {
        self.bank.reset();
    }

    /// `get_feature`: queries from the bank (memory projected to `pose`), anchor embeddings,
    /// and the temporal anchor embedding of the cached anchors.
    pub(crate) fn begin(&mut self, ts: f64, pose: &Pose, st: &mut DetState, s: &mut Scratch) {
        let fr = self.bank.get(ts, pose, &mut st.f, &mut st.a);
        st.has_temp = fr.has_temp;
        st.dt = fr.dt;
        self.encoder.forward(&st.a, self.na, &mut st.e, &mut s.enc);
        if fr.has_temp {
            let t = self.bank.cached_anchor.len() / BOX_DIM;
            self.encoder
                .forward(&self.bank.cached_anchor, t, &mut st.temp_e, &mut s.enc);
        }
    }

    /// Stage 0 of layer `b` (temp_gnn, gnn, norm; nothing in layer 0).
    pub(crate) fn stage0(&self, b: usize, st: &mut DetState, s: &mut Scratch) {
        let Some(ops) = &self.layers[b].stage0 else {
            return;
        };
        let na = self.na;
        let kv = if st.has_temp {
            DecoupledKv::Memory {
                f: &self.bank.cached_feature,
                emb: &st.temp_e,
                n: self.bank.cached_feature.len() / self.decoupler.c,
            }
        } else {
            DecoupledKv::SelfNoValue
        };
        self.decoupler
            .forward(&ops.temp_gnn, &mut st.f, &st.e, na, kv, &mut s.attn);
        self.decoupler.forward(
            &ops.gnn,
            &mut st.f,
            &st.e,
            na,
            DecoupledKv::SelfAttn,
            &mut s.attn,
        );
        ops.norm.forward_inplace(&mut st.f, na);
    }

    /// Stage 1 of layer `b`: deformable, ffn, norm, refine (bank update after layer 0), new
    /// anchor embedding.
    pub(crate) fn stage1(
        &mut self,
        b: usize,
        maps: &FeatureMaps,
        cams: &Cameras<'_>,
        st: &mut DetState,
        s: &mut Scratch,
    ) {
        let na = self.na;
        let layer = &self.layers[b];
        debug_assert_eq!(st.cat.len(), na * layer.dfa.out_dim());
        layer
            .dfa
            .forward(&st.f, &st.a, &st.e, na, maps, cams, &mut st.cat, &mut s.dfa);
        layer.ffn.forward(&st.cat, na, &mut st.f, &mut s.ffn);
        layer.norm.forward_inplace(&mut st.f, na);
        layer.refine.forward(
            &st.f,
            &mut st.a,
            &st.e,
            na,
            st.dt,
            &mut st.cls,
            &mut st.quality,
            &mut st.traj,
            &mut s.refine,
        );
        st.pred.copy_from_slice(&st.a);
        if b == 0 {
            self.bank
                .update(&mut st.f, &mut st.a, &st.cls, self.classes);
        }
        self.encoder.forward(&st.a, na, &mut st.e, &mut s.enc);
    }

    /// `update_instance_bank_and_output`: caches the final queries for the next frame.
    pub(crate) fn finish(&mut self, ts: f64, pose: &Pose, st: &DetState) {
        self.bank
            .cache(&st.f, &st.a, &st.cls, self.classes, ts, pose);
    }
}
