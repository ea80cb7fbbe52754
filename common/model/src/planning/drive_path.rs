//! The drive-path predictor: the plan half of HiP-AD's unified decoder (paper §3.2, spec §8).
//!
//! Query construction (once per frame):
//! - feature `f = plan_feature_encoder(FRONT stride-32 FPN map)` (conv3×3–BN–conv3×3 s2–BN–ReLU,
//!   then the top-left `⌊H/2⌋×⌊W/2⌋` average-pool window, as HiP-AD's `AvgPool` sees it), tiled
//!   to every path query;
//! - embedding `emb = plan_anchor_encoder(A_d) + command_embed_encoder(cmd one-hot) +
//!   target_point_encoder(sine(tp))`, recomputed from the refined anchor after every block.
//!
//! Block b (op indices `layers.i` of HiP-AD's 71-op order; norm and FFN shared with perception):
//! `temp_gnn.attns.2` (b ≥ 1; to the previous frame's top-`path_temporal` path queries, or
//! self-attention without memory), `inter_gnn.attns.0` (to `[agents ‖ map]` of the same layer),
//! norm, `plan_deformable.b`, FFN (2C→4C→C), norm, `plan_refine.b` (anchor += reg(f + emb);
//! score = cls(f + emb)).

use aligndrive_config::model::FPN_LEVELS;
use aligndrive_config::{ModelConfig, PlanningConfig};
use aligndrive_nn::{
    AsymmetricFfn, AttnMask, Conv2d, ConvScratch, FeatureMaps, FfnScratch, Init, LayerNorm, Seq,
    SeqScratch, Vb, gen_sineembed_for_position, relu_inplace, topk_indices_into,
};

use super::anchors::path_anchors;
use super::attn::{FlashAttn, Keys};
use super::{PlanningError, check_len};
use crate::perception::deformable::{Cameras, Dfa, DfaScratch};
use crate::perception::keypoints::KeyPoints;

/// Length of the command one-hot (HiP-AD: `RoadOption` − 1, LANEFOLLOW → 3, VOID → 3).
pub const NUM_COMMANDS: usize = 6;

/// `layers.i` indices used by the plan queries in block `b`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlanOps {
    /// `temp_gnn` (absent in block 0).
    pub temp_gnn: Option<usize>,
    /// `inter_gnn`.
    pub inter_gnn: usize,
    /// The norm after the attentions.
    pub norm1: usize,
    /// The shared AsymmetricFFN.
    pub ffn: usize,
    /// The norm after the FFN.
    pub norm2: usize,
}

impl PlanOps {
    /// The op indices of block `b` (block 0: ops 0..10; block b ≥ 1: base 11 + 12(b−1)).
    pub fn of_block(b: usize) -> Self {
        if b == 0 {
            Self {
                temp_gnn: None,
                inter_gnn: 2,
                norm1: 3,
                ffn: 7,
                norm2: 8,
            }
        } else {
            let base = 11 + 12 * (b - 1);
            Self {
                temp_gnn: Some(base + 1),
                inter_gnn: base + 3,
                norm1: base + 4,
                ffn: base + 8,
                norm2: base + 9,
            }
        }
    }
}

/// Perception outputs and driving inputs for one drive-path forward (row-major slices).
#[derive(Clone, Copy, Debug)]
pub struct DrivePathInputs<'a> {
    /// The FPN maps of every camera (filled by the caller once per frame).
    pub maps: &'a FeatureMaps,
    /// The FRONT camera's stride-32 map `[C, H/32, W/32]`.
    pub front_s32: &'a [f32],
    /// `[cams, 4, 4]` lidar → image matrices of the network input.
    pub projection: &'a [f32],
    /// `det.layer_feat [L, N_a, C]`: the agent features that are the keys of `inter_gnn` in
    /// each block.
    pub det_layer_feat: &'a [f32],
    /// `det.layer_embed [L, N_a, C]`.
    pub det_layer_embed: &'a [f32],
    /// `map.layer_feat [L, N_m, C]`.
    pub map_layer_feat: &'a [f32],
    /// `map.layer_embed [L, N_m, C]`.
    pub map_layer_embed: &'a [f32],
    /// Command one-hot `[6]`.
    pub command: &'a [f32],
    /// Target point `(x right, y forward)` in the lidar frame (m).
    pub target_point: [f32; 2],
}

