//! `LayerNorm` over the last dim (torch semantics: biased variance, eps inside the sqrt;
//! statistics accumulated in f64).

use crate::simd::wide_twin;
use crate::weights::{Init, Tensor, Vb};

/// Default LayerNorm/BatchNorm epsilon (torch / mmdet).
pub const NORM_EPS: f32 = 1e-5;

/// LayerNorm over rows of `dim` values; keys `weight [dim]`, `bias [dim]`.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl LayerNorm {
    /// From tensors in hand (`weight` and `bias` both `[dim]`).
    ///
    /// # Panics
    /// If the shapes differ or are not 1-D.
    pub fn new(weight: Tensor, bias: Tensor, eps: f32) -> Self {
        assert_eq!(weight.shape.len(), 1, "LayerNorm weight must be 1-D");
        assert_eq!(
            weight.shape, bias.shape,
            "LayerNorm weight/bias shapes differ"
        );
        Self { weight, bias, eps }
    }

    /// Loads `weight`/`bias` `[dim]` relative to `vb` (eps 1e-5). Generator init: gain
    /// N(1, 0.1), bias N(0, 0.1), so generated models exercise the affine part.
    pub fn load(vb: &Vb, dim: usize) -> Self {
        let w = vb.get(
            &[dim],
            "weight",
            Init::Normal {
                mean: 1.0,
                std: 0.1,
            },
        );
        let b = vb.get(
            &[dim],
            "bias",
            Init::Normal {
                mean: 0.0,
                std: 0.1,
            },
        );
        Self::new(w, b, NORM_EPS)
    }

    /// Normalised dim.
    pub fn dim(&self) -> usize {
        self.weight.shape[0]
    }

    /// `out[n, dim] = LN(x[n, dim])`. Allocates nothing.
    ///
    /// # Panics
    /// If `x` or `out` is shorter than `n` rows.
    pub fn forward(&self, x: &[f32], n: usize, out: &mut [f32]) {
        let d = self.dim();
        assert!(
            x.len() >= n * d && out.len() >= n * d,
            "LayerNorm: buffers shorter than {n}x{d}"
        );
        for (xr, orow) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)).take(n) {
            orow.copy_from_slice(xr);
        }
        self.forward_inplace(out, n);
    }

    /// `x = LN(x)` in place over `n` rows. Allocates nothing.
    ///
    /// # Panics
    /// If `x` is shorter than `n` rows.
    pub fn forward_inplace(&self, x: &mut [f32], n: usize) {
        let d = self.dim();
        assert!(x.len() >= n * d, "LayerNorm: buffer shorter than {n}x{d}");
        if d > 0 {
            norm_rows(
                &mut x[..n * d],
                &self.weight.data,
                &self.bias.data,
                self.eps,
            );
        }
    }

    /// Reference twin (f64 statistics).
    pub fn forward_reference(&self, x: &[f32], n: usize, out: &mut [f32]) {
        let d = self.dim();
        for i in 0..n {
            let r = &x[i * d..(i + 1) * d];
            let mean = r.iter().map(|&v| f64::from(v)).sum::<f64>() / d as f64;
            let var = r
                .iter()
                .map(|&v| (f64::from(v) - mean).powi(2))
                .sum::<f64>()
                / d as f64;
            for j in 0..d {
                let y = (f64::from(r[j]) - mean) / (var + f64::from(self.eps)).sqrt();
                out[i * d + j] =
                    (y * f64::from(self.weight.data[j]) + f64::from(self.bias.data[j])) as f32;
            }
        }
    }
}

/// f64 lanes of [`norm_rows_body`]'s partial sums: independent accumulators that LLVM keeps in
/// vector registers (two AVX-512 registers, eight SSE2 ones).
const LANES: usize = 16;

