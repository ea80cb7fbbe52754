//! Distance-biased multi-head attention: the official `DistanceAttention`
//! (`projects_sp/mmdet3d_plugin/models/attention.py`, class `DistanceAttention`, reached through
//! `MultiheadFlashAttention(distance_attention=True)`).
//!
//! Keys relative to the vb passed to [`DistanceAttention::load`] (callers pass `vb.pp("attn")`):
//! `q_attn.weight`, `k_attn.weight`, `v_attn.weight` `[E, E]` (no bias: the official
//! `qkv_bias=False`), `proj.weight [E, E]`, `proj.bias [E]`, and the distance MLP
//! `dist_mlp.0.{weight [E, E], bias [E]}` → ReLU → `dist_mlp.2.{weight [H, E], bias [H]}`.
//!
//! For one sequence with queries `q` (`nq` rows), keys `k`, values `v` (`nk` rows) and one
//! distance `d_j ≥ 0` per key, head `h` computes
//!
//! ```text
//! τ[j, h]   = dist_mlp(k)[j, h]                      (from the key rows as given, before k_attn)
//! s[i, j]   = (q_attn(q)_h[i] · k_attn(k)_h[j]) / √(E/H)  +  τ[j, h] · d_j
//! out       = proj( concat_h softmax_j(s) · v_attn(v)_h )
//! ```
//!
//! The official `forward` negates the distances ("we want to penalize larger distances") and then
//! subtracts `τ·(−d)`, so the bias that actually enters the logits is `+τ·d`: whether far keys are
//! penalised is up to the learned sign of `τ`. This is reproduced exactly. `τ` depends only on the
//! key (it is the same for every query). The bias is per key, not per (query, key) pair: the
//! official `distances` is `[B, S]`, broadcast to `[B, 1, 1, S]`. With no distances (`None`,
//! the official `distances=None`) the MLP is not evaluated and the attention is plain scaled
//! dot-product attention; zero distances give the same result.
//!
//! The caller's job, following the official `MultiheadFlashAttention.forward`:
//! - `query = query + query_pos` and `key = key + key_pos` BEFORE calling (so `τ` sees the
//!   position-added key). Where the official caller passes `key=None` (self-attention), key and
//!   value are the query WITHOUT its position (the official `key = query` happens before the
//!   position add, and `key_pos` falls back to `query_pos` because the shapes match): pass
//!   `query + query_pos` as both query and key, and the plain query as value.
//! - The value gets no position.
//! - The residual: the official returns `identity + out` with `identity` defaulting to the query
//!   before its position add.
//! - The official `key_padding_mask` is accepted and ignored by `DistanceAttention`, and the
//!   wrapper asserts `attn_mask is None`: there is no mask here.

use crate::activation::Activation;
use crate::linear::Linear;
use crate::sdpa::{Heads, SdpaScratch, attend, attend_reference};
use crate::seq::ensure;
use crate::weights::Vb;

/// Reusable buffers for [`DistanceAttention`] (grown on demand, never shrunk): the steady state
/// allocates nothing.
#[derive(Clone, Debug, Default)]
pub struct DistanceAttnScratch {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    hidden: Vec<f32>,
    tau: Vec<f32>,
    core: SdpaScratch,
}

/// The official `DistanceAttention` (see the module docs for the exact formula and the caller's
/// job).
#[derive(Clone, Debug)]
pub struct DistanceAttention {
    q_attn: Linear,
    k_attn: Linear,
    v_attn: Linear,
    proj: Linear,
    dist_fc: Linear,
    dist_out: Linear,
    heads: Heads,
}

impl DistanceAttention {
    /// From layers in hand: `q_attn`, `k_attn`, `v_attn` E→E (any bias is used as given; the
    /// official ones have none), `proj` E→E, `dist_fc` E→E, `dist_out` E→H.
    ///
    /// # Panics
    /// If the widths are inconsistent or `E % H != 0` (programming errors; loaded layers match).
    pub fn new(
        q_attn: Linear,
        k_attn: Linear,
        v_attn: Linear,
        proj: Linear,
        dist_fc: Linear,
        dist_out: Linear,
    ) -> Self {
        let e = proj.out_dim();
        let h = dist_out.out_dim();
        for (name, l) in [
            ("q_attn", &q_attn),
            ("k_attn", &k_attn),
            ("v_attn", &v_attn),
            ("proj", &proj),
            ("dist_mlp.0", &dist_fc),
        ] {
            assert!(
                l.in_dim() == e && l.out_dim() == e,
                "DistanceAttention: {name} must be {e}→{e}, is {}→{}",
                l.in_dim(),
                l.out_dim()
            );
        }
        assert_eq!(
            dist_out.in_dim(),
            e,
            "DistanceAttention: dist_mlp.2 must read E={e}"
        );
        assert!(
            h > 0 && e.is_multiple_of(h),
            "DistanceAttention: embed_dims {e} not divisible by {h} heads"
        );
        Self {
            q_attn,
            k_attn,
            v_attn,
            proj,
            dist_fc,
            dist_out,
            heads: Heads {
                embed_dims: e,
                num_heads: h,
            },
        }
    }

