//! The block loop of HiP-AD's unified decoder, perception half (`head.onedecoder_head.*`).
//!
//! Op list `layers.i` (appendix B): block 0 = concat(0), gnn(1), inter_gnn(2), norm(3),
//! split(4), deformable(5), concat(6), ffn(7), norm(8), split(9), refine(10); block b ≥ 1 at
//! base 11 + 12(b−1) = concat, temp_gnn, gnn, inter_gnn, norm, split, deformable, concat, ffn,
//! norm, split, refine. concat/split/deformable/refine own no tensors; norm and ffn are shared
//! by det and map (per token); the plan's sub-attentions (`temp_gnn.attns.2`,
//! `inter_gnn.attns.0`) live in the planning process.

use aligndrive_nn::{
    AsymmetricFfn, FeatureMaps, FfnScratch, LayerNorm, Linear, MultiheadAttention, Vb, sigmoid,
};

use super::anchor_encoder::{BoxEncoder, EncScratch, PolylineEncoder};
use super::attention::{AttnBufs, DecoupledKv, Decoupler, plain};
use super::deformable::{Cameras, Dfa, DfaScratch, Residual};
use super::instance_bank::{BankKind, BankSpec, InstanceBank, Pose};
use super::keypoints::KeyPoints;
use super::refine::{BoxRefine, Motion, MotionOut, MotionScratch, PolylineRefine, RefineScratch};
use super::{BOX_DIM, DECODED_BOX_DIM, Dims, PerceptionInput, PerceptionOutputs, anchors};

/// Index of block `b`'s first op (its `concat`).
fn block_base(b: usize) -> usize {
    if b == 0 { 0 } else { 11 + 12 * (b - 1) }
}

/// The parameters of one decoder block.
#[derive(Debug)]
struct Block {
    /// temp_gnn `attns.0` (det, 2C) and `attns.1` (map, C); absent in block 0.
    temp: Option<(MultiheadAttention, MultiheadAttention)>,
    gnn_det: MultiheadAttention,
    gnn_map: MultiheadAttention,
    inter: MultiheadAttention,
    norm1: LayerNorm,
    ffn: AsymmetricFfn,
    norm2: LayerNorm,
    det_dfa: Dfa,
    map_dfa: Dfa,
    det_refine: BoxRefine,
    map_refine: PolylineRefine,
}

impl Block {
    fn load(head: &Vb, d: &Dims, b: usize) -> Self {
        let (c, h) = (d.c, d.heads);
        let layers = head.pp("layers");
        let base = block_base(b);
        // Offsets of gnn/inter/norm/ffn/norm inside the block.
        let o = if b == 0 {
            [1, 2, 3, 7, 8]
        } else {
            [2, 3, 4, 8, 9]
        };
        let attn = |i: usize, j: usize, e: usize| {
            MultiheadAttention::load(&layers.pp(i).pp("attns").pp(j).pp("attn"), e, h)
        };
        let temp = (b > 0).then(|| (attn(base + 1, 0, 2 * c), attn(base + 1, 1, c)));
        Self {
            temp,
            gnn_det: attn(base + o[0], 0, 2 * c),
            gnn_map: attn(base + o[0], 1, c),
            inter: attn(base + o[1], 1, c),
            norm1: LayerNorm::load(&layers.pp(base + o[2]), c),
            ffn: AsymmetricFfn::load(&layers.pp(base + o[3]), 2 * c, 4 * c, c),
            norm2: LayerNorm::load(&layers.pp(base + o[4]), c),
            det_dfa: Dfa::load(
                &head.pp("det_deformable").pp(b),
                KeyPoints::load_box(
                    &head.pp("det_deformable").pp(b).pp("kps_generator"),
                    c,
                    d.det_learnable,
                ),
                c,
                d.groups,
                Residual::Cat,
            ),
            map_dfa: Dfa::load(
                &head.pp("map_deformable").pp(b),
                KeyPoints::load_polyline(
                    &head.pp("map_deformable").pp(b).pp("kps_generator"),
                    c,
                    d.map_points,
                ),
                c,
                d.groups,
                Residual::Cat,
            ),
            det_refine: BoxRefine::load(&head.pp("det_refine").pp(b), c, d.det_classes),
            map_refine: PolylineRefine::load(
                &head.pp("map_refine").pp(b),
                c,
                2 * d.map_points,
                d.map_classes,
            ),
        }
    }
}

