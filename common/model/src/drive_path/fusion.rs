//! The plan side of the query fusion in layers 1..L−1: official `QueryFusion.temp_cross_gnn`,
//! `cross_gnn`, `get_distance` and the `temp_cross_norm` / `cross_norm` LayerNorms
//! (`models/unified_head.py`), all through `MultiheadFlashAttention(distance_attention=True)`
//! = [`DistanceAttention`] with the residual onto the plan feature.
//!
//! Keys under `head.fusion_model.`: `class_embed.weight [2, C]`, `position_embd.weight
//! [num_query, C]` (frozen sin-cos, used only by the fusion `gnn` op, which the SOTA op list does
//! not have: loaded for strictness) and per fusion layer `b = 1..L−1`, base `6(b−1)`:
//! `layers.{base}.attn.*` temp_cross_gnn, `layers.{base+1}` its LN, `layers.{base+2}.attn.*`
//! cross_gnn, `layers.{base+3}` its LN (`base+4`, `base+5` are perception's agent_cross_map).
//!
//! With plan feature `f`, plan anchor embedding `e` (both `[Q, C]`):
//! - temp_cross_gnn, when the det bank had memory: keys = previous-frame agents `t_f + t_e`,
//!   values = `t_e` (**the anchor embeddings**, official `value=perception_instance_position`),
//!   distances `t_d`; no class embedding (the official adds `class_embed` only on the branch that
//!   also has map memory, which the SOTA map head does not keep). Without memory: plan
//!   self-attention, keys `f + e`, values `f`, zero distances.
//!   `f = LN(f + DA(f + e, keys, values, distances))`.
//! - cross_gnn: keys = `[a_f + class_embed[0] + a_e ; m_f + class_embed[1] + m_e]`, values =
//!   `[a_e ; m_e]`, distances `[a_d ; m_d]`; `f = LN(f + DA(f + e, …))`.

use aligndrive_nn::{
    DistanceAttention, DistanceAttnScratch, Init, LayerNorm, Tensor, Vb, sincos_1d_table_vec,
};

use super::grow;

/// The inputs perception exports for the fusion (contract names `fusion.*`), as flat views.
#[derive(Clone, Copy, Debug)]
pub struct FusionInputs<'a> {
    /// `fusion.agent_feat [L−1, Fa, C]`: top-Fa agents per fusion layer (after det stage 0).
    pub agent_feat: &'a [f32],
    /// `fusion.agent_embed [L−1, Fa, C]`: their anchor embeddings.
    pub agent_embed: &'a [f32],
    /// `fusion.agent_dist [L−1, Fa]`: ‖xy‖ of their anchors.
    pub agent_dist: &'a [f32],
    /// `fusion.map_feat [L−1, Fm, C]`.
    pub map_feat: &'a [f32],
    /// `fusion.map_embed [L−1, Fm, C]`.
    pub map_embed: &'a [f32],
    /// `fusion.map_dist [L−1, Fm]`: ‖mean xy of the polyline‖.
    pub map_dist: &'a [f32],
    /// `fusion.temp_feat [Fa, C]`: top-Fa cached agents of the det bank.
    pub temp_feat: &'a [f32],
    /// `fusion.temp_embed [Fa, C]`: embeddings of their projected anchors.
    pub temp_embed: &'a [f32],
    /// `fusion.temp_dist [Fa]`.
    pub temp_dist: &'a [f32],
    /// `fusion.temp_valid`: the det bank had temporal memory this frame.
    pub temp_valid: bool,
}

/// Work buffers of the fusion ops.
#[derive(Debug, Default)]
pub(crate) struct FusionScratch {
    query: Vec<f32>,
    key: Vec<f32>,
    value: Vec<f32>,
    dist: Vec<f32>,
    attn: Vec<f32>,
    da: DistanceAttnScratch,
}

/// The plan's two fusion ops of one layer.
#[derive(Debug)]
struct FusionLayer {
    temp_cross: DistanceAttention,
    temp_norm: LayerNorm,
    cross: DistanceAttention,
    cross_norm: LayerNorm,
}

/// The plan side of `head.fusion_model` for all fusion layers.
#[derive(Debug)]
pub(crate) struct PlanFusion {
    class_embed: Tensor,
    layers: Vec<FusionLayer>,
    c: usize,
    fa: usize,
    fm: usize,
}

