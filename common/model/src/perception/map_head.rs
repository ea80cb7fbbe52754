//! The map decoder `head.map_head` (official `models/detection3d/detection3d_head.py
//! Sparse4DHead` with `decouple_attn=False`, the blocks of `models/map/map_blocks.py`).
//!
//! Op list `layers.i` (41 entries at L = 6): layer 0 = gnn 0, norm 1, deformable 2, ffn 3,
//! norm 4, refine 5; layer b ≥ 1 = temp_gnn 7b−1 (`temp_graph_model=None`: an empty slot, no
//! tensors, skipped), gnn 7b, norm 7b+1, deformable 7b+2, ffn 7b+3, norm 7b+4, refine 7b+5.
//! Stage 0 = gnn, norm; stage 1 = deformable, ffn, norm, refine. No temporal memory
//! (`num_temp_instances = 0`: `InstanceBank.cache` returns at once, `update` is a no-op), so the
//! bank only supplies the learned anchors and features.
//! gnn (`graph_model`, not decoupled): `f ← f + MHA(f + e, f + e, f)`.

use aligndrive_nn::{AsymmetricFfn, FeatureMaps, LayerNorm, MultiheadAttention, Vb};

use super::anchor_encoder::PolylineEncoder;
use super::attention::plain;
use super::deformable::{Cameras, Dfa, Residual};
use super::instance_bank::{BankKind, BankSpec, InstanceBank, Pose};
use super::keypoints::KeyPoints;
use super::refine::PolylineRefine;
use super::{Dims, Scratch, anchors};

/// Index of the gnn op of layer `b` (the first op with tensors).
fn gnn_index(b: usize) -> usize {
    7 * b
}

/// One decoder layer.
#[derive(Debug)]
struct MapLayer {
    gnn: MultiheadAttention,
    norm0: LayerNorm,
    dfa: Dfa,
    ffn: AsymmetricFfn,
    norm1: LayerNorm,
    refine: PolylineRefine,
}

/// The map head's per-frame state (the official `map_features` dict).
#[derive(Debug)]
pub(crate) struct MapState {
    /// `instance_feature [Nm, C]`.
    pub f: Vec<f32>,
    /// `anchor [Nm, 2P]` (= `prediction[-1]` after layer 0: the map bank never updates).
    pub a: Vec<f32>,
    /// `anchor_embed [Nm, C]`.
    pub e: Vec<f32>,
    /// `classification[-1] [Nm, classes]`.
    pub cls: Vec<f32>,
    cat: Vec<f32>,
}

impl MapState {
    pub(crate) fn new(d: &Dims) -> Self {
        let (c, nm) = (d.c, d.nm);
        Self {
            f: vec![0.0; nm * c],
            a: vec![0.0; nm * 2 * d.map_points],
            e: vec![0.0; nm * c],
            cls: vec![0.0; nm * d.map_classes],
            cat: vec![0.0; nm * 2 * c],
        }
    }
}

/// `head.map_head`.
#[derive(Debug)]
pub(crate) struct MapHead {
    layers: Vec<MapLayer>,
    encoder: PolylineEncoder,
    bank: InstanceBank,
    nm: usize,
    c: usize,
}

impl MapHead {
    /// Loads `head.map_head.*` from the checkpoint root.
    pub(crate) fn load(root: &Vb, d: &Dims) -> Self {
        let vb = root.pp("head").pp("map_head");
        let (c, h, p) = (d.c, d.heads, d.map_points);
        let ops = vb.pp("layers");
        let layers = (0..d.layers)
            .map(|b| {
                let k = gnn_index(b);
                let dvb = ops.pp(k + 2);
                let kps = KeyPoints::load_polyline(&dvb.pp("kps_generator"), c, p);
                MapLayer {
                    gnn: MultiheadAttention::load(&ops.pp(k).pp("attn"), c, h),
                    norm0: LayerNorm::load(&ops.pp(k + 1), c),
                    dfa: Dfa::load(&dvb, kps, c, d.groups, Residual::Cat),
                    ffn: AsymmetricFfn::load(&ops.pp(k + 3), 2 * c, d.ffn, c)
                        .with_precision(d.precision),
                    norm1: LayerNorm::load(&ops.pp(k + 4), c),
                    refine: PolylineRefine::load(&ops.pp(k + 5), c, 2 * p, d.map_classes),
                }
            })
            .collect();
        let bank = InstanceBank::load(
            &vb.pp("instance_bank"),
            BankSpec {
                kind: BankKind::Polyline,
                n: d.nm,
                n_temp: 0,
                dim: 2 * p,
                c,
                decay: d.decay,
                max_dt: d.max_dt,
                default_dt: d.default_dt,
                learned_feature: true,
            },
            anchors::default_map_anchors(d.nm, p),
        );
        Self {
            layers,
            encoder: PolylineEncoder::load(&vb.pp("anchor_encoder"), c, 2 * p),
            bank,
            nm: d.nm,
            c,
        }
    }

    /// `get_feature`: the learned queries and their anchor embeddings.
    pub(crate) fn begin(&mut self, ts: f64, pose: &Pose, st: &mut MapState, s: &mut Scratch) {
        let _ = self.bank.get(ts, pose, &mut st.f, &mut st.a);
        self.encoder.forward(&st.a, self.nm, &mut st.e, &mut s.enc);
    }

    /// Stage 0 of layer `b`: gnn, norm.
    pub(crate) fn stage0(&self, b: usize, st: &mut MapState, s: &mut Scratch) {
        let layer = &self.layers[b];
        plain(
            &layer.gnn,
            &mut st.f,
            &st.e,
            self.nm,
            None,
            self.c,
            &mut s.attn,
        );
        layer.norm0.forward_inplace(&mut st.f, self.nm);
    }

    /// Stage 1 of layer `b`: deformable, ffn, norm, refine, new anchor embedding.
    pub(crate) fn stage1(
        &self,
        b: usize,
        maps: &FeatureMaps,
        cams: &Cameras<'_>,
        st: &mut MapState,
        s: &mut Scratch,
    ) {
        let nm = self.nm;
        let layer = &self.layers[b];
        debug_assert_eq!(st.cat.len(), nm * layer.dfa.out_dim());
        layer
            .dfa
            .forward(&st.f, &st.a, &st.e, nm, maps, cams, &mut st.cat, &mut s.dfa);
        layer.ffn.forward(&st.cat, nm, &mut st.f, &mut s.ffn);
        layer.norm1.forward_inplace(&mut st.f, nm);
        layer
            .refine
            .forward(&st.f, &mut st.a, &st.e, nm, &mut st.cls, &mut s.refine);
        self.encoder.forward(&st.a, nm, &mut st.e, &mut s.enc);
    }
}
