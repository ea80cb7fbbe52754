//! Agent decode and re-encode (paper §3.3 "Agent Encode"): the top-K agents by `det.score` are
//! turned into their 4 bottom corners at every step t = 0..T (box size from the decoded box,
//! yaw per step by SparseDrive's rule starting from the box yaw, positions from
//! `motion.traj_5hz`), Fourier-encoded after dividing by `corner_norm`, and embedded as
//! `E_a = MLP_corner(Φ(corners)) + MLP_cat(Φ(one-hot(argmax cls)))`, giving `E_a [T+1, K, C]`
//! (time-major, ready for the per-step attention).

use aligndrive_config::{ModelConfig, PlanningConfig};
use aligndrive_nn::{Seq, SeqScratch, Vb, nerf_positional_encoding, topk_indices_into};

use super::geometry::{BevBox, traj_yaw};
use super::{PlanningError, check_len};

/// Fourier frequencies of Φ (HiP-AD `nerf_positional_encoding`, 2^0..2^5).
pub const NERF_FREQS: usize = 6;
/// Floats per decoded box: `x, y, z, w, l, h, yaw, vx, vy, vz`.
pub const BOX_DIMS: usize = 10;

/// Perception outputs the agent encoder reads.
#[derive(Clone, Copy, Debug)]
pub struct AgentInputs<'a> {
    /// `det.boxes [N_a, 10]` decoded boxes.
    pub boxes: &'a [f32],
    /// `det.cls [N_a, classes]` logits.
    pub cls: &'a [f32],
    /// `det.score [N_a]` ranking score.
    pub score: &'a [f32],
    /// `motion.traj_5hz [N_a, T+1, 2]` positions (t = 0 is the box centre).
    pub traj: &'a [f32],
}

/// Top-K agent selection, corners and embedding.
#[derive(Clone, Debug)]
pub struct AgentEncoder {
    c: usize,
    k: usize,
    steps: usize,
    classes: usize,
    det_n: usize,
    corner_norm: f32,
    corner_encoder: Seq,
    cat_encoder: Seq,
    order: Vec<usize>,
    yaw: Vec<f32>,
    corners: Vec<f32>,
    nerf_c: Vec<f32>,
    onehot: Vec<f32>,
    nerf_k: Vec<f32>,
    e_corner: Vec<f32>,
    e_cat: Vec<f32>,
    embed: Vec<f32>,
    seq: SeqScratch,
}

impl AgentEncoder {
    /// Loads `agent_corner_encoder` (lrl(C,1,2, in=96)) and `agent_cat_encoder`
    /// (lrl(C,1,2, in=12·classes)) under the head's `vb`.
    pub fn load(model: &ModelConfig, plan: &PlanningConfig, vb: &Vb) -> Self {
        let (c, k, s, nc) = (
            model.embed_dims,
            plan.agents_top_k,
            plan.steps(),
            model.det_classes,
        );
        Self {
            c,
            k,
            steps: s,
            classes: nc,
            det_n: model.det_queries,
            corner_norm: plan.corner_norm,
            corner_encoder: Seq::lrl(&vb.pp("agent_corner_encoder"), c, 1, 2, 8 * 2 * NERF_FREQS),
            cat_encoder: Seq::lrl(&vb.pp("agent_cat_encoder"), c, 1, 2, nc * 2 * NERF_FREQS),
            order: Vec::with_capacity(model.det_queries),
            yaw: vec![0.0; s],
            corners: vec![0.0; k * s * 8],
            nerf_c: vec![0.0; k * s * 8 * 2 * NERF_FREQS],
            onehot: vec![0.0; k * nc],
            nerf_k: vec![0.0; k * nc * 2 * NERF_FREQS],
            e_corner: vec![0.0; k * s * c],
            e_cat: vec![0.0; k * c],
            embed: vec![0.0; s * k * c],
            seq: SeqScratch::default(),
        }
    }

    /// Agents encoded (K).
    pub fn num_agents(&self) -> usize {
        self.k
    }

    /// `E_a [T+1, K, C]` of the last forward.
    pub fn embed(&self) -> &[f32] {
        &self.embed
    }

    /// The selected agent indices of the last forward (by descending score).
    pub fn selected(&self) -> &[usize] {
        &self.order[..self.k.min(self.order.len())]
    }

    /// The corners `[K, T+1, 4, 2]` of the last forward (metres, before normalisation).
    pub fn corners(&self) -> &[f32] {
        &self.corners
    }

    /// Selects, decodes and embeds. Allocates nothing in steady state.
    pub fn forward(&mut self, x: &AgentInputs<'_>) -> Result<(), PlanningError> {
        let (c, k, s, nc, na) = (self.c, self.k, self.steps, self.classes, self.det_n);
        check_len("det.boxes", x.boxes.len(), na * BOX_DIMS)?;
        check_len("det.cls", x.cls.len(), na * nc)?;
        check_len("det.score", x.score.len(), na)?;
        check_len("motion.traj_5hz", x.traj.len(), na * s * 2)?;
        let _span = tracing::debug_span!("agent_encode").entered();
        topk_indices_into(x.score, k, &mut self.order);
        self.onehot.fill(0.0);
        for (slot, &a) in self.order.iter().enumerate() {
            let bx = &x.boxes[a * BOX_DIMS..(a + 1) * BOX_DIMS];
            let traj = &x.traj[a * s * 2..(a + 1) * s * 2];
            traj_yaw(traj, bx[6], &mut self.yaw);
            for t in 0..s {
                let b = BevBox {
                    x: traj[2 * t],
                    y: traj[2 * t + 1],
                    w: bx[3],
                    l: bx[4],
                    yaw: self.yaw[t],
                };
                let o = (slot * s + t) * 8;
                for (i, p) in b.corners().iter().enumerate() {
                    self.corners[o + 2 * i] = p[0];
                    self.corners[o + 2 * i + 1] = p[1];
                }
            }
            let logits = &x.cls[a * nc..(a + 1) * nc];
            let best = aligndrive_nn::argmax(logits).unwrap_or(0);
            self.onehot[slot * nc + best] = 1.0;
        }
        let norm = self.corner_norm;
        for (dst, src) in self
            .nerf_c
            .chunks_exact_mut(8 * 2 * NERF_FREQS)
            .zip(self.corners.chunks_exact(8))
        {
            let mut scaled = [0.0f32; 8];
            scaled.iter_mut().zip(src).for_each(|(d, v)| *d = v / norm);
            nerf_positional_encoding(&scaled, 1, 8, NERF_FREQS, dst);
        }
        nerf_positional_encoding(&self.onehot, k, nc, NERF_FREQS, &mut self.nerf_k);
        self.corner_encoder
            .forward(&self.nerf_c, k * s, &mut self.e_corner, &mut self.seq);
        self.cat_encoder
            .forward(&self.nerf_k, k, &mut self.e_cat, &mut self.seq);
        for t in 0..s {
            for slot in 0..k {
                let dst = &mut self.embed[(t * k + slot) * c..(t * k + slot + 1) * c];
                let ec = &self.e_corner[(slot * s + t) * c..(slot * s + t + 1) * c];
                let ek = &self.e_cat[slot * c..(slot + 1) * c];
                for ((d, a), b) in dst.iter_mut().zip(ec).zip(ek) {
                    *d = a + b;
                }
            }
        }
        Ok(())
    }
}