impl PlanFusion {
    /// Loads the keys in the module docs under `fusion` (`head.fusion_model`) for `layers − 1`
    /// fusion layers.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn load(
        fusion: &Vb,
        c: usize,
        heads: usize,
        layers: usize,
        fa: usize,
        fm: usize,
        position_rows: usize,
    ) -> Self {
        let class_embed = fusion.pp("class_embed").get(
            &[2, c],
            "weight",
            Init::Normal {
                mean: 0.0,
                std: 0.5,
            },
        );
        // Frozen, loaded and checked for shape; no SOTA op reads it.
        let _ = fusion.pp("position_embd").get(
            &[position_rows, c],
            "weight",
            Init::Values(sincos_1d_table_vec(c, position_rows)),
        );
        let layers = (1..layers)
            .map(|b| {
                let base = 6 * (b - 1);
                let l = |k: usize| fusion.pp("layers").pp(base + k);
                FusionLayer {
                    temp_cross: DistanceAttention::load(&l(0).pp("attn"), c, heads),
                    temp_norm: LayerNorm::load(&l(1), c),
                    cross: DistanceAttention::load(&l(2).pp("attn"), c, heads),
                    cross_norm: LayerNorm::load(&l(3), c),
                }
            })
            .collect();
        Self {
            class_embed,
            layers,
            c,
            fa,
            fm,
        }
    }

    /// Both fusion ops of decoder layer `layer` (1..L−1) on `f [Q, C]` in place, `e [Q, C]` the
    /// plan anchor embedding. `temp_out`/`cross_out` receive the feature after each op's norm
    /// when given (parity trace). Allocates only while `s` grows.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        &self,
        layer: usize,
        q: usize,
        f: &mut [f32],
        e: &[f32],
        inp: &FusionInputs<'_>,
        s: &mut FusionScratch,
        temp_out: Option<&mut [f32]>,
        cross_out: Option<&mut [f32]>,
    ) {
        let (c, fa, fm) = (self.c, self.fa, self.fm);
        let fl = &self.layers[layer - 1];
        grow(&mut s.query, q * c);
        grow(&mut s.attn, q * c);
        let nk = fa + fm;
        grow(&mut s.key, nk.max(q) * c);
        grow(&mut s.value, nk.max(q) * c);
        grow(&mut s.dist, nk);

        // temp_cross_gnn + temp_cross_norm
        add_into(&mut s.query[..q * c], &f[..q * c], &e[..q * c]);
        if inp.temp_valid {
            add_into(&mut s.key[..fa * c], inp.temp_feat, inp.temp_embed);
            s.value[..fa * c].copy_from_slice(&inp.temp_embed[..fa * c]);
            fl.temp_cross.forward(
                &s.query[..q * c],
                q,
                &s.key[..fa * c],
                &s.value[..fa * c],
                fa,
                Some(&inp.temp_dist[..fa]),
                &mut s.attn[..q * c],
                &mut s.da,
            );
        } else {
            // Official: key = value = the plan feature, key_pos = its embedding, zero distances
            // (τ·0 = 0, so no distance term is evaluated).
            fl.temp_cross.forward(
                &s.query[..q * c],
                q,
                &s.query[..q * c],
                &f[..q * c],
                q,
                None,
                &mut s.attn[..q * c],
                &mut s.da,
            );
        }
        residual_norm(f, &s.attn[..q * c], &fl.temp_norm, q);
        if let Some(t) = temp_out {
            t[..q * c].copy_from_slice(&f[..q * c]);
        }

        // cross_gnn + cross_norm
        add_into(&mut s.query[..q * c], &f[..q * c], &e[..q * c]);
        let (ce0, ce1) = self.class_embed.data.split_at(c);
        let (ra, rm) = ((layer - 1) * fa, (layer - 1) * fm);
        let (ka, km) = s.key[..nk * c].split_at_mut(fa * c);
        let (va, vm) = s.value[..nk * c].split_at_mut(fa * c);
        keys_values(
            ka,
            va,
            &inp.agent_feat[ra * c..(ra + fa) * c],
            &inp.agent_embed[ra * c..(ra + fa) * c],
            ce0,
        );
        keys_values(
            km,
            vm,
            &inp.map_feat[rm * c..(rm + fm) * c],
            &inp.map_embed[rm * c..(rm + fm) * c],
            ce1,
        );
        s.dist[..fa].copy_from_slice(&inp.agent_dist[ra..ra + fa]);
        s.dist[fa..nk].copy_from_slice(&inp.map_dist[rm..rm + fm]);
        fl.cross.forward(
            &s.query[..q * c],
            q,
            &s.key[..nk * c],
            &s.value[..nk * c],
            nk,
            Some(&s.dist[..nk]),
            &mut s.attn[..q * c],
            &mut s.da,
        );
        residual_norm(f, &s.attn[..q * c], &fl.cross_norm, q);
        if let Some(t) = cross_out {
            t[..q * c].copy_from_slice(&f[..q * c]);
        }
    }
}

/// cross_gnn keys `feat + class + embed` and values `embed`, row by row (`class [C]`).
fn keys_values(key: &mut [f32], value: &mut [f32], feat: &[f32], embed: &[f32], class: &[f32]) {
    let c = class.len();
    for (((k, v), f), e) in key
        .chunks_exact_mut(c)
        .zip(value.chunks_exact_mut(c))
        .zip(feat.chunks_exact(c))
        .zip(embed.chunks_exact(c))
    {
        for i in 0..c {
            k[i] = f[i] + class[i] + e[i];
        }
        v.copy_from_slice(e);
    }
}

/// `out = a + b`.
fn add_into(out: &mut [f32], a: &[f32], b: &[f32]) {
    for ((o, x), y) in out.iter_mut().zip(a).zip(b) {
        *o = x + y;
    }
}

/// `f = LN(f + attn)` over `n` rows.
fn residual_norm(f: &mut [f32], attn: &[f32], ln: &LayerNorm, n: usize) {
    let c = ln.dim();
    f[..n * c].iter_mut().zip(attn).for_each(|(x, a)| *x += a);
    ln.forward_inplace(f, n);
}
