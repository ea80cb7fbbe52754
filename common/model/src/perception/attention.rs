//! The decoders' attention patterns (official `Sparse4DHead.graph_model` around
//! `models/attention.py MultiheadFlashAttention.forward`: `key = query` and `value = key` when
//! absent, `key_pos = query_pos` when absent, the identity is the query before its position).
//!
//! - Decoupled (det head, 2C wide, `decouple_attn=True`): `q = [f ‖ emb]`, key `[k ‖ kemb]` (or
//!   `q`), value `fc_before(k)` (or, when the official call passes no value — temp_gnn on the
//!   first frame — the 2C key itself), `f ← fc_after(q + MHA(q, k, v))`.
//! - Plain (C wide: map gnn, agent_cross_map): `f ← f + MHA(f + emb, k + kemb, k)` — the value
//!   is the keys' own features.

use aligndrive_nn::{AttnMask, AttnScratch, Linear, MultiheadAttention};

use super::anchor_encoder::grow;

/// Where the decoupled attention's keys and values come from.
pub(crate) enum DecoupledKv<'a> {
    /// gnn: key = query, value = `fc_before(f)`.
    SelfAttn,
    /// temp_gnn with memory: key `[tf ‖ temb]`, value `fc_before(tf)`, `n` cached rows.
    Memory {
        f: &'a [f32],
        emb: &'a [f32],
        n: usize,
    },
    /// temp_gnn without memory: key = query, value = key (no `fc_before`).
    SelfNoValue,
}

/// Buffers shared by every attention of the decoder.
#[derive(Debug, Default)]
pub(crate) struct AttnBufs {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    o: Vec<f32>,
    scratch: AttnScratch,
}

/// The det head's `fc_before` / `fc_after` (shared by its temp_gnn and gnn ops).
#[derive(Debug)]
pub(crate) struct Decoupler {
    pub fc_before: Linear,
    pub fc_after: Linear,
    pub c: usize,
}

fn cat_rows(a: &[f32], b: &[f32], n: usize, c: usize, out: &mut [f32]) {
    for i in 0..n {
        out[i * 2 * c..i * 2 * c + c].copy_from_slice(&a[i * c..(i + 1) * c]);
        out[i * 2 * c + c..(i + 1) * 2 * c].copy_from_slice(&b[i * c..(i + 1) * c]);
    }
}

impl Decoupler {
    /// `f[n, C] ← fc_after(q + MHA(q, k, v))` with `q = [f ‖ emb]` (see [`DecoupledKv`]).
    pub(crate) fn forward(
        &self,
        mha: &MultiheadAttention,
        f: &mut [f32],
        emb: &[f32],
        n: usize,
        kv: DecoupledKv<'_>,
        b: &mut AttnBufs,
    ) {
        let (c, c2) = (self.c, 2 * self.c);
        grow(&mut b.q, n * c2);
        grow(&mut b.o, n * c2);
        cat_rows(f, emb, n, c, &mut b.q);
        let q = &b.q[..n * c2];
        match kv {
            DecoupledKv::SelfAttn => {
                grow(&mut b.v, n * c2);
                self.fc_before.forward(f, n, &mut b.v[..n * c2]);
                mha.forward(
                    q,
                    q,
                    &b.v[..n * c2],
                    n,
                    n,
                    AttnMask::None,
                    &mut b.o,
                    &mut b.scratch,
                );
            }
            DecoupledKv::Memory {
                f: tf,
                emb: te,
                n: nk,
            } => {
                grow(&mut b.k, nk * c2);
                grow(&mut b.v, nk * c2);
                cat_rows(tf, te, nk, c, &mut b.k);
                self.fc_before.forward(tf, nk, &mut b.v[..nk * c2]);
                let (k, v) = (&b.k[..nk * c2], &b.v[..nk * c2]);
                mha.forward(q, k, v, n, nk, AttnMask::None, &mut b.o, &mut b.scratch);
            }
            DecoupledKv::SelfNoValue => {
                mha.forward(q, q, q, n, n, AttnMask::None, &mut b.o, &mut b.scratch);
            }
        }
        b.o[..n * c2].iter_mut().zip(q).for_each(|(o, q)| *o += q);
        self.fc_after.forward(&b.o[..n * c2], n, &mut f[..n * c]);
    }
}

/// `f[nq, C] ← f + MHA(f + emb, kf + kemb, kf)`; `key = None` means self-attention.
pub(crate) fn plain(
    mha: &MultiheadAttention,
    f: &mut [f32],
    emb: &[f32],
    nq: usize,
    key: Option<(&[f32], &[f32], usize)>,
    c: usize,
    b: &mut AttnBufs,
) {
    grow(&mut b.q, nq * c);
    grow(&mut b.o, nq * c);
    for ((q, x), e) in b.q[..nq * c]
        .iter_mut()
        .zip(&f[..nq * c])
        .zip(&emb[..nq * c])
    {
        *q = x + e;
    }
    match key {
        None => {
            let q = &b.q[..nq * c];
            mha.forward(
                q,
                q,
                &f[..nq * c],
                nq,
                nq,
                AttnMask::None,
                &mut b.o,
                &mut b.scratch,
            );
        }
        Some((kf, ke, nk)) => {
            grow(&mut b.k, nk * c);
            for ((k, x), e) in b.k[..nk * c]
                .iter_mut()
                .zip(&kf[..nk * c])
                .zip(&ke[..nk * c])
            {
                *k = x + e;
            }
            mha.forward(
                &b.q[..nq * c],
                &b.k[..nk * c],
                &kf[..nk * c],
                nq,
                nk,
                AttnMask::None,
                &mut b.o,
                &mut b.scratch,
            );
        }
    }
    f[..nq * c]
        .iter_mut()
        .zip(&b.o[..nq * c])
        .for_each(|(x, o)| *x += o);
}
