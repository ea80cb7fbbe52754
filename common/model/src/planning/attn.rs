//! HiP-AD's `MultiheadFlashAttention` around the packed torch kernel:
//! `x ← x + out_proj(MHA(x + query_pos, key + key_pos, value))`, with the defaults
//! key = query, value = key (before any positional add) and key_pos = query_pos.

use aligndrive_nn::{AttnMask, AttnScratch, MultiheadAttention, Vb};

/// The keys of one attention call.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Keys<'a> {
    /// Self-attention: key = value = the query features, key_pos = query_pos.
    SelfAttn,
    /// Cross-attention to `key` (`nk` rows), optional `key_pos`, and `value` rows.
    Cross {
        key: &'a [f32],
        key_pos: Option<&'a [f32]>,
        value: &'a [f32],
    },
}

/// A residual multi-head attention with its own preallocated buffers.
#[derive(Clone, Debug)]
pub(crate) struct FlashAttn {
    mha: MultiheadAttention,
    q: Vec<f32>,
    k: Vec<f32>,
    out: Vec<f32>,
    scratch: AttnScratch,
}

impl FlashAttn {
    /// Loads `attn.{in_proj_weight, in_proj_bias, out_proj.*}` under `vb`; buffers sized for
    /// `max_q` query rows and `max_k` key rows.
    pub(crate) fn load(vb: &Vb, c: usize, heads: usize, max_q: usize, max_k: usize) -> Self {
        Self {
            mha: MultiheadAttention::load(&vb.pp("attn"), c, heads),
            q: vec![0.0; max_q * c],
            k: vec![0.0; max_k.max(max_q) * c],
            out: vec![0.0; max_q * c],
            scratch: AttnScratch::default(),
        }
    }

    /// `x[batch·nq, C] += MHA(...)` over `batch` independent sequences (keys `[batch·nk, C]`).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        &mut self,
        batch: usize,
        nq: usize,
        nk: usize,
        x: &mut [f32],
        query_pos: Option<&[f32]>,
        keys: Keys<'_>,
        mask: AttnMask<'_>,
    ) {
        let c = self.mha.embed_dims();
        let (mq, mk) = (batch * nq, batch * nk);
        let q = &mut self.q[..mq * c];
        match query_pos {
            Some(p) => q
                .iter_mut()
                .zip(x.iter().zip(p))
                .for_each(|(o, (a, b))| *o = a + b),
            None => q.copy_from_slice(&x[..mq * c]),
        }
        let out = &mut self.out[..mq * c];
        match keys {
            Keys::SelfAttn => {
                self.mha.forward_batched(
                    batch,
                    nq,
                    nq,
                    q,
                    q,
                    &x[..mq * c],
                    mask,
                    out,
                    &mut self.scratch,
                );
            }
            Keys::Cross {
                key,
                key_pos,
                value,
            } => {
                let k: &[f32] = match key_pos {
                    Some(p) => {
                        let kb = &mut self.k[..mk * c];
                        kb.iter_mut()
                            .zip(key.iter().zip(p))
                            .for_each(|(o, (a, b))| *o = a + b);
                        kb
                    }
                    None => &key[..mk * c],
                };
                self.mha
                    .forward_batched(batch, nq, nk, q, k, value, mask, out, &mut self.scratch);
            }
        }
        x[..mq * c]
            .iter_mut()
            .zip(out.iter())
            .for_each(|(a, b)| *a += b);
    }
}
