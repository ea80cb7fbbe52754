//! The official `BlockAR` (`longitudinal_planning/motion_blocks.py BlockAR` with
//! `models/attention.py CausalFlashAttention` and `models/blocks.py MLP`), the longitudinal
//! head's `mutil_step_fusion` op: a pre-LN causal transformer block over the 16 step queries
//! of one query set,
//!
//! ```text
//! x = x + c_proj(causal_attn(ln_temporal(x)))
//! x = x + mlp_1.c_proj(GELU(mlp_1.c_fc(ln_mlp_1(x))))
//! ```
//!
//! Keys (relative to `layers.{i}`): `ln_temporal.*`, `ln_mlp_1.*`, `temporal_attn.scale []`
//! (buffer), `temporal_attn.c_attn.weight [3E, E]`, `temporal_attn.c_proj.weight [E, E]` (no
//! biases: the official `bias=not bias` with `bias=True`), `mlp_1.c_fc.{weight [4E, E], bias}`,
//! `mlp_1.c_proj.{weight [E, 4E], bias}`. The attention is [`MultiheadAttention`] with the
//! causal mask: the packed `c_attn` rows are q, k, v as in torch's `split(n_embd)`. The loaded
//! `scale` replaces `1/√(E/H)`: the q rows are multiplied by `scale·√(E/H)` at load (exactly 1
//! for the released value). The official core runs in fp16 (`flash_attn_func`); this runs fp32.

use aligndrive_nn::parallel;
use aligndrive_nn::{
    Activation, AttnMask, AttnScratch, Init, LayerNorm, Linear, MultiheadAttention, Precision,
    Tensor, Vb,
};

/// Reusable buffers of [`BlockAr`].
#[derive(Clone, Debug, Default)]
pub struct BlockArScratch {
    normed: Vec<f32>,
    attn: Vec<f32>,
    hidden: Vec<f32>,
    mha: AttnScratch,
}

/// One `BlockAR` (see the module docs).
#[derive(Clone, Debug)]
pub struct BlockAr {
    ln_temporal: LayerNorm,
    ln_mlp: LayerNorm,
    attn: MultiheadAttention,
    fc: Linear,
    proj: Linear,
}

fn grow(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    if v.len() < n {
        v.resize(n, 0.0);
    }
    &mut v[..n]
}

impl BlockAr {
    /// Loads the keys of the module docs relative to `vb` (`…layers.{i}`); the MLP's two
    /// linears run at `precision`.
    pub fn load(vb: &Vb, e: usize, num_heads: usize, precision: Precision) -> Self {
        let ln_temporal = LayerNorm::load(&vb.pp("ln_temporal"), e);
        let ln_mlp = LayerNorm::load(&vb.pp("ln_mlp_1"), e);
        let ta = vb.pp("temporal_attn");
        let d = (e / num_heads.max(1)) as f64;
        let scale = ta.get(&[], "scale", Init::Values(vec![(1.0 / d.sqrt()) as f32]));
        let mut w = ta.get(&[3 * e, e], "c_attn.weight", Init::linear(e));
        let r = f64::from(scale.data[0]) * d.sqrt();
        if (r - 1.0).abs() > 1e-6 {
            let mut v = w.data.to_vec();
            v[..e * e]
                .iter_mut()
                .for_each(|x| *x = (f64::from(*x) * r) as f32);
            if let Some(scaled) = Tensor::new(&[3 * e, e], v) {
                w = scaled;
            }
        }
        let c_proj = ta.get(&[e, e], "c_proj.weight", Init::linear(e));
        let attn = MultiheadAttention::new(
            w,
            Tensor::zeros(&[3 * e]),
            Linear::new(c_proj, None),
            num_heads,
        );
        let mlp = vb.pp("mlp_1");
        Self {
            ln_temporal,
            ln_mlp,
            attn,
            fc: Linear::load(&mlp.pp("c_fc"), e, 4 * e, true).with_precision(precision),
            proj: Linear::load(&mlp.pp("c_proj"), 4 * e, e, true).with_precision(precision),
        }
    }