    /// Loads the official tensors relative to `vb` (callers pass `vb.pp("attn")`):
    /// `{q,k,v}_attn.weight`, `proj.{weight,bias}`, `dist_mlp.0.{weight,bias}`,
    /// `dist_mlp.2.{weight,bias}`. Generator: torch's default `U(±1/√fan_in)`.
    ///
    /// # Panics
    /// If `embed_dims % num_heads != 0`.
    pub fn load(vb: &Vb, embed_dims: usize, num_heads: usize) -> Self {
        let e = embed_dims;
        Self::new(
            Linear::load(&vb.pp("q_attn"), e, e, false),
            Linear::load(&vb.pp("k_attn"), e, e, false),
            Linear::load(&vb.pp("v_attn"), e, e, false),
            Linear::load(&vb.pp("proj"), e, e, true),
            Linear::load(&vb.pp("dist_mlp.0"), e, e, true),
            Linear::load(&vb.pp("dist_mlp.2"), e, num_heads, true),
        )
    }

    /// Embedding width E.
    pub fn embed_dims(&self) -> usize {
        self.heads.embed_dims
    }

    /// Number of heads H.
    pub fn num_heads(&self) -> usize {
        self.heads.num_heads
    }

    /// One sequence: `out[nq, E] = DistanceAttention(query[nq, E], key[nk, E], value[nk, E],
    /// distances[nk])` (no residual, no position adds: see the module docs). Allocates only
    /// while `scratch` grows.
    ///
    /// # Panics
    /// If a buffer is too short or `distances` is not `nk` long.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        query: &[f32],
        nq: usize,
        key: &[f32],
        value: &[f32],
        nk: usize,
        distances: Option<&[f32]>,
        out: &mut [f32],
        scratch: &mut DistanceAttnScratch,
    ) {
        self.forward_batched(1, nq, nk, query, key, value, distances, out, scratch);
    }

    /// `batch` independent sequences: `query [batch·nq, E]`, `key`/`value [batch·nk, E]`,
    /// `distances [batch, nk]`, `out [batch·nq, E]` (sequence-major rows). Projections run as
    /// one matmul each; the (sequence, head) attentions run in parallel when large. Allocates
    /// only while `scratch` grows.
    ///
    /// # Panics
    /// If a buffer is too short or `distances` is not `batch·nk` long.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_batched(
        &self,
        batch: usize,
        nq: usize,
        nk: usize,
        query: &[f32],
        key: &[f32],
        value: &[f32],
        distances: Option<&[f32]>,
        out: &mut [f32],
        scratch: &mut DistanceAttnScratch,
    ) {
        let (e, nh) = (self.heads.embed_dims, self.heads.num_heads);
        let d = e / nh;
        let (mq, mk) = (batch * nq, batch * nk);
        let dims = self.heads.dims(batch, nq, nk);
        dims.check("DistanceAttention", query, key, value, out);
        if let Some(dist) = distances {
            assert_eq!(
                dist.len(),
                mk,
                "DistanceAttention: distances must be [batch={batch}, nk={nk}]"
            );
        }
        if mq == 0 {
            return;
        }
        let q = ensure(&mut scratch.q, mq * e);
        self.q_attn.forward(query, mq, q);
        let scale = 1.0 / (d as f32).sqrt();
        q.iter_mut().for_each(|v| *v *= scale);
        let k = ensure(&mut scratch.k, mk * e);
        self.k_attn.forward(key, mk, k);
        let v = ensure(&mut scratch.v, mk * e);
        self.v_attn.forward(value, mk, v);
        let (k, v) = (&*k, &*v);
        // bias[j, h] = τ[j, h] · d_j (the official double negation cancels).
        let bias = ensure(&mut scratch.tau, mk * nh);
        match distances {
            Some(dist) if mk > 0 => {
                let hidden = ensure(&mut scratch.hidden, mk * e);
                self.dist_fc.forward_act(key, mk, hidden, Activation::Relu);
                self.dist_out.forward(hidden, mk, bias);
                for (row, &dj) in bias.chunks_exact_mut(nh).zip(dist) {
                    row.iter_mut().for_each(|t| *t *= dj);
                }
            }
            _ => bias.fill(0.0),
        }
        let bias = &*bias;
        attend(dims, q, k, v, &mut scratch.core, |bi, h, _, row| {
            for (j, s) in row.iter_mut().enumerate() {
                *s += bias[(bi * nk + j) * nh + h];
            }
        });
        let ctx = &scratch.q[..mq * e];
        self.proj.forward(ctx, mq, out);
    }

    /// Naive reference twin of [`DistanceAttention::forward_batched`]: written as the official
    /// formula reads (negated distances, `s − τ·(−d)`), f64 softmax.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_reference(
        &self,
        batch: usize,
        nq: usize,
        nk: usize,
        query: &[f32],
        key: &[f32],
        value: &[f32],
        distances: Option<&[f32]>,
        out: &mut [f32],
    ) {
        let (e, nh) = (self.heads.embed_dims, self.heads.num_heads);
        let lin = |l: &Linear, x: &[f32], r: usize| -> Vec<f32> {
            let mut o = vec![0.0f32; r * l.out_dim()];
            l.forward_reference(x, r, &mut o);
            o
        };
        let q = lin(&self.q_attn, query, batch * nq);
        let k = lin(&self.k_attn, key, batch * nk);
        let v = lin(&self.v_attn, value, batch * nk);
        let tau = distances.map(|_| {
            let mut hidden = lin(&self.dist_fc, key, batch * nk);
            hidden.iter_mut().for_each(|x| *x = x.max(0.0));
            lin(&self.dist_out, &hidden, batch * nk)
        });
        let mut ctx = vec![0.0f32; batch * nq * e];
        let f64s = |x: &[f32]| x.iter().map(|&a| f64::from(a)).collect::<Vec<f64>>();
        let (q, k, v) = (f64s(&q), f64s(&k), f64s(&v));
        attend_reference(
            self.heads.dims(batch, nq, nk),
            &q,
            &k,
            &v,
            &mut ctx,
            |bi, h, _, j, s| match (distances, &tau) {
                (Some(dist), Some(tau)) => {
                    let neg = -f64::from(dist[bi * nk + j]);
                    s - f64::from(tau[(bi * nk + j) * nh + h]) * neg
                }
                _ => s,
            },
        );
        self.proj.forward_reference(&ctx, batch * nq, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{assert_close, rand_uniform, randn};
    use crate::weights::WeightSource;

    #[test]
    fn matches_reference_with_and_without_distances() {
        let da = DistanceAttention::load(&WeightSource::generator(11).root().pp("attn"), 32, 4);
        let (batch, nq, nk) = (3, 6, 5);
        let q = randn(batch * nq * 32, 1);
        let k = randn(batch * nk * 32, 2);
        let v = randn(batch * nk * 32, 3);
        let dist = rand_uniform(batch * nk, 0.0, 40.0, 4);
        let mut sc = DistanceAttnScratch::default();
        for distances in [None, Some(dist.as_slice())] {
            let mut a = vec![0.0; batch * nq * 32];
            let mut r = vec![0.0; batch * nq * 32];
            da.forward_batched(batch, nq, nk, &q, &k, &v, distances, &mut a, &mut sc);
            da.forward_reference(batch, nq, nk, &q, &k, &v, distances, &mut r);
            assert_close(&a, &r, 1e-4);
        }
        // a larger, parallel case at the official width: 24 queries over 50 keys, 8 heads
        let da = DistanceAttention::load(&WeightSource::generator(12).root(), 256, 8);
        let q = randn(24 * 256, 5);
        let k = randn(50 * 256, 6);
        let dist = rand_uniform(50, 0.0, 60.0, 7);
        let mut a = vec![0.0; q.len()];
        let mut r = vec![0.0; q.len()];
        da.forward(&q, 24, &k, &k, 50, Some(&dist), &mut a, &mut sc);
        da.forward_reference(1, 24, 50, &q, &k, &k, Some(&dist), &mut r);
        assert_close(&a, &r, 1e-4);
    }

    #[test]
    fn distances_change_the_result_and_zero_distances_do_not() {
        let da = DistanceAttention::load(&WeightSource::generator(13).root(), 16, 2);
        let (nq, nk) = (4, 7);
        let q = randn(nq * 16, 8);
        let k = randn(nk * 16, 9);
        let mut sc = DistanceAttnScratch::default();
        let run = |dist: Option<&[f32]>, sc: &mut DistanceAttnScratch| {
            let mut o = vec![0.0; nq * 16];
            da.forward(&q, nq, &k, &k, nk, dist, &mut o, sc);
            o
        };
        let plain = run(None, &mut sc);
        let zeros = vec![0.0; nk];
        assert_close(&run(Some(&zeros), &mut sc), &plain, 1e-6);
        let far: Vec<f32> = (0..nk).map(|j| 10.0 * j as f32).collect();
        let biased = run(Some(&far), &mut sc);
        let diff = biased
            .iter()
            .zip(&plain)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(diff > 1e-3, "distances had no effect (max diff {diff})");
    }

    #[test]
    fn one_key_returns_projected_value() {
        // With one key the softmax is 1 whatever the bias: out = proj(v_attn(value)).
        let da = DistanceAttention::load(&WeightSource::generator(14).root(), 16, 4);
        let q = randn(3 * 16, 1);
        let kv = randn(16, 2);
        let mut out = vec![0.0; 3 * 16];
        let dist = [25.0];
        da.forward(
            &q,
            3,
            &kv,
            &kv,
            1,
            Some(&dist),
            &mut out,
            &mut DistanceAttnScratch::default(),
        );
        let mut vp = vec![0.0; 16];
        da.v_attn.forward(&kv, 1, &mut vp);
        let mut want = vec![0.0; 16];
        da.proj.forward(&vp, 1, &mut want);
        for row in out.chunks_exact(16) {
            assert_close(row, &want, 1e-5);
        }
    }
}
