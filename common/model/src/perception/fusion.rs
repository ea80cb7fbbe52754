//! The perception side of the query fusion `head.fusion_model` (official
//! `models/unified_head.py QueryFusion`), layers 1..L−1.
//!
//! Per fused layer b the official op list is `temp_cross_gnn +0, temp_cross_norm +1, cross_gnn
//! +2, cross_norm +3, agent_cross_map +4, agent_cross_map_norm +5` at base 6(b−1). The first four
//! update only the plan queries (drive-path process); this module
//! - writes what they read, per layer, into the `fusion.*` outputs: the top-F_a agents and top-F_m
//!   map queries (by `max σ(classification[-1])`, `instance_bank.py topk`: descending, the
//!   selected rows in top-k order) with their anchor embeddings and distances
//!   (`QueryFusion.cross_gnn`, `get_distance`), and once per frame the top-F_a cached agents of
//!   the det bank (`QueryFusion.temp_cross_gnn`);
//! - runs `agent_cross_map` + its LayerNorm on the agents (`QueryFusion.agent_cross_map`):
//!   `f_a ← LN(f_a + MHA(f_a + e_a, m + e_m, m))` over the same selected map queries.
//!
//! The selections read the det/map features after their stage 0 of layer b, before
//! agent_cross_map, with the classification and `prediction[-1]` of layer b−1.

use aligndrive_nn::{LayerNorm, MultiheadAttention, Vb, sigmoid, topk_indices_into};

use super::attention::plain;
use super::det_head::DetState;
use super::instance_bank::InstanceBank;
use super::map_head::MapState;
use super::{BOX_DIM, Dims, Scratch};

/// Index of layer b's (b ≥ 1) first fusion op.
fn fusion_base(b: usize) -> usize {
    6 * (b - 1)
}

/// Views of one fused layer's outputs.
pub(crate) struct FusionLayerOut<'a> {
    /// `[F_a, C]`.
    pub agent_feat: &'a mut [f32],
    /// `[F_a, C]`.
    pub agent_embed: &'a mut [f32],
    /// `[F_a]`.
    pub agent_dist: &'a mut [f32],
    /// `[F_m, C]`.
    pub map_feat: &'a mut [f32],
    /// `[F_m, C]`.
    pub map_embed: &'a mut [f32],
    /// `[F_m]`.
    pub map_dist: &'a mut [f32],
}

/// Views of the previous frame's agents.
pub(crate) struct FusionTempOut<'a> {
    /// `[F_a, C]`.
    pub feat: &'a mut [f32],
    /// `[F_a, C]`.
    pub embed: &'a mut [f32],
    /// `[F_a]`.
    pub dist: &'a mut [f32],
    /// `[1]`.
    pub valid: &'a mut [f32],
}

/// `agent_cross_map` and `agent_cross_map_norm` of every fused layer, plus selection buffers.
#[derive(Debug)]
pub(crate) struct Fusion {
    /// Index b − 1.
    layers: Vec<(MultiheadAttention, LayerNorm)>,
    fa: usize,
    fm: usize,
    c: usize,
    map_points: usize,
    conf: Vec<f32>,
    /// The last agent selection (cross_gnn's, or temp_cross_gnn's after [`Self::temporal`]).
    idx: Vec<usize>,
    /// The last map selection.
    map_idx: Vec<usize>,
}

/// Copies the rows `idx` of `src [.., w]` into `dst [idx.len(), w]`.
fn gather(src: &[f32], w: usize, idx: &[usize], dst: &mut [f32]) {
    for (j, &i) in idx.iter().enumerate() {
        dst[j * w..(j + 1) * w].copy_from_slice(&src[i * w..(i + 1) * w]);
    }
}

/// `conf[i] = σ(max_k logits[i, k])` for `n` rows.
fn max_sigmoid(logits: &[f32], n: usize, classes: usize, conf: &mut [f32]) {
    for (o, row) in conf[..n].iter_mut().zip(logits.chunks_exact(classes)) {
        *o = sigmoid(row.iter().copied().fold(f32::NEG_INFINITY, f32::max));
    }
}