/// Where a drive-path forward writes (caller slices, e.g. carved from shared memory).
#[derive(Debug)]
pub struct DrivePathOutputs<'a> {
    /// Refined paths after every block `[L, N_d, 2·W]` (the last block is the prediction).
    pub paths: &'a mut [f32],
    /// Path confidence logits after every block `[L, N_d]`.
    pub scores: &'a mut [f32],
}

#[derive(Clone, Debug)]
struct Block {
    temp: Option<FlashAttn>,
    inter: FlashAttn,
    norm1: LayerNorm,
    dfa: Dfa,
    ffn: AsymmetricFfn,
    norm2: LayerNorm,
    reg: Seq,
    cls: Seq,
}

/// The drive-path predictor with its temporal memory (the previous frame's top path queries).
#[derive(Clone, Debug)]
pub struct DrivePath {
    c: usize,
    n: usize,
    w: usize,
    cams: usize,
    det_n: usize,
    map_n: usize,
    image_wh: [f32; 2],
    s32_hw: (usize, usize),
    pool: (usize, usize),
    conv1: Conv2d,
    conv2: Conv2d,
    anchor0: Vec<f32>,
    anchor_encoder: Seq,
    command_encoder: Seq,
    target_encoder: Seq,
    blocks: Vec<Block>,
    temporal: usize,
    mem_feat: Vec<f32>,
    mem_embed: Vec<f32>,
    has_memory: bool,
    block_times: Vec<std::time::Duration>,
    // buffers
    conv_a: Vec<f32>,
    conv_b: Vec<f32>,
    conv_scratch: ConvScratch,
    cond: Vec<f32>,
    sine: Vec<f32>,
    tmp: Vec<f32>,
    feat: Vec<f32>,
    anchor: Vec<f32>,
    emb: Vec<f32>,
    keys: Vec<f32>,
    keys_pos: Vec<f32>,
    dfa_out: Vec<f32>,
    q: Vec<f32>,
    reg: Vec<f32>,
    order: Vec<usize>,
    seq: SeqScratch,
    ffn_scratch: FfnScratch,
    dfa_scratch: DfaScratch,
}