    /// In place on `batch` sequences of `steps` rows: `x [batch·steps, E]`. Allocates only
    /// while `s` grows.
    pub fn forward(&self, x: &mut [f32], batch: usize, steps: usize, s: &mut BlockArScratch) {
        let e = self.attn.embed_dims();
        let n = batch * steps;
        let normed = grow(&mut s.normed, n * e);
        self.ln_temporal.forward(x, n, normed);
        let attn = grow(&mut s.attn, n * e);
        self.attn.forward_batched(
            batch,
            steps,
            steps,
            normed,
            normed,
            normed,
            AttnMask::Causal,
            attn,
            &mut s.mha,
        );
        // The residual add and the MLP are row-independent: one block of rows per pool thread.
        let attn = &*attn;
        let bufs = [(x, e), (normed, e), (grow(&mut s.hidden, n * 4 * e), 4 * e)];
        parallel::for_each_row_block_mut(n, parallel::MIN_BLOCK_ROWS, bufs, &|r0,
                                                                              r1,
                                                                              [
            x,
            normed,
            hidden,
        ]| {
            let rows = r1 - r0;
            x.iter_mut()
                .zip(&attn[r0 * e..r1 * e])
                .for_each(|(a, b)| *a += b);
            self.ln_mlp.forward(x, rows, normed);
            self.fc.forward_act(normed, rows, hidden, Activation::Gelu);
            self.proj.forward_add(hidden, rows, x);
        });
    }

    /// Plain reference twin of [`BlockAr::forward`] (reference kernels, f64 GELU).
    pub fn forward_reference(&self, x: &mut [f32], batch: usize, steps: usize) {
        let e = self.attn.embed_dims();
        let n = batch * steps;
        let mut normed = vec![0.0; n * e];
        self.ln_temporal.forward_reference(x, n, &mut normed);
        let mut attn = vec![0.0; n * e];
        self.attn.forward_reference(
            batch,
            steps,
            steps,
            &normed,
            &normed,
            &normed,
            AttnMask::Causal,
            &mut attn,
        );
        x[..n * e].iter_mut().zip(&attn).for_each(|(a, b)| *a += b);
        self.ln_mlp.forward_reference(x, n, &mut normed);
        let mut hidden = vec![0.0; n * 4 * e];
        self.fc.forward_reference(&normed, n, &mut hidden);
        hidden
            .iter_mut()
            .for_each(|v| *v = aligndrive_nn::gelu_reference(*v));
        let mut out = vec![0.0; n * e];
        self.proj.forward_reference(&hidden, n, &mut out);
        x[..n * e].iter_mut().zip(&out).for_each(|(a, b)| *a += b);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_nn::WeightSource;

    fn randn(n: usize, seed: u64) -> Vec<f32> {
        // deterministic values in [-2, 2) without an RNG dependency
        (0..n)
            .map(|i| {
                let h = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ seed;
                ((h >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
            })
            .collect()
    }

    #[test]
    fn matches_reference_and_is_causal() {
        let src = WeightSource::generator(3);
        let b = BlockAr::load(&src.root().pp("blk"), 32, 8, Precision::Fp32);
        // 80 rows: one block; 320 rows: a block of rows per pool thread.
        for batch in [20, 5] {
            let x0 = randn(batch * 16 * 32, 1);
            let (mut a, mut r) = (x0.clone(), x0.clone());
            b.forward(&mut a, batch, 16, &mut BlockArScratch::default());
            b.forward_reference(&mut r, batch, 16);
            for (p, q) in a.iter().zip(&r) {
                assert!((p - q).abs() <= 1e-4 * q.abs().max(1.0), "{p} vs {q}");
            }
        }
        let x0 = randn(5 * 16 * 32, 1);
        let mut a = x0.clone();
        b.forward(&mut a, 5, 16, &mut BlockArScratch::default());
        // changing the last step leaves every earlier step untouched
        let mut y = x0.clone();
        y[15 * 32..16 * 32].iter_mut().for_each(|v| *v += 1.0);
        b.forward(&mut y, 5, 16, &mut BlockArScratch::default());
        assert_eq!(&y[..15 * 32], &a[..15 * 32]);
        assert_ne!(&y[15 * 32..16 * 32], &a[15 * 32..16 * 32]);
        let names: Vec<String> = src.resolved_tensors().into_iter().map(|t| t.0).collect();
        assert!(names.contains(&"blk.temporal_attn.scale".to_string()));
        assert!(!names.iter().any(|n| n.contains("c_attn.bias")));
    }
}
