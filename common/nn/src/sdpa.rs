//! The multi-head scaled dot-product core shared by [`crate::MultiheadAttention`] and
//! [`crate::DistanceAttention`]: per (sequence, head) `softmax(adjust(q_h · k_hᵀ)) · v_h`, then
//! the heads merged back into `[rows, E]` (head `h` owns columns `h·d..(h+1)·d`, as torch splits
//! them). The projections, the `1/√d` scale and the output projection are the callers'; what
//! differs between them (a mask, a distance bias) is the `adjust` step on each row of logits.
//!
//! [`attend_reference`] is the naive f64 twin both reference paths use.

use faer::{Accum, MatMut, MatRef};

use crate::activation::softmax_inplace;
use crate::matmul::gemm_seq;
use crate::parallel;
use crate::seq::ensure;

/// The width `embed_dims` of an attention and the `num_heads` heads it is split into.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Heads {
    pub(crate) embed_dims: usize,
    pub(crate) num_heads: usize,
}

impl Heads {
    /// The sizes of one batched call: `batch` sequences of `nq` queries over `nk` keys.
    pub(crate) fn dims(self, batch: usize, nq: usize, nk: usize) -> SdpaDims {
        SdpaDims {
            batch,
            nq,
            nk,
            heads: self,
        }
    }
}

/// Sizes of one batched attention: `batch` independent sequences of `nq` queries over `nk`
/// keys, split into [`Heads`].
#[derive(Clone, Copy, Debug)]
pub(crate) struct SdpaDims {
    pub(crate) batch: usize,
    pub(crate) nq: usize,
    pub(crate) nk: usize,
    pub(crate) heads: Heads,
}

impl SdpaDims {
    /// Panics (naming `who`) unless `query` and `out` hold `batch·nq` rows of E and `key` and
    /// `value` `batch·nk` rows: the callers' buffers are programming errors, not input.
    pub(crate) fn check(self, who: &str, query: &[f32], key: &[f32], value: &[f32], out: &[f32]) {
        let e = self.heads.embed_dims;
        let (mq, mk) = (self.batch * self.nq, self.batch * self.nk);
        assert!(query.len() >= mq * e, "{who}: query shorter than {mq}x{e}");
        assert!(
            key.len() >= mk * e && value.len() >= mk * e,
            "{who}: key/value shorter than {mk}x{e}"
        );
        assert!(out.len() >= mq * e, "{who}: out shorter than {mq}x{e}");
    }
}

/// Reusable logits and per-head result buffers of [`attend`] (grown on demand, never shrunk).
#[derive(Clone, Debug, Default)]
pub(crate) struct SdpaScratch {
    scores: Vec<f32>,
    heads: Vec<f32>,
}

/// Work (multiply-adds of one product) from which the (sequence, head) tasks run in parallel.
const PAR_WORK: usize = 1 << 16;

/// `q [batch·nq, E]` (projected and already scaled by `1/√d`), `k`, `v [batch·nk, E]`
/// (projected): for every sequence `b`, head `h` and query row `i`, the logits row
/// `s[j] = q_h[i] · k_h[j]` goes through `adjust(b, h, i, s)` (e.g. `−∞` for blocked keys, `+=`
/// a bias), then a max-subtracted softmax, then `Σ_j p_j v_h[j]`. On return `q` holds the merged
/// context `[batch·nq, E]`. With `nk = 0` the context is zero. Allocates only while `scratch`
/// grows.
pub(crate) fn attend<F>(
    dims: SdpaDims,
    q: &mut [f32],
    k: &[f32],
    v: &[f32],
    scratch: &mut SdpaScratch,
    adjust: F,
) where
    F: Fn(usize, usize, usize, &mut [f32]) + Sync,
{
    let SdpaDims { batch, nq, nk, .. } = dims;
    let (e, nh) = (dims.heads.embed_dims, dims.heads.num_heads);
    let d = e / nh;
    let mq = batch * nq;
    if mq == 0 {
        return;
    }
    let scores = ensure(&mut scratch.scores, batch * nh * nq * nk.max(1));
    let heads = ensure(&mut scratch.heads, mq * e);
    let qr = &*q;
    let task = |idx: usize, sc: &mut [f32], hd: &mut [f32]| {
        let (bi, h) = (idx / nh, idx % nh);
        if nk == 0 {
            hd.fill(0.0);
            return;
        }
        let qh = &qr[bi * nq * e + h * d..];
        let kh = &k[bi * nk * e + h * d..];
        let vh = &v[bi * nk * e + h * d..];
        // scores[nq, nk] = q_h · k_hᵀ
        gemm_seq(
            MatMut::from_row_major_slice_mut(sc, nq, nk),
            Accum::Replace,
            MatRef::from_row_major_slice_with_stride(qh, nq, d, e),
            MatRef::from_row_major_slice_with_stride(kh, nk, d, e).transpose(),
        );
        for (i, row) in sc.chunks_exact_mut(nk).enumerate() {
            adjust(bi, h, i, row);
            softmax_inplace(row);
        }
        // heads[nq, d] = P · v_h
        gemm_seq(
            MatMut::from_row_major_slice_mut(hd, nq, d),
            Accum::Replace,
            MatRef::from_row_major_slice(sc, nq, nk),
            MatRef::from_row_major_slice_with_stride(vh, nk, d, e),
        );
    };
    let chunk = nq * nk.max(1);
    // Every (sequence, head) task writes its own chunks and computes the same thing on any
    // thread: the split changes no bit of the result.
    let threads = parallel::threads_for(batch * nh * chunk * d, PAR_WORK);
    parallel::for_each_chunk_pair_mut(scores, chunk, heads, nq * d, threads, &task);
    // heads [batch, H, nq, d] → context [batch·nq, E], over the spent q.
    let ctx = &mut q[..mq * e];
    for bi in 0..batch {
        for h in 0..nh {
            let src = &heads[(bi * nh + h) * nq * d..(bi * nh + h + 1) * nq * d];
            for i in 0..nq {
                let row = (bi * nq + i) * e + h * d;
                ctx[row..row + d].copy_from_slice(&src[i * d..(i + 1) * d]);
            }
        }
    }
}