/// Every buffer of the decoder, allocated at load.
#[derive(Debug)]
struct Workspace {
    det_f: Vec<f32>,
    det_a: Vec<f32>,
    det_e: Vec<f32>,
    tdet_e: Vec<f32>,
    det_cat: Vec<f32>,
    det_cls: Vec<f32>,
    det_q: Vec<f32>,
    map_f: Vec<f32>,
    map_a: Vec<f32>,
    map_e: Vec<f32>,
    tmap_e: Vec<f32>,
    map_cat: Vec<f32>,
    map_cls: Vec<f32>,
    attn: AttnBufs,
    dfa: DfaScratch,
    enc: EncScratch,
    refine: RefineScratch,
    ffn: FfnScratch,
    motion: MotionScratch,
}

impl Workspace {
    fn new(d: &Dims) -> Self {
        let (c, na, nm) = (d.c, d.na, d.nm);
        Self {
            det_f: vec![0.0; na * c],
            det_a: vec![0.0; na * BOX_DIM],
            det_e: vec![0.0; na * c],
            tdet_e: vec![0.0; d.det_temporal * c],
            det_cat: vec![0.0; na * 2 * c],
            det_cls: vec![0.0; na * d.det_classes],
            det_q: vec![0.0; na * 2],
            map_f: vec![0.0; nm * c],
            map_a: vec![0.0; nm * 2 * d.map_points],
            map_e: vec![0.0; nm * c],
            tmap_e: vec![0.0; d.map_temporal * c],
            map_cat: vec![0.0; nm * 2 * c],
            map_cls: vec![0.0; nm * d.map_classes],
            attn: AttnBufs::default(),
            dfa: DfaScratch::default(),
            enc: EncScratch::default(),
            refine: RefineScratch::default(),
            ffn: FfnScratch::default(),
            motion: MotionScratch::default(),
        }
    }
}

/// Det + map decoder with instance banks and the motion head.
#[derive(Debug)]
pub(crate) struct Decoder {
    d: Dims,
    blocks: Vec<Block>,
    decoupler: Decoupler,
    det_enc: BoxEncoder,
    map_enc: PolylineEncoder,
    det_bank: InstanceBank,
    map_bank: InstanceBank,
    motion: Motion,
    ws: Workspace,
}

impl Decoder {
    /// `head` = `head.onedecoder_head`.
    pub(crate) fn load(head: &Vb, d: &Dims) -> Self {
        let c = d.c;
        let det_bank = InstanceBank::load(
            &head.pp("det_instance_bank"),
            BankSpec {
                kind: BankKind::Box,
                n: d.na,
                n_temp: d.det_temporal,
                dim: BOX_DIM,
                c,
                static_classes: d.det_static.clone(),
                decay: d.decay,
                max_dt: d.max_dt,
                default_dt: d.default_dt,
                learned_feature: false,
            },
            anchors::default_det_anchors(d.na),
        );
        let map_bank = InstanceBank::load(
            &head.pp("map_instance_bank"),
            BankSpec {
                kind: BankKind::Polyline,
                n: d.nm,
                n_temp: d.map_temporal,
                dim: 2 * d.map_points,
                c,
                static_classes: Vec::new(),
                decay: d.decay,
                max_dt: d.max_dt,
                default_dt: d.default_dt,
                learned_feature: true,
            },
            anchors::default_map_anchors(d.nm, d.map_points),
        );
        Self {
            blocks: (0..d.layers).map(|b| Block::load(head, d, b)).collect(),
            decoupler: Decoupler {
                fc_before: Linear::load(&head.pp("fc_before"), c, 2 * c, false),
                fc_after: Linear::load(&head.pp("fc_after"), 2 * c, c, false),
                c,
            },
            det_enc: BoxEncoder::load(&head.pp("det_anchor_encoder"), c),
            map_enc: PolylineEncoder::load(&head.pp("map_anchor_encoder"), c, 2 * d.map_points),
            det_bank,
            map_bank,
            motion: Motion::load(head, d),
            ws: Workspace::new(d),
            d: d.clone(),
        }
    }