impl DrivePath {
    /// Loads every drive-path tensor under the head's `vb` (`head.onedecoder_head`); problems
    /// are collected by `vb` (call `vb.finish`). Fails only on inconsistent sizes.
    pub fn load(
        model: &ModelConfig,
        plan: &PlanningConfig,
        vb: &Vb,
    ) -> Result<Self, PlanningError> {
        let (c, n, w, l) = (
            model.embed_dims,
            plan.path_queries,
            plan.path_waypoints,
            model.decoder_layers,
        );
        let heads = model.num_heads;
        let (h32, w32) = model.level_hw(FPN_LEVELS - 1);
        let pool = (h32 / 2, w32 / 2);
        if pool.0 == 0 || pool.1 == 0 {
            return Err(PlanningError::Config(format!(
                "the stride-32 map {h32}x{w32} is too small for plan_feature_encoder's pooling"
            )));
        }
        let pfe = vb.pp("plan_feature_encoder");
        let conv1 = Conv2d::load_with_bn(&pfe.pp(0), &pfe.pp(1), c, c, 3, 1, 1, false);
        let conv2 = Conv2d::load_with_bn(&pfe.pp(2), &pfe.pp(3), c, c, 3, 2, 1, false);
        let anchor0 = vb
            .pp("plan_instance_bank")
            .get(
                &[n, 2 * w],
                "anchor",
                Init::Values(path_anchors(n, w, plan.path_spacing)),
            )
            .data
            .to_vec();
        let anchor_encoder = Seq::lrl(&vb.pp("plan_anchor_encoder").pp("pos_fc"), c, 1, 2, 2 * w);
        let command_encoder = Seq::builder(&vb.pp("command_embed_encoder"), NUM_COMMANDS)
            .linear_relu_ln(c, 2, 1)
            .linear(c)
            .build();
        let target_encoder = Seq::builder(&vb.pp("target_point_encoder"), c)
            .linear_relu_ln(c, 2, 1)
            .linear(c)
            .build();
        let nk = model.det_queries + model.map_queries;
        let temporal = plan.path_temporal;
        let blocks = (0..l)
            .map(|b| {
                let ops = PlanOps::of_block(b);
                let layer = |i: usize| vb.pp("layers").pp(i);
                Block {
                    temp: ops.temp_gnn.map(|i| {
                        FlashAttn::load(&layer(i).pp("attns").pp(2), c, heads, n, n.max(temporal))
                    }),
                    inter: FlashAttn::load(
                        &layer(ops.inter_gnn).pp("attns").pp(0),
                        c,
                        heads,
                        n,
                        nk,
                    ),
                    norm1: LayerNorm::load(&layer(ops.norm1), c),
                    dfa: Dfa::load(
                        &vb.pp("plan_deformable").pp(b),
                        KeyPoints::load_polyline(
                            &vb.pp("plan_deformable").pp(b).pp("kps_generator"),
                            c,
                            w,
                        ),
                        c,
                        model.num_groups,
                    ),
                    ffn: AsymmetricFfn::load(&layer(ops.ffn), 2 * c, 4 * c, c),
                    norm2: LayerNorm::load(&layer(ops.norm2), c),
                    reg: Seq::builder(&vb.pp("plan_refine").pp(b).pp("plan_reg_branch"), c)
                        .linear_relu_ln(c, 2, 2)
                        .linear(2 * w)
                        .scale()
                        .build(),
                    cls: Seq::builder(&vb.pp("plan_refine").pp(b).pp("plan_cls_branch"), c)
                        .linear_relu_ln(c, 1, 2)
                        .linear(1)
                        .build(),
                }
            })
            .collect();
        let (oh, ow) = conv2.out_hw(h32, w32);
        Ok(Self {
            c,
            n,
            w,
            cams: model.cameras,
            det_n: model.det_queries,
            map_n: model.map_queries,
            image_wh: [model.image_width as f32, model.image_height as f32],
            s32_hw: (h32, w32),
            pool: (pool.0.min(oh), pool.1.min(ow)),
            conv1,
            conv2,
            anchor0,
            anchor_encoder,
            command_encoder,
            target_encoder,
            blocks,
            temporal,
            mem_feat: vec![0.0; temporal * c],
            mem_embed: vec![0.0; temporal * c],
            has_memory: false,
            block_times: vec![std::time::Duration::ZERO; l],
            conv_a: vec![0.0; c * h32 * w32],
            conv_b: vec![0.0; c * h32 * w32],
            conv_scratch: ConvScratch::default(),
            cond: vec![0.0; 2 * c],
            sine: vec![0.0; c],
            tmp: vec![0.0; n * c],
            feat: vec![0.0; n * c],
            anchor: vec![0.0; n * 2 * w],
            emb: vec![0.0; n * c],
            keys: vec![0.0; nk * c],
            keys_pos: vec![0.0; nk * c],
            dfa_out: vec![0.0; n * 2 * c],
            q: vec![0.0; n * c],
            reg: vec![0.0; n * 2 * w],
            order: Vec::with_capacity(n),
            seq: SeqScratch::default(),
            ffn_scratch: FfnScratch::default(),
            dfa_scratch: DfaScratch::default(),
        })
    }

    /// Number of path queries N_d.
    pub fn num_paths(&self) -> usize {
        self.n
    }

    /// Floats per path (2·W).
    pub fn path_len(&self) -> usize {
        2 * self.w
    }

    /// Decoder blocks L.
    pub fn num_blocks(&self) -> usize {
        self.blocks.len()
    }

    /// The final path features `[N_d, C]` of the last forward.
    pub fn final_feat(&self) -> &[f32] {
        &self.feat
    }

    /// The final path embeddings `[N_d, C]` (of the refined paths, with the conditioning).
    pub fn final_embed(&self) -> &[f32] {
        &self.emb
    }

    /// The final refined paths `[N_d, 2·W]` of the last forward.
    pub fn final_paths(&self) -> &[f32] {
        &self.anchor
    }

    /// Wall time of every block of the last forward (the query construction counts in block 0).
    pub fn block_times(&self) -> &[std::time::Duration] {
        &self.block_times
    }