impl Fusion {
    /// Loads `head.fusion_model.layers.{6(b−1)+4, 6(b−1)+5}` for b = 1..L−1.
    pub(crate) fn load(root: &Vb, d: &Dims) -> Self {
        let ops = root.pp("head").pp("fusion_model").pp("layers");
        let layers = (1..d.layers)
            .map(|b| {
                let k = fusion_base(b);
                (
                    MultiheadAttention::load(&ops.pp(k + 4).pp("attn"), d.c, d.heads),
                    LayerNorm::load(&ops.pp(k + 5), d.c),
                )
            })
            .collect();
        let n = d.na.max(d.nm);
        Self {
            layers,
            fa: d.fa,
            fm: d.fm,
            c: d.c,
            map_points: d.map_points,
            conf: vec![0.0; n],
            idx: Vec::with_capacity(n),
            map_idx: Vec::with_capacity(n),
        }
    }

    /// Rows of the last agent selection (top-k order).
    pub(crate) fn agent_idx(&self) -> &[usize] {
        &self.idx
    }

    /// Rows of the last map selection (top-k order).
    pub(crate) fn map_idx(&self) -> &[usize] {
        &self.map_idx
    }

    /// Fused layer `b` (1..L): writes the selections into `out`, then agent_cross_map + norm.
    pub(crate) fn layer(
        &mut self,
        b: usize,
        det: &mut DetState,
        map: &MapState,
        out: FusionLayerOut<'_>,
        s: &mut Scratch,
    ) {
        let (c, fa, fm) = (self.c, self.fa, self.fm);
        let na = det.f.len() / c;
        let nm = map.f.len() / c;
        // cross_gnn's agents: top-F_a by max σ of classification[-1].
        max_sigmoid(&det.cls, na, det.cls.len() / na, &mut self.conf);
        topk_indices_into(&self.conf[..na], fa, &mut self.idx);
        gather(&det.f, c, &self.idx, out.agent_feat);
        gather(&det.e, c, &self.idx, out.agent_embed);
        for (o, &i) in out.agent_dist.iter_mut().zip(&self.idx) {
            let p = &det.pred[i * BOX_DIM..i * BOX_DIM + 2];
            *o = (p[0] * p[0] + p[1] * p[1]).sqrt();
        }
        // Map: top-F_m (shared by cross_gnn and agent_cross_map).
        max_sigmoid(&map.cls, nm, map.cls.len() / nm, &mut self.conf);
        topk_indices_into(&self.conf[..nm], fm, &mut self.map_idx);
        gather(&map.f, c, &self.map_idx, out.map_feat);
        gather(&map.e, c, &self.map_idx, out.map_embed);
        let w = 2 * self.map_points;
        for (o, &i) in out.map_dist.iter_mut().zip(&self.map_idx) {
            let pts = &map.a[i * w..(i + 1) * w];
            let (mut x, mut y) = (0.0f32, 0.0f32);
            for p in pts.chunks_exact(2) {
                x += p[0];
                y += p[1];
            }
            let n = self.map_points as f32;
            let (x, y) = (x / n, y / n);
            *o = (x * x + y * y).sqrt();
        }
        let (mha, norm) = &self.layers[b - 1];
        plain(
            mha,
            &mut det.f,
            &det.e,
            na,
            Some((&out.map_feat[..], &out.map_embed[..], fm)),
            c,
            &mut s.attn,
        );
        norm.forward_inplace(&mut det.f, na);
    }

    /// temp_cross_gnn's keys: the top-F_a cached agents by their stored confidence, the anchor
    /// embedding of their projected anchors, and `‖xy‖` of those anchors. Zeros and
    /// `valid = 0` when the bank had no memory (the plan then self-attends).
    pub(crate) fn temporal(&mut self, bank: &InstanceBank, det: &DetState, out: FusionTempOut<'_>) {
        if !det.has_temp {
            out.feat.fill(0.0);
            out.embed.fill(0.0);
            out.dist.fill(0.0);
            out.valid[0] = 0.0;
            return;
        }
        let c = self.c;
        topk_indices_into(&bank.cached_confidence, self.fa, &mut self.idx);
        gather(&bank.cached_feature, c, &self.idx, out.feat);
        gather(&det.temp_e, c, &self.idx, out.embed);
        for (o, &i) in out.dist.iter_mut().zip(&self.idx) {
            let p = &bank.cached_anchor[i * BOX_DIM..i * BOX_DIM + 2];
            *o = (p[0] * p[0] + p[1] * p[1]).sqrt();
        }
        out.valid[0] = 1.0;
    }
}
