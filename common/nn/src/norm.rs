//! `LayerNorm` over the last dim (torch semantics: biased variance, eps inside the sqrt;
//! statistics accumulated in f64).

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
            self.norm_row(orow);
        }
    }

    /// `x = LN(x)` in place over `n` rows. Allocates nothing.
    ///
    /// # Panics
    /// If `x` is shorter than `n` rows.
    pub fn forward_inplace(&self, x: &mut [f32], n: usize) {
        let d = self.dim();
        assert!(x.len() >= n * d, "LayerNorm: buffer shorter than {n}x{d}");
        for row in x.chunks_exact_mut(d).take(n) {
            self.norm_row(row);
        }
    }

    /// One row: mean and biased variance accumulated in f64 (two passes), `(x − mean)·rstd` in
    /// f64, rounded once to f32, then the affine part in f32. Summing 256–1024 f32 values one by
    /// one drifts a few ulp per statistic (torch's CPU kernel uses a cascaded Welford); in the
    /// longitudinal head's refine loop that drift alone made Rust 2.5× further from float64
    /// than torch (`docs/parity-and-benchmarks.md` §2).
    fn norm_row(&self, row: &mut [f32]) {
        let d = row.len() as f64;
        let mean = row.iter().map(|&v| f64::from(v)).sum::<f64>() / d;
        let var = row
            .iter()
            .map(|&v| {
                let c = f64::from(v) - mean;
                c * c
            })
            .sum::<f64>()
            / d;
        let inv = 1.0 / (var + f64::from(self.eps)).sqrt();
        for ((v, g), b) in row
            .iter_mut()
            .zip(self.weight.data.iter())
            .zip(self.bias.data.iter())
        {
            *v = ((f64::from(*v) - mean) * inv) as f32 * g + b;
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
}