    pub(crate) fn reset(&mut self) {
        self.det_bank.reset();
        self.map_bank.reset();
    }

    /// Runs every block; writes the decoder outputs of `out` and updates the banks.
    pub(crate) fn forward(
        &mut self,
        maps: &FeatureMaps,
        input: &PerceptionInput<'_>,
        pose: &Pose,
        out: &mut PerceptionOutputs<'_>,
    ) {
        let d = &self.d;
        let (c, na, nm) = (d.c, d.na, d.nm);
        let (tn, tm) = (d.det_temporal, d.map_temporal);
        let ws = &mut self.ws;
        let det_fr = self
            .det_bank
            .get(input.timestamp, pose, &mut ws.det_f, &mut ws.det_a);
        let map_fr = self
            .map_bank
            .get(input.timestamp, pose, &mut ws.map_f, &mut ws.map_a);
        // HiP-AD quirk: the map bank's interval overwrites the det bank's (identical while both
        // banks keep memory).
        let dt = map_fr.dt;
        self.det_enc
            .forward(&ws.det_a, na, &mut ws.det_e, &mut ws.enc);
        self.map_enc
            .forward(&ws.map_a, nm, &mut ws.map_e, &mut ws.enc);
        if det_fr.has_temp {
            self.det_enc.forward(
                &self.det_bank.cached_anchor,
                tn,
                &mut ws.tdet_e,
                &mut ws.enc,
            );
        }
        if map_fr.has_temp {
            self.map_enc.forward(
                &self.map_bank.cached_anchor,
                tm,
                &mut ws.tmap_e,
                &mut ws.enc,
            );
        }
        let cams = Cameras {
            projection: input.projection,
            ncam: d.ncam,
            image_wh: (d.img_w as f32, d.img_h as f32),
        };
        for (b, blk) in self.blocks.iter().enumerate() {
            let _span = tracing::info_span!("decoder_layer", block = b).entered();
            if let Some((tdet, tmap)) = &blk.temp {
                let kv = if det_fr.has_temp {
                    DecoupledKv::Memory {
                        f: &self.det_bank.cached_feature,
                        emb: &ws.tdet_e,
                        n: tn,
                    }
                } else {
                    DecoupledKv::SelfNoValue
                };
                self.decoupler
                    .forward(tdet, &mut ws.det_f, &ws.det_e, na, kv, &mut ws.attn);
                let key = map_fr.has_temp.then_some((
                    &self.map_bank.cached_feature[..],
                    &ws.tmap_e[..],
                    tm,
                ));
                plain(tmap, &mut ws.map_f, &ws.map_e, nm, key, c, &mut ws.attn);
            }
            self.decoupler.forward(
                &blk.gnn_det,
                &mut ws.det_f,
                &ws.det_e,
                na,
                DecoupledKv::SelfAttn,
                &mut ws.attn,
            );
            plain(
                &blk.gnn_map,
                &mut ws.map_f,
                &ws.map_e,
                nm,
                None,
                c,
                &mut ws.attn,
            );
            // Snapshot for the plan's inter_gnn.
            out.det_layer_feat[b * na * c..(b + 1) * na * c].copy_from_slice(&ws.det_f);
            out.det_layer_embed[b * na * c..(b + 1) * na * c].copy_from_slice(&ws.det_e);
            out.map_layer_feat[b * nm * c..(b + 1) * nm * c].copy_from_slice(&ws.map_f);
            out.map_layer_embed[b * nm * c..(b + 1) * nm * c].copy_from_slice(&ws.map_e);
            plain(
                &blk.inter,
                &mut ws.det_f,
                &ws.det_e,
                na,
                Some((&ws.map_f, &ws.map_e, nm)),
                c,
                &mut ws.attn,
            );
            blk.norm1.forward_inplace(&mut ws.det_f, na);
            blk.norm1.forward_inplace(&mut ws.map_f, nm);
            blk.det_dfa.forward(
                &ws.det_f,
                &ws.det_a,
                &ws.det_e,
                na,
                maps,
                &cams,
                &mut ws.det_cat,
                &mut ws.dfa,
            );
            blk.map_dfa.forward(
                &ws.map_f,
                &ws.map_a,
                &ws.map_e,
                nm,
                maps,
                &cams,
                &mut ws.map_cat,
                &mut ws.dfa,
            );
            blk.ffn.forward(&ws.det_cat, na, &mut ws.det_f, &mut ws.ffn);
            blk.ffn.forward(&ws.map_cat, nm, &mut ws.map_f, &mut ws.ffn);
            blk.norm2.forward_inplace(&mut ws.det_f, na);
            blk.norm2.forward_inplace(&mut ws.map_f, nm);
            // refine: det (bank update after block 0), map, then motion at the last block.
            blk.det_refine.forward(
                &ws.det_f,
                &mut ws.det_a,
                &ws.det_e,
                na,
                dt,
                &mut ws.det_cls,
                &mut ws.det_q,
                &mut ws.refine,
            );
            if b == 0 {
                self.det_bank
                    .update(&mut ws.det_f, &mut ws.det_a, &ws.det_cls, d.det_classes);
            }
            self.det_enc
                .forward(&ws.det_a, na, &mut ws.det_e, &mut ws.enc);
            if b > 0 && det_fr.has_temp {
                ws.tdet_e.copy_from_slice(&ws.det_e[..tn * c]);
            }
            blk.map_refine.forward(
                &ws.map_f,
                &mut ws.map_a,
                &ws.map_e,
                nm,
                &mut ws.map_cls,
                &mut ws.refine,
            );
            if b == 0 {
                self.map_bank
                    .update(&mut ws.map_f, &mut ws.map_a, &ws.map_cls, d.map_classes);
            }
            self.map_enc
                .forward(&ws.map_a, nm, &mut ws.map_e, &mut ws.enc);
            if b > 0 && map_fr.has_temp {
                ws.tmap_e.copy_from_slice(&ws.map_e[..tm * c]);
            }
        }
        {
            let _span = tracing::info_span!("motion").entered();
            let mo = MotionOut {
                traj: out.motion_traj,
                cls: out.motion_cls,
                traj_5hz: out.motion_traj_5hz,
            };
            self.motion.forward(
                &ws.det_f,
                &ws.det_a,
                &ws.det_e,
                &ws.det_cls,
                mo,
                &mut ws.motion,
            );
        }
        // Outputs.
        out.det_anchor.copy_from_slice(&ws.det_a);
        out.det_cls.copy_from_slice(&ws.det_cls);
        out.det_quality.copy_from_slice(&ws.det_q);
        out.det_final_feat.copy_from_slice(&ws.det_f);
        out.det_final_embed.copy_from_slice(&ws.det_e);
        for i in 0..na {
            let row = &ws.det_cls[i * d.det_classes..(i + 1) * d.det_classes];
            let best = row
                .iter()
                .map(|&v| sigmoid(v))
                .fold(f32::NEG_INFINITY, f32::max);
            out.det_score[i] = best * sigmoid(ws.det_q[i * 2]);
            let a = &ws.det_a[i * BOX_DIM..(i + 1) * BOX_DIM];
            let o = &mut out.det_boxes[i * DECODED_BOX_DIM..(i + 1) * DECODED_BOX_DIM];
            o[..3].copy_from_slice(&a[..3]);
            for k in 0..3 {
                o[3 + k] = a[3 + k].exp();
            }
            o[6] = a[6].atan2(a[7]);
            o[7..].copy_from_slice(&a[8..]);
        }
        out.map_polylines.copy_from_slice(&ws.map_a);
        out.map_cls.copy_from_slice(&ws.map_cls);
        out.map_final_feat.copy_from_slice(&ws.map_f);
        out.map_final_embed.copy_from_slice(&ws.map_e);
        for i in 0..nm {
            let row = &ws.map_cls[i * d.map_classes..(i + 1) * d.map_classes];
            out.map_score[i] = row
                .iter()
                .map(|&v| sigmoid(v))
                .fold(f32::NEG_INFINITY, f32::max);
        }
        self.det_bank.cache(
            &ws.det_f,
            &ws.det_a,
            &ws.det_cls,
            d.det_classes,
            input.timestamp,
            pose,
        );
        self.map_bank.cache(
            &ws.map_f,
            &ws.map_a,
            &ws.map_cls,
            d.map_classes,
            input.timestamp,
            pose,
        );
    }
}
