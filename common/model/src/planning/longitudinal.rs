//! The longitudinal planning module (paper §3.4, spec §12): `N_d × M × (T+1)` queries predict
//! displacements along each drive path by offset regression on the displacement anchors.
//!
//! Init: `q[n,m,t] = long_instance_bank.instance_feature[m,t] + path_feat[n] +
//! long_anchor_encoder(pos2posemb1d(a[m,t]))`, `a[n,m,t] = long_instance_bank.anchor[m,t]`.
//!
//! Block k (`long_blocks.k.layers.j`, post-norm):
//! 1. `P = interp(path_n, a[n,m,t])` (arc length along `[(0,0), w_1..w_W]`, extrapolated past
//!    either end) and `F_l[n,m] = path_encoder(P[n,m,:] flat)` broadcast over t;
//! 2. op 0: cross-attention to the N_d path queries with query_pos `F_l` (key = path feature,
//!    key_pos = path embedding); op 1 LN;
//! 3. op 2: per-timestep cross-attention of the queries at t to `E_a[t]` (K agents); op 3 LN;
//! 4. op 4: cross-attention to the top-`map_top_k` map queries (key_pos = map embedding); op 5 LN;
//! 5. op 6: causal self-attention over t within each (n,m), positional encoding
//!    `long_temporal_embed[t]` on query and key; op 7 LN;
//! 6. op 8: AsymmetricFFN C→2C→C (identity path); op 9 LN;
//! 7. `long_refine.k`: `a += reg_branch(q + ref_encoder(sine(P)))` (one value per t);
//!    score = `cls_branch(mean_t q)` → `[N_d, M]`.

use aligndrive_config::{ModelConfig, PlanningConfig};
use aligndrive_nn::{
    AsymmetricFfn, AttnMask, FfnScratch, Init, LayerNorm, Seq, SeqScratch, Vb,
    gen_sineembed_for_position, pos2posemb1d, topk_indices_into,
};

use super::anchors::displacement_anchors;
use super::attn::{FlashAttn, Keys};
use super::geometry::interp_along;
use super::{PlanningError, check_len};

/// Inputs of one longitudinal forward.
#[derive(Clone, Copy, Debug)]
pub struct LongitudinalInputs<'a> {
    /// Final drive paths `[N_d, 2·W]`.
    pub paths: &'a [f32],
    /// Final path features `[N_d, C]`.
    pub path_feat: &'a [f32],
    /// Final path embeddings `[N_d, C]`.
    pub path_embed: &'a [f32],
    /// Agent embeddings `E_a [T+1, K, C]`.
    pub agents: &'a [f32],
    /// `map.final_feat [N_m, C]`.
    pub map_feat: &'a [f32],
    /// `map.final_embed [N_m, C]`.
    pub map_embed: &'a [f32],
    /// `map.score [N_m]`.
    pub map_score: &'a [f32],
}

/// Where a longitudinal forward writes.
#[derive(Debug)]
pub struct LongitudinalOutputs<'a> {
    /// Displacements after every block `[K, N_d, M, T+1]` (m along the path).
    pub displacements: &'a mut [f32],
    /// Confidence logits after every block `[K, N_d, M]`.
    pub scores: &'a mut [f32],
}

#[derive(Clone, Debug)]
struct Block {
    path_encoder: Seq,
    attn: [FlashAttn; 4],
    norms: [LayerNorm; 5],
    ffn: AsymmetricFfn,
    ref_encoder: Seq,
    reg: Seq,
    cls: Seq,
}