/// Naive twin of [`attend`] in f64 on unscaled projections: the logit of (sequence `b`, head
/// `h`, query `i`, key `j`) is `logit(b, h, i, j, q_h[i]·k_h[j] / √d)` (return `−∞` to block the
/// key), softmax in f64, context written to `ctx [batch·nq, E]` as f32. A row with every key
/// blocked (or no keys) leaves its context untouched (the caller zeroes it).
pub(crate) fn attend_reference<L>(
    dims: SdpaDims,
    q: &[f64],
    k: &[f64],
    v: &[f64],
    ctx: &mut [f32],
    logit: L,
) where
    L: Fn(usize, usize, usize, usize, f64) -> f64,
{
    let SdpaDims { batch, nq, nk, .. } = dims;
    let (e, nh) = (dims.heads.embed_dims, dims.heads.num_heads);
    let d = e / nh;
    for bi in 0..batch {
        for h in 0..nh {
            for i in 0..nq {
                let s: Vec<f64> = (0..nk)
                    .map(|j| {
                        let dot: f64 = (0..d)
                            .map(|t| {
                                q[(bi * nq + i) * e + h * d + t] * k[(bi * nk + j) * e + h * d + t]
                            })
                            .sum();
                        logit(bi, h, i, j, dot / (d as f64).sqrt())
                    })
                    .collect();
                let mx = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                if mx == f64::NEG_INFINITY {
                    continue;
                }
                let ex: Vec<f64> = s.iter().map(|x| (x - mx).exp()).collect();
                let z: f64 = ex.iter().sum();
                for t in 0..d {
                    let acc: f64 = (0..nk)
                        .map(|j| ex[j] / z * v[(bi * nk + j) * e + h * d + t])
                        .sum();
                    ctx[(bi * nq + i) * e + h * d + t] = acc as f32;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{assert_close, randn};

    #[test]
    fn fast_core_matches_reference_with_an_adjustment() {
        // 2 sequences, 3 queries over 4 keys, E = 8 in 2 heads; the adjustment blocks key 0
        // of head 1 and biases key 3 by the query row.
        let dims = Heads {
            embed_dims: 8,
            num_heads: 2,
        }
        .dims(2, 3, 4);
        let q = randn(2 * 3 * 8, 1);
        let k = randn(2 * 4 * 8, 2);
        let v = randn(2 * 4 * 8, 3);
        let bias = |h: usize, i: usize, j: usize| match (h, j) {
            (1, 0) => f64::NEG_INFINITY,
            (_, 3) => 0.5 * i as f64,
            _ => 0.0,
        };
        let scale = 1.0 / 2.0f32; // 1/√d, d = 4
        let mut fast: Vec<f32> = q.iter().map(|x| x * scale).collect();
        attend(
            dims,
            &mut fast,
            &k,
            &v,
            &mut SdpaScratch::default(),
            |_, h, i, row| {
                for (j, s) in row.iter_mut().enumerate() {
                    *s += bias(h, i, j) as f32;
                }
            },
        );
        let f64s = |x: &[f32]| x.iter().map(|&a| f64::from(a)).collect::<Vec<_>>();
        let mut slow = vec![0.0f32; fast.len()];
        attend_reference(
            dims,
            &f64s(&q),
            &f64s(&k),
            &f64s(&v),
            &mut slow,
            |_, h, i, j, s| s + bias(h, i, j),
        );
        assert_close(&fast, &slow, 1e-5);
    }

    #[test]
    fn no_keys_give_a_zero_context() {
        let dims = Heads {
            embed_dims: 4,
            num_heads: 2,
        }
        .dims(1, 2, 0);
        let mut q = vec![1.0f32; 8];
        attend(
            dims,
            &mut q,
            &[],
            &[],
            &mut SdpaScratch::default(),
            |_, _, _, _| {},
        );
        assert_eq!(q, vec![0.0; 8]);
    }
}