/// Sum of `f(v)` over `row` in f64, accumulated in [`LANES`] independent partial sums.
#[inline(always)]
fn lane_sum(row: &[f32], f: impl Fn(f64) -> f64) -> f64 {
    let (chunks, tail) = row.as_chunks::<LANES>();
    let mut acc = [0.0f64; LANES];
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(f64::from(v));
        }
    }
    // Pairwise down to one lane (vector adds, not a chain of sixteen dependent ones).
    let mut width = LANES;
    while width > 1 {
        width /= 2;
        for i in 0..width {
            acc[i] += acc[i + width];
        }
    }
    acc[0] + tail.iter().map(|&v| f(f64::from(v))).sum::<f64>()
}

/// The loop of [`norm_rows`] over rows of `gamma.len()` values: per row the mean and the
/// biased variance accumulated in f64 (two passes), `(x − mean)·rstd` in f64 rounded once to
/// f32, then the affine part in f32. Summing 256–1024 f32 values one by one in f32 drifts a
/// few ulp per statistic (torch's CPU kernel uses a cascaded Welford); in the longitudinal
/// head's refine loop that drift alone made Rust 2.5× further from float64 than torch
/// (`docs/parity-and-benchmarks.md` §2). The f64 sums run in [`LANES`] partial sums (an order
/// that changes a statistic by ~1e-16 relative, far below its f32 rounding).
#[inline(always)]
fn norm_rows_body(x: &mut [f32], gamma: &[f32], beta: &[f32], eps: f32) {
    let d = gamma.len();
    for row in x.chunks_exact_mut(d) {
        let mean = lane_sum(row, |v| v) / d as f64;
        let var = lane_sum(row, |v| (v - mean) * (v - mean)) / d as f64;
        let inv = 1.0 / (var + f64::from(eps)).sqrt();
        for ((v, g), b) in row.iter_mut().zip(gamma).zip(beta) {
            *v = ((f64::from(*v) - mean) * inv) as f32 * g + b;
        }
    }
}

wide_twin! {
    /// LayerNorm in place over the rows of `x` (`gamma.len()` values each; `gamma` non-empty):
    /// [`norm_rows_body`], compiled for AVX-512 or AVX2 + FMA where the CPU has them.
    fn norm_rows(x: &mut [f32], gamma: &[f32], beta: &[f32], eps: f32) = norm_rows_body;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{assert_close, randn};
    use crate::weights::WeightSource;

    #[test]
    fn matches_reference_and_hand_value() {
        let ln = LayerNorm::load(&WeightSource::generator(1).root(), 64);
        let x: Vec<f32> = randn(3 * 64, 9).iter().map(|v| v * 5.0 + 3.0).collect();
        let (mut a, mut b) = (vec![0.0; 192], vec![0.0; 192]);
        ln.forward(&x, 3, &mut a);
        ln.forward_reference(&x, 3, &mut b);
        assert_close(&a, &b, 1e-5);
        let mut c = x.clone();
        ln.forward_inplace(&mut c, 3);
        assert_eq!(a, c);

        let one = |d| Tensor::new(&[2], d).unwrap();
        let ln = LayerNorm::new(one(vec![1.0, 1.0]), one(vec![0.0, 0.0]), 0.0);
        let mut o = [0.0; 2];
        ln.forward(&[1.0, 3.0], 1, &mut o);
        assert_close(&o, &[-1.0, 1.0], 1e-6);
    }

    #[test]
    fn lane_sums_match_the_reference_and_both_builds_agree() {
        // Widths with and without a tail after the 16-lane chunks, and shorter than a chunk.
        for d in [256, 257, 1024, 7] {
            let ln = LayerNorm::load(&WeightSource::generator(2).root(), d);
            let x: Vec<f32> = randn(5 * d, 4).iter().map(|v| v * 3.0 - 1.0).collect();
            let (mut a, mut r) = (x.clone(), vec![0.0; 5 * d]);
            ln.forward_inplace(&mut a, 5);
            ln.forward_reference(&x, 5, &mut r);
            assert_close(&a, &r, 1e-6);
            let mut base = x.clone();
            norm_rows_body(&mut base, &ln.weight.data, &ln.bias.data, ln.eps);
            assert!(
                a.iter().zip(&base).all(|(p, q)| p.to_bits() == q.to_bits()),
                "d = {d}"
            );
        }
    }
}