/// The longitudinal module.
#[derive(Clone, Debug)]
pub struct Longitudinal {
    c: usize,
    n: usize,
    m: usize,
    s: usize,
    w: usize,
    k_agents: usize,
    map_n: usize,
    map_k: usize,
    anchor0: Vec<f32>,
    inst_feat: Vec<f32>,
    anchor_encoder: Seq,
    pe: Vec<f32>,
    blocks: Vec<Block>,
    block_times: Vec<std::time::Duration>,
    // buffers
    a: Vec<f32>,
    q: Vec<f32>,
    qt: Vec<f32>,
    tmp: Vec<f32>,
    emb: Vec<f32>,
    points: Vec<f32>,
    fl_in: Vec<f32>,
    fl: Vec<f32>,
    fl_full: Vec<f32>,
    map_feat: Vec<f32>,
    map_emb: Vec<f32>,
    map_order: Vec<usize>,
    mean: Vec<f32>,
    delta: Vec<f32>,
    seq: SeqScratch,
    ffn_scratch: FfnScratch,
}

impl Longitudinal {
    /// Loads every longitudinal tensor under the head's `vb`.
    pub fn load(model: &ModelConfig, plan: &PlanningConfig, vb: &Vb) -> Self {
        let (c, heads) = (model.embed_dims, model.num_heads);
        let (n, m, s, w) = (
            plan.path_queries,
            plan.long_anchors,
            plan.steps(),
            plan.path_waypoints,
        );
        let (ka, mk) = (plan.agents_top_k, plan.map_top_k);
        let bank = vb.pp("long_instance_bank");
        let anchor0 = bank
            .get(
                &[m, s],
                "anchor",
                Init::Values(displacement_anchors(m, s, plan.step_dt)),
            )
            .data
            .to_vec();
        let inst_feat = bank
            .get(
                &[m, s, c],
                "instance_feature",
                Init::Normal {
                    mean: 0.0,
                    std: 1.0,
                },
            )
            .data
            .to_vec();
        let anchor_encoder = Seq::lrl(&vb.pp("long_anchor_encoder"), c, 1, 2, c);
        let pe_one = vb.pp("long_temporal_embed").get(
            &[s, c],
            "weight",
            Init::Normal {
                mean: 0.0,
                std: 1.0,
            },
        );
        let pe: Vec<f32> = (0..n * m)
            .flat_map(|_| pe_one.data.iter().copied())
            .collect();
        let nq = n * m * s;
        let blocks = (0..plan.long_blocks)
            .map(|k| {
                let lb = vb.pp("long_blocks").pp(k);
                let lay = |j: usize| lb.pp("layers").pp(j);
                let rf = vb.pp("long_refine").pp(k);
                Block {
                    path_encoder: Seq::lrl(&lb.pp("path_encoder"), c, 1, 2, 2 * s),
                    attn: [
                        FlashAttn::load(&lay(0), c, heads, nq, n),
                        FlashAttn::load(&lay(2), c, heads, nq, s * ka),
                        FlashAttn::load(&lay(4), c, heads, nq, mk),
                        FlashAttn::load(&lay(6), c, heads, nq, nq),
                    ],
                    norms: [1, 3, 5, 7, 9].map(|j| LayerNorm::load(&lay(j), c)),
                    ffn: AsymmetricFfn::load(&lay(8), c, 2 * c, c),
                    ref_encoder: Seq::lrl(&rf.pp("ref_encoder"), c, 1, 2, c),
                    reg: Seq::builder(&rf.pp("reg_branch"), c)
                        .linear_relu_ln(c, 2, 2)
                        .linear(1)
                        .scale()
                        .build(),
                    cls: Seq::builder(&rf.pp("cls_branch"), c)
                        .linear_relu_ln(c, 1, 2)
                        .linear(1)
                        .build(),
                }
            })
            .collect();
        Self {
            c,
            n,
            m,
            s,
            w,
            k_agents: ka,
            map_n: model.map_queries,
            map_k: mk,
            anchor0,
            inst_feat,
            anchor_encoder,
            pe,
            block_times: vec![std::time::Duration::ZERO; plan.long_blocks],
            blocks,
            a: vec![0.0; nq],
            q: vec![0.0; nq * c],
            qt: vec![0.0; nq * c],
            tmp: vec![0.0; nq * c],
            emb: vec![0.0; nq * c],
            points: vec![0.0; nq * 2],
            fl_in: vec![0.0; n * m * 2 * s],
            fl: vec![0.0; n * m * c],
            fl_full: vec![0.0; nq * c],
            map_feat: vec![0.0; mk * c],
            map_emb: vec![0.0; mk * c],
            map_order: Vec::with_capacity(model.map_queries),
            mean: vec![0.0; n * m * c],
            delta: vec![0.0; nq],
            seq: SeqScratch::default(),
            ffn_scratch: FfnScratch::default(),
        }
    }

