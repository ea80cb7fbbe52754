//! mmcv `AsymmetricFFN`: `x = LN(x); y = L2(ReLU(L1 x)) + identity_fc(x)`.
//!
//! Keys: `pre_norm.{weight,bias} [in]`, `layers.0.0.{weight,bias}` (in→ff),
//! `layers.1.{weight,bias}` (ff→out), `identity_fc.{weight,bias}` (in→out). The identity path
//! takes the *normed* x.
//!
//! Official quirk (`official:projects_sp/mmdet3d_plugin/models/blocks.py AsymmetricFFN.__init__`,
//! as in SparseDrive): the test for `in == out` reads the loop variable `in_channels` after the
//! layer loop has overwritten it with `feedforward_channels`, so the skip path is a learned
//! `identity_fc` Linear for every FFN of the released model, also when `in == out` (the twelve
//! 256-wide FFNs of the planning heads). [`AsymmetricFfn::load`] therefore always loads it;
//! [`AsymmetricFfn::new`] still accepts `None` (an identity skip) when the widths are equal.

use crate::activation::Activation;
use crate::linear::Linear;
use crate::norm::LayerNorm;
use crate::parallel;
use crate::precision::Precision;
use crate::seq::ensure;
use crate::weights::Vb;

/// The asymmetric FFN used after deformable aggregation (512→1024→256 in the spec).
#[derive(Clone, Debug)]
pub struct AsymmetricFfn {
    pre_norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    identity_fc: Option<Linear>,
}

/// Reusable buffers for [`AsymmetricFfn::forward`] (grown on demand, never shrunk).
#[derive(Clone, Debug, Default)]
pub struct FfnScratch {
    normed: Vec<f32>,
    hidden: Vec<f32>,
}

impl AsymmetricFfn {
    /// From modules in hand; `identity_fc` may be `None` (identity skip) only when in = out.
    ///
    /// # Panics
    /// If widths are inconsistent.
    pub fn new(pre_norm: LayerNorm, fc1: Linear, fc2: Linear, identity_fc: Option<Linear>) -> Self {
        assert_eq!(
            pre_norm.dim(),
            fc1.in_dim(),
            "FFN: pre_norm width != fc1 input"
        );
        assert_eq!(fc1.out_dim(), fc2.in_dim(), "FFN: fc1 output != fc2 input");
        match &identity_fc {
            Some(id) => assert!(
                id.in_dim() == fc1.in_dim() && id.out_dim() == fc2.out_dim(),
                "FFN: identity_fc shape"
            ),
            None => assert_eq!(
                fc1.in_dim(),
                fc2.out_dim(),
                "FFN: identity_fc required when in != out"
            ),
        }
        Self {
            pre_norm,
            fc1,
            fc2,
            identity_fc,
        }
    }

    /// Loads the keys listed in the module docs relative to `vb`.
    pub fn load(vb: &Vb, in_dim: usize, ff_dim: usize, out_dim: usize) -> Self {
        let pre_norm = LayerNorm::load(&vb.pp("pre_norm"), in_dim);
        let fc1 = Linear::load(&vb.pp("layers").pp(0).pp(0), in_dim, ff_dim, true);
        let fc2 = Linear::load(&vb.pp("layers").pp(1), ff_dim, out_dim, true);
        let identity_fc = Linear::load(&vb.pp("identity_fc"), in_dim, out_dim, true);
        Self::new(pre_norm, fc1, fc2, Some(identity_fc))
    }

    /// Runs the three linears at `precision` ([`Linear::with_precision`]: bf16 inputs and
    /// weights, fp32 sums); the LayerNorm, the ReLU and the sums stay fp32.
    pub fn with_precision(mut self, precision: Precision) -> Self {
        self.fc1 = self.fc1.with_precision(precision);
        self.fc2 = self.fc2.with_precision(precision);
        self.identity_fc = self.identity_fc.map(|l| l.with_precision(precision));
        self
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.fc1.in_dim()
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.fc2.out_dim()
    }

    /// `out[n, out] = FFN(x[n, in])`. Allocates only while `scratch` grows.
    ///
    /// Rows are independent, so with enough of them each pool thread runs the whole FFN (norm,
    /// both linears, the skip) on its own block of rows: one fork-join instead of one per
    /// product, and a block's hidden rows stay in its core's cache.
    ///
    /// # Panics
    /// If buffers are shorter than `n` rows.
    pub fn forward(&self, x: &[f32], n: usize, out: &mut [f32], scratch: &mut FfnScratch) {
        let (i, f, o) = (self.in_dim(), self.fc1.out_dim(), self.out_dim());
        assert!(
            x.len() >= n * i && out.len() >= n * o,
            "FFN: buffers shorter than {n} rows"
        );
        let bufs = [
            (ensure(&mut scratch.normed, n * i), i),
            (ensure(&mut scratch.hidden, n * f), f),
            (out, o),
        ];
        parallel::for_each_row_block_mut(
            n,
            parallel::MIN_BLOCK_ROWS,
            bufs,
            &|r0, r1, [nb, hb, ob]| self.rows(&x[r0 * i..r1 * i], nb, hb, ob, r1 - r0),
        );
    }

    /// The FFN on `n` rows, on this thread's share of the pool (all of it outside a task).
    fn rows(&self, x: &[f32], normed: &mut [f32], hidden: &mut [f32], out: &mut [f32], n: usize) {
        let o = self.out_dim();
        self.pre_norm.forward(x, n, normed);
        self.fc1.forward_act(normed, n, hidden, Activation::Relu);
        self.fc2.forward(hidden, n, out);
        match &self.identity_fc {
            Some(id) => id.forward_add(normed, n, out),
            None => out[..n * o]
                .iter_mut()
                .zip(normed.iter())
                .for_each(|(y, v)| *y += v),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{assert_close, randn};
    use crate::weights::WeightSource;

    #[test]
    fn matches_composed_reference_and_keys() {
        let src = WeightSource::generator(4);
        let ffn = AsymmetricFfn::load(&src.root().pp("layers.7"), 24, 40, 16);
        let names: Vec<String> = src.resolved_tensors().into_iter().map(|t| t.0).collect();
        for k in [
            "pre_norm.weight",
            "layers.0.0.weight",
            "layers.1.bias",
            "identity_fc.weight",
        ] {
            assert!(names.contains(&format!("layers.7.{k}")), "missing {k}");
        }
        // 3 rows: one block; 601 rows: a block of rows per pool thread (uneven last block).
        for n in [3, 601] {
            let x = randn(n * 24, 1);
            let mut out = vec![f32::NAN; n * 16];
            ffn.forward(&x, n, &mut out, &mut FfnScratch::default());
            let mut nx = vec![0.0; n * 24];
            ffn.pre_norm.forward_reference(&x, n, &mut nx);
            let mut h = vec![0.0; n * 40];
            ffn.fc1.forward_reference(&nx, n, &mut h);
            h.iter_mut().for_each(|v| *v = v.max(0.0));
            let mut y = vec![0.0; n * 16];
            ffn.fc2.forward_reference(&h, n, &mut y);
            let mut id = vec![0.0; n * 16];
            ffn.identity_fc
                .as_ref()
                .unwrap()
                .forward_reference(&nx, n, &mut id);
            let want: Vec<f32> = y.iter().zip(&id).map(|(a, b)| a + b).collect();
            assert_close(&out, &want, 1e-4);
        }
    }
}