    /// Forgets the temporal memory (the next frame's temporal attention is self-attention).
    pub fn reset(&mut self) {
        self.has_memory = false;
    }

    fn check(
        &self,
        x: &DrivePathInputs<'_>,
        out: &DrivePathOutputs<'_>,
    ) -> Result<(), PlanningError> {
        let (c, l) = (self.c, self.blocks.len());
        check_len(
            "front_s32",
            x.front_s32.len(),
            c * self.s32_hw.0 * self.s32_hw.1,
        )?;
        check_len("projection", x.projection.len(), self.cams * 16)?;
        check_len("det.layer_feat", x.det_layer_feat.len(), l * self.det_n * c)?;
        check_len(
            "det.layer_embed",
            x.det_layer_embed.len(),
            l * self.det_n * c,
        )?;
        check_len("map.layer_feat", x.map_layer_feat.len(), l * self.map_n * c)?;
        check_len(
            "map.layer_embed",
            x.map_layer_embed.len(),
            l * self.map_n * c,
        )?;
        check_len("command", x.command.len(), NUM_COMMANDS)?;
        check_len("paths", out.paths.len(), l * self.n * 2 * self.w)?;
        check_len("path scores", out.scores.len(), l * self.n)?;
        if x.maps.num_cams() != self.cams
            || x.maps.channels() != c
            || x.maps.levels().len() != FPN_LEVELS
        {
            return Err(PlanningError::Config(
                "feature maps do not match the model config".into(),
            ));
        }
        Ok(())
    }

    /// `emb = anchor_encoder(anchor) + cond` for every path.
    fn embed(&mut self) {
        let (n, c) = (self.n, self.c);
        self.anchor_encoder
            .forward(&self.anchor, n, &mut self.emb, &mut self.seq);
        for row in self.emb.chunks_exact_mut(c) {
            row.iter_mut()
                .zip(&self.cond[..c])
                .for_each(|(e, v)| *e += v);
        }
    }

