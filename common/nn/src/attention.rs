//! Multi-head attention with torch's packed `nn.MultiheadAttention` layout.
//!
//! Keys relative to the vb passed to [`MultiheadAttention::load`] (callers pass `vb.pp("attn")`):
//! `in_proj_weight [3E, E]` (q, k, v stacked by rows, torch `chunk(3)`), `in_proj_bias [3E]`,
//! `out_proj.weight [E, E]`, `out_proj.bias [E]`.
//!
//! `forward` computes `out_proj(softmax(q kᵀ/√d) v)` only: the residual (`query + …`) and the
//! positional-encoding adds (`query + query_pos`, `key + key_pos`) are the caller's job. Head `h`
//! uses columns `h·d..(h+1)·d` of the projected q/k/v, as torch does.

use crate::activation::Activation;
use crate::linear::Linear;
use crate::matmul::{Epilogue, matmul_xwt_epilogue};
use crate::sdpa::{Heads, SdpaScratch, attend, attend_reference};
use crate::seq::ensure;
use crate::weights::{Init, Tensor, Vb};

/// Which (query, key) pairs are blocked. `true` always means "do not attend" (torch bool masks).
///
/// A query row whose keys are all blocked gets a zero attention result (so its output is the
/// out_proj bias); torch would produce NaN there.
#[derive(Clone, Copy, Debug, Default)]
pub enum AttnMask<'a> {
    /// Attend to every key.
    #[default]
    None,
    /// Query `i` may not attend to key `j > i` (causal self-attention).
    Causal,
    /// `[nq, nk]` blocked pairs, shared by every sequence of a batch (torch `attn_mask`).
    Dense(&'a [bool]),
    /// `[batch, nk]` blocked keys per sequence (torch `key_padding_mask`).
    KeyPadding(&'a [bool]),
}

/// Reusable buffers for [`MultiheadAttention`] (grown on demand, never shrunk): steady state
/// allocates nothing.
#[derive(Clone, Debug, Default)]
pub struct AttnScratch {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    core: SdpaScratch,
}

/// torch `nn.MultiheadAttention` (batch of independent sequences, kdim = vdim = E).
#[derive(Clone, Debug)]
pub struct MultiheadAttention {
    in_proj_weight: Tensor,
    in_proj_bias: Tensor,
    out_proj: Linear,
    heads: Heads,
}

impl MultiheadAttention {
    /// From tensors in hand: `in_proj_weight [3E, E]`, `in_proj_bias [3E]`, `out_proj` E→E.
    ///
    /// # Panics
    /// If shapes are inconsistent or `E % num_heads != 0`.
    pub fn new(
        in_proj_weight: Tensor,
        in_proj_bias: Tensor,
        out_proj: Linear,
        num_heads: usize,
    ) -> Self {
        let e = out_proj.out_dim();
        assert_eq!(
            in_proj_weight.shape,
            [3 * e, e],
            "in_proj_weight must be [3E, E]"
        );
        assert_eq!(in_proj_bias.shape, [3 * e], "in_proj_bias must be [3E]");
        assert_eq!(out_proj.in_dim(), e, "out_proj must be E→E");
        assert!(
            num_heads > 0 && e.is_multiple_of(num_heads),
            "embed_dims {e} not divisible by {num_heads} heads"
        );
        Self {
            in_proj_weight,
            in_proj_bias,
            out_proj,
            heads: Heads {
                embed_dims: e,
                num_heads,
            },
        }
    }

    /// Loads `in_proj_weight`, `in_proj_bias`, `out_proj.{weight,bias}` relative to `vb`
    /// (callers pass `vb.pp("attn")`). Generator: uniform `±1/√E` projections.
    ///
    /// # Panics
    /// If `embed_dims % num_heads != 0`.
    pub fn load(vb: &Vb, embed_dims: usize, num_heads: usize) -> Self {
        let e = embed_dims;
        let w = vb.get(&[3 * e, e], "in_proj_weight", Init::linear(e));
        let b = vb.get(&[3 * e], "in_proj_bias", Init::linear(e));
        let out = Linear::load(&vb.pp("out_proj"), e, e, true);
        Self::new(w, b, out, num_heads)
    }

    /// Embedding width E.
    pub fn embed_dims(&self) -> usize {
        self.heads.embed_dims
    }

    /// Number of heads.
    pub fn num_heads(&self) -> usize {
        self.heads.num_heads
    }

    /// One sequence: `out[nq, E] = MHA(query[nq, E], key[nk, E], value[nk, E])` (no residual).
    /// Allocates only while `scratch` grows; steady state allocates nothing.
    ///
    /// # Panics
    /// If a buffer is too short or the mask has the wrong length.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        query: &[f32],
        key: &[f32],
        value: &[f32],
        nq: usize,
        nk: usize,
        mask: AttnMask<'_>,
        out: &mut [f32],
        scratch: &mut AttnScratch,
    ) {
        self.forward_batched(1, nq, nk, query, key, value, mask, out, scratch);
    }

    /// `batch` independent sequences: `query [batch·nq, E]`, `key`/`value [batch·nk, E]`,
    /// `out [batch·nq, E]` (sequence-major rows). Projections run as one big matmul; the
    /// (sequence, head) attentions run in parallel. Allocates only while `scratch` grows.
    ///
    /// # Panics
    /// If a buffer is too short or the mask has the wrong length.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_batched(
        &self,
        batch: usize,
        nq: usize,
        nk: usize,
        query: &[f32],
        key: &[f32],
        value: &[f32],
        mask: AttnMask<'_>,
        out: &mut [f32],
        scratch: &mut AttnScratch,
    ) {
        let (e, nh) = (self.heads.embed_dims, self.heads.num_heads);
        let d = e / nh;
        let (mq, mk) = (batch * nq, batch * nk);
        let dims = self.heads.dims(batch, nq, nk);
        dims.check("MHA", query, key, value, out);
        match mask {
            AttnMask::Dense(m) => assert_eq!(m.len(), nq * nk, "MHA: dense mask must be [nq, nk]"),
            AttnMask::KeyPadding(m) => assert_eq!(
                m.len(),
                batch * nk,
                "MHA: key padding mask must be [batch, nk]"
            ),
            AttnMask::None | AttnMask::Causal => {}
        }
        if mq == 0 {
            return;
        }
        let w = &self.in_proj_weight.data;
        let b = &self.in_proj_bias.data;
        let q = ensure(&mut scratch.q, mq * e);
        project(query, &w[..e * e], &b[..e], mq, e, q);
        let scale = 1.0 / (d as f32).sqrt();
        q.iter_mut().for_each(|v| *v *= scale);
        let k = ensure(&mut scratch.k, mk * e);
        project(key, &w[e * e..2 * e * e], &b[e..2 * e], mk, e, k);
        let v = ensure(&mut scratch.v, mk * e);
        project(value, &w[2 * e * e..], &b[2 * e..], mk, e, v);
        let (k, v) = (&*k, &*v);
        attend(
            dims,
            q,
            k,
            v,
            &mut scratch.core,
            |bi, _, i, row| match mask {
                AttnMask::None => {}
                AttnMask::Causal => row
                    .iter_mut()
                    .skip(i + 1)
                    .for_each(|s| *s = f32::NEG_INFINITY),
                AttnMask::Dense(m) => {
                    for (s, &blk) in row.iter_mut().zip(&m[i * nk..(i + 1) * nk]) {
                        if blk {
                            *s = f32::NEG_INFINITY;
                        }
                    }
                }
                AttnMask::KeyPadding(m) => {
                    for (s, &blk) in row.iter_mut().zip(&m[bi * nk..(bi + 1) * nk]) {
                        if blk {
                            *s = f32::NEG_INFINITY;
                        }
                    }
                }
            },
        );
        let ctx = &scratch.q[..mq * e];
        self.out_proj.forward(ctx, mq, out);
    }

    /// Naive reference twin of [`MultiheadAttention::forward_batched`] (f64 softmax).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_reference(
        &self,
        batch: usize,
        nq: usize,
        nk: usize,
        query: &[f32],
        key: &[f32],
        value: &[f32],
        mask: AttnMask<'_>,
        out: &mut [f32],
    ) {
        let e = self.heads.embed_dims;
        let w = &self.in_proj_weight.data;
        let b = &self.in_proj_bias.data;
        let proj = |x: &[f32], r: usize, part: usize| -> Vec<f64> {
            let mut o = vec![0.0f64; r * e];
            for i in 0..r {
                for j in 0..e {
                    let mut s = f64::from(b[part * e + j]);
                    for t in 0..e {
                        s += f64::from(x[i * e + t]) * f64::from(w[(part * e + j) * e + t]);
                    }
                    o[i * e + j] = s;
                }
            }
            o
        };
        let (q, k, v) = (
            proj(query, batch * nq, 0),
            proj(key, batch * nk, 1),
            proj(value, batch * nk, 2),
        );
        let mut ctx = vec![0.0f32; batch * nq * e];
        let dims = self.heads.dims(batch, nq, nk);
        attend_reference(dims, &q, &k, &v, &mut ctx, |bi, _, i, j, s| {
            let blocked = match mask {
                AttnMask::None => false,
                AttnMask::Causal => j > i,
                AttnMask::Dense(m) => m[i * nk + j],
                AttnMask::KeyPadding(m) => m[bi * nk + j],
            };
            if blocked { f64::NEG_INFINITY } else { s }
        });
        self.out_proj.forward_reference(&ctx, batch * nq, out);
    }
}