    /// Blocks K.
    pub fn num_blocks(&self) -> usize {
        self.blocks.len()
    }

    /// Wall time of every block of the last forward (the query init counts in block 0).
    pub fn block_times(&self) -> &[std::time::Duration] {
        &self.block_times
    }

    /// The reference points `[N_d, M, T+1, 2]` used by the last block of the last forward.
    pub fn points(&self) -> &[f32] {
        &self.points
    }

    /// The final displacements `[N_d, M, T+1]` of the last forward.
    pub fn final_displacements(&self) -> &[f32] {
        &self.a
    }

    fn reference_points(&mut self, paths: &[f32]) {
        let (n, m, s, w2) = (self.n, self.m, self.s, 2 * self.w);
        for i in 0..n {
            let path = &paths[i * w2..(i + 1) * w2];
            for r in i * m * s..(i + 1) * m * s {
                let p = interp_along(path, self.a[r]);
                self.points[2 * r] = p[0];
                self.points[2 * r + 1] = p[1];
            }
        }
    }

    /// One frame. Allocates nothing in steady state.
    pub fn forward(
        &mut self,
        x: &LongitudinalInputs<'_>,
        out: &mut LongitudinalOutputs<'_>,
    ) -> Result<(), PlanningError> {
        let (c, n, m, s) = (self.c, self.n, self.m, self.s);
        let (ka, nm) = (self.k_agents, n * m);
        let nq = nm * s;
        let kb = self.blocks.len();
        check_len("paths", x.paths.len(), n * 2 * self.w)?;
        check_len("path_feat", x.path_feat.len(), n * c)?;
        check_len("path_embed", x.path_embed.len(), n * c)?;
        check_len("agents", x.agents.len(), s * ka * c)?;
        check_len("map.final_feat", x.map_feat.len(), self.map_n * c)?;
        check_len("map.final_embed", x.map_embed.len(), self.map_n * c)?;
        check_len("map.score", x.map_score.len(), self.map_n)?;
        check_len("displacements", out.displacements.len(), kb * nq)?;
        check_len("long scores", out.scores.len(), kb * nm)?;
        let _span = tracing::debug_span!("longitudinal").entered();
        let mut clock = std::time::Instant::now();
        // init
        for i in 0..n {
            self.a[i * m * s..(i + 1) * m * s].copy_from_slice(&self.anchor0);
        }
        pos2posemb1d(&self.a, c, &mut self.tmp);
        self.anchor_encoder
            .forward(&self.tmp, nq, &mut self.q, &mut self.seq);
        for i in 0..n {
            let pf = &x.path_feat[i * c..(i + 1) * c];
            for (r, row) in self.q[i * m * s * c..(i + 1) * m * s * c]
                .chunks_exact_mut(c)
                .enumerate()
            {
                let inst = &self.inst_feat[r * c..(r + 1) * c];
                for ((v, a), b) in row.iter_mut().zip(inst).zip(pf) {
                    *v += a + b;
                }
            }
        }
        // the top map queries
        let mk = self.map_k;
        topk_indices_into(x.map_score, mk, &mut self.map_order);
        for (slot, &j) in self.map_order.iter().enumerate() {
            self.map_feat[slot * c..(slot + 1) * c]
                .copy_from_slice(&x.map_feat[j * c..(j + 1) * c]);
            self.map_emb[slot * c..(slot + 1) * c]
                .copy_from_slice(&x.map_embed[j * c..(j + 1) * c]);
        }
        for k in 0..kb {
            let _bspan = tracing::debug_span!("longitudinal.block", k).entered();
            self.reference_points(x.paths);
            let blk = &mut self.blocks[k];
            // F_l: joint encoding of each (n, m) profile's points, broadcast over t
            self.fl_in.copy_from_slice(&self.points);
            blk.path_encoder
                .forward(&self.fl_in, nm, &mut self.fl, &mut self.seq);
            for r in 0..nm {
                for t in 0..s {
                    self.fl_full[(r * s + t) * c..(r * s + t + 1) * c]
                        .copy_from_slice(&self.fl[r * c..(r + 1) * c]);
                }
            }
            let keys = Keys::Cross {
                key: x.path_feat,
                key_pos: Some(x.path_embed),
                value: x.path_feat,
            };
            blk.attn[0].forward(
                1,
                nq,
                n,
                &mut self.q,
                Some(&self.fl_full),
                keys,
                AttnMask::None,
            );
            blk.norms[0].forward_inplace(&mut self.q, nq);
            // per-timestep agent attention: regroup [n·m, t] → [t, n·m]
            for r in 0..nm {
                for t in 0..s {
                    self.qt[(t * nm + r) * c..(t * nm + r + 1) * c]
                        .copy_from_slice(&self.q[(r * s + t) * c..(r * s + t + 1) * c]);
                }
            }
            let keys = Keys::Cross {
                key: x.agents,
                key_pos: None,
                value: x.agents,
            };
            blk.attn[1].forward(s, nm, ka, &mut self.qt, None, keys, AttnMask::None);
            for r in 0..nm {
                for t in 0..s {
                    self.q[(r * s + t) * c..(r * s + t + 1) * c]
                        .copy_from_slice(&self.qt[(t * nm + r) * c..(t * nm + r + 1) * c]);
                }
            }
            blk.norms[1].forward_inplace(&mut self.q, nq);
            let keys = Keys::Cross {
                key: &self.map_feat,
                key_pos: Some(&self.map_emb),
                value: &self.map_feat,
            };
            blk.attn[2].forward(1, nq, mk, &mut self.q, None, keys, AttnMask::None);
            blk.norms[2].forward_inplace(&mut self.q, nq);
            blk.attn[3].forward(
                nm,
                s,
                s,
                &mut self.q,
                Some(&self.pe),
                Keys::SelfAttn,
                AttnMask::Causal,
            );
            blk.norms[3].forward_inplace(&mut self.q, nq);
            blk.ffn
                .forward(&self.q, nq, &mut self.tmp, &mut self.ffn_scratch);
            self.q.copy_from_slice(&self.tmp);
            blk.norms[4].forward_inplace(&mut self.q, nq);
            // refine
            gen_sineembed_for_position(&self.points, nq, 2, c, &mut self.tmp);
            blk.ref_encoder
                .forward(&self.tmp, nq, &mut self.emb, &mut self.seq);
            self.emb.iter_mut().zip(&self.q).for_each(|(e, q)| *e += q);
            blk.reg
                .forward(&self.emb, nq, &mut self.delta, &mut self.seq);
            self.a
                .iter_mut()
                .zip(&self.delta)
                .for_each(|(a, d)| *a += d);
            out.displacements[k * nq..(k + 1) * nq].copy_from_slice(&self.a);
            for r in 0..nm {
                let dst = &mut self.mean[r * c..(r + 1) * c];
                dst.fill(0.0);
                for t in 0..s {
                    dst.iter_mut()
                        .zip(&self.q[(r * s + t) * c..(r * s + t + 1) * c])
                        .for_each(|(d, v)| *d += v);
                }
                dst.iter_mut().for_each(|d| *d /= s as f32);
            }
            blk.cls.forward(
                &self.mean,
                nm,
                &mut out.scores[k * nm..(k + 1) * nm],
                &mut self.seq,
            );
            let now = std::time::Instant::now();
            self.block_times[k] = now - clock;
            clock = now;
        }
        Ok(())
    }
}