    /// One frame. Writes every block's paths and scores, keeps the final features/embeddings
    /// (see [`DrivePath::final_feat`]) and caches the top-`path_temporal` queries for the next
    /// frame. Allocates nothing in steady state.
    pub fn forward(
        &mut self,
        x: &DrivePathInputs<'_>,
        out: &mut DrivePathOutputs<'_>,
    ) -> Result<(), PlanningError> {
        self.check(x, out)?;
        let _span = tracing::debug_span!("drive_path").entered();
        let mut clock = std::time::Instant::now();
        let (c, n, w2) = (self.c, self.n, 2 * self.w);
        // conditioning: command + target point
        self.command_encoder
            .forward(x.command, 1, &mut self.cond[..c], &mut self.seq);
        gen_sineembed_for_position(&x.target_point, 1, 2, c, &mut self.sine);
        self.target_encoder
            .forward(&self.sine, 1, &mut self.cond[c..], &mut self.seq);
        let (cond, tp) = self.cond.split_at_mut(c);
        cond.iter_mut().zip(tp.iter()).for_each(|(a, b)| *a += b);
        // ego feature from the FRONT stride-32 map, tiled
        let (h, wd) = self.s32_hw;
        let (h1, w1) =
            self.conv1
                .forward(x.front_s32, h, wd, &mut self.conv_a, &mut self.conv_scratch);
        let (h2, w2o) = self.conv2.forward(
            &self.conv_a,
            h1,
            w1,
            &mut self.conv_b,
            &mut self.conv_scratch,
        );
        relu_inplace(&mut self.conv_b[..c * h2 * w2o]);
        let (kh, kw) = self.pool;
        for ch in 0..c {
            let map = &self.conv_b[ch * h2 * w2o..(ch + 1) * h2 * w2o];
            let sum: f32 = (0..kh)
                .map(|y| map[y * w2o..y * w2o + kw].iter().sum::<f32>())
                .sum();
            self.tmp[ch] = sum / (kh * kw) as f32;
        }
        for i in 0..n {
            self.feat[i * c..(i + 1) * c].copy_from_slice(&self.tmp[..c]);
        }
        self.anchor.copy_from_slice(&self.anchor0);
        self.embed();
        let (dn, mn) = (self.det_n, self.map_n);
        let nk = dn + mn;
        for (b, blk) in self.blocks.iter_mut().enumerate() {
            let _bspan = tracing::debug_span!("drive_path.block", b).entered();
            if let Some(temp) = blk.temp.as_mut() {
                if self.has_memory && self.temporal > 0 {
                    let t = self.temporal;
                    let keys = Keys::Cross {
                        key: &self.mem_feat[..t * c],
                        key_pos: Some(&self.mem_embed[..t * c]),
                        value: &self.mem_feat[..t * c],
                    };
                    temp.forward(
                        1,
                        n,
                        t,
                        &mut self.feat,
                        Some(&self.emb),
                        keys,
                        AttnMask::None,
                    );
                } else {
                    temp.forward(
                        1,
                        n,
                        n,
                        &mut self.feat,
                        Some(&self.emb),
                        Keys::SelfAttn,
                        AttnMask::None,
                    );
                }
            }
            fn lay(s: &[f32], b: usize, rows: usize, c: usize) -> &[f32] {
                &s[b * rows * c..(b + 1) * rows * c]
            }
            self.keys[..dn * c].copy_from_slice(lay(x.det_layer_feat, b, dn, c));
            self.keys[dn * c..nk * c].copy_from_slice(lay(x.map_layer_feat, b, mn, c));
            self.keys_pos[..dn * c].copy_from_slice(lay(x.det_layer_embed, b, dn, c));
            self.keys_pos[dn * c..nk * c].copy_from_slice(lay(x.map_layer_embed, b, mn, c));
            let keys = Keys::Cross {
                key: &self.keys,
                key_pos: Some(&self.keys_pos),
                value: &self.keys,
            };
            blk.inter.forward(
                1,
                n,
                nk,
                &mut self.feat,
                Some(&self.emb),
                keys,
                AttnMask::None,
            );
            blk.norm1.forward_inplace(&mut self.feat, n);
            let cams = Cameras {
                projection: x.projection,
                ncam: self.cams,
                image_wh: (self.image_wh[0], self.image_wh[1]),
            };
            blk.dfa.forward(
                &self.feat,
                &self.anchor,
                &self.emb,
                n,
                x.maps,
                &cams,
                &mut self.dfa_out,
                &mut self.dfa_scratch,
            );
            blk.ffn
                .forward(&self.dfa_out, n, &mut self.feat, &mut self.ffn_scratch);
            blk.norm2.forward_inplace(&mut self.feat, n);
            for ((q, f), e) in self.q.iter_mut().zip(&self.feat).zip(&self.emb) {
                *q = f + e;
            }
            blk.reg.forward(&self.q, n, &mut self.reg, &mut self.seq);
            self.anchor
                .iter_mut()
                .zip(&self.reg)
                .for_each(|(a, d)| *a += d);
            blk.cls.forward(
                &self.q,
                n,
                &mut out.scores[b * n..(b + 1) * n],
                &mut self.seq,
            );
            out.paths[b * n * w2..(b + 1) * n * w2].copy_from_slice(&self.anchor);
            let now = std::time::Instant::now();
            self.block_times[b] = now - clock;
            clock = now;
            // re-encode the refined anchor (self.embed borrows all of self)
            self.anchor_encoder
                .forward(&self.anchor, n, &mut self.emb, &mut self.seq);
            for row in self.emb.chunks_exact_mut(c) {
                row.iter_mut()
                    .zip(&self.cond[..c])
                    .for_each(|(e, v)| *e += v);
            }
        }
        // temporal memory: top-k final queries by score
        let t = self.temporal;
        if t > 0 {
            let l = self.blocks.len();
            topk_indices_into(&out.scores[(l - 1) * n..l * n], t, &mut self.order);
            for (slot, &i) in self.order.iter().enumerate() {
                self.mem_feat[slot * c..(slot + 1) * c]
                    .copy_from_slice(&self.feat[i * c..(i + 1) * c]);
                self.mem_embed[slot * c..(slot + 1) * c]
                    .copy_from_slice(&self.emb[i * c..(i + 1) * c]);
            }
            self.has_memory = true;
        }
        Ok(())
    }
}