/// `out[r, e] = x[r, e] · Wᵀ + b` for one third of the packed in-projection.
fn project(x: &[f32], w: &[f32], b: &[f32], r: usize, e: usize, out: &mut [f32]) {
    let ep = Epilogue {
        bias: Some(b),
        act: Activation::Identity,
    };
    matmul_xwt_epilogue(out, x, w, [r, e, e], false, ep);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{assert_close, randn};
    use crate::weights::WeightSource;

    #[test]
    fn matches_reference_with_masks() {
        let mha = MultiheadAttention::load(&WeightSource::generator(5).root().pp("attn"), 32, 4);
        let (batch, nq, nk) = (3, 5, 5);
        let q = randn(batch * nq * 32, 1);
        let k = randn(batch * nk * 32, 2);
        let v = randn(batch * nk * 32, 3);
        let dense: Vec<bool> = (0..nq * nk).map(|i| i % 3 == 1).collect();
        let pad: Vec<bool> = (0..batch * nk).map(|i| i % nk == 4 || i == 5).collect();
        let mut sc = AttnScratch::default();
        for mask in [
            AttnMask::None,
            AttnMask::Causal,
            AttnMask::Dense(&dense),
            AttnMask::KeyPadding(&pad),
        ] {
            let mut a = vec![0.0; batch * nq * 32];
            let mut r = vec![0.0; batch * nq * 32];
            mha.forward_batched(batch, nq, nk, &q, &k, &v, mask, &mut a, &mut sc);
            mha.forward_reference(batch, nq, nk, &q, &k, &v, mask, &mut r);
            assert_close(&a, &r, 1e-4);
        }
        // a larger, parallel case: 40 sequences of 16 tokens, E=64, 8 heads
        let mha = MultiheadAttention::load(&WeightSource::generator(6).root(), 64, 8);
        let q = randn(40 * 16 * 64, 4);
        let mut a = vec![0.0; q.len()];
        let mut r = vec![0.0; q.len()];
        mha.forward_batched(40, 16, 16, &q, &q, &q, AttnMask::Causal, &mut a, &mut sc);
        mha.forward_reference(40, 16, 16, &q, &q, &q, AttnMask::Causal, &mut r);
        assert_close(&a, &r, 1e-4);
    }

    #[test]
    fn one_key_returns_projected_value() {
        // With one key, softmax = 1, so out = out_proj(v_proj(value)) regardless of the query.
        let mha = MultiheadAttention::load(&WeightSource::generator(8).root(), 16, 2);
        let q = randn(3 * 16, 1);
        let kv = randn(16, 2);
        let mut out = vec![0.0; 3 * 16];
        mha.forward(
            &q,
            &kv,
            &kv,
            3,
            1,
            AttnMask::None,
            &mut out,
            &mut AttnScratch::default(),
        );
        let e = 16;
        let mut vp = vec![0.0; e];
        project(
            &kv,
            &mha.in_proj_weight.data[2 * e * e..],
            &mha.in_proj_bias.data[2 * e..],
            1,
            e,
            &mut vp,
        );
        let mut want = vec![0.0; e];
        mha.out_proj.forward(&vp, 1, &mut want);
        for row in out.chunks_exact(e) {
            assert_close(row, &want, 1e-5);
        }
    }
}
