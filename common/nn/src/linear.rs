//! `Linear`: `y = x Wᵀ + b` (PyTorch `nn.Linear`), keys `weight [out, in]`, `bias [out]`.

use crate::matmul::matmul_xwt;
use crate::weights::{Init, Tensor, Vb};

/// A fully connected layer with torch's layout: `weight [out, in]`, optional `bias [out]`.
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    in_dim: usize,
    out_dim: usize,
}

impl Linear {
    /// From tensors in hand. `weight` must be 2-D `[out, in]`; `bias`, if any, `[out]`.
    ///
    /// # Panics
    /// If the shapes are inconsistent (a programming error; loaded tensors always match).
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        assert_eq!(
            weight.shape.len(),
            2,
            "Linear weight must be [out, in], got {:?}",
            weight.shape
        );
        let (out_dim, in_dim) = (weight.shape[0], weight.shape[1]);
        if let Some(b) = &bias {
            assert_eq!(
                b.shape,
                [out_dim],
                "Linear bias must be [{out_dim}], got {:?}",
                b.shape
            );
        }
        Self {
            weight,
            bias,
            in_dim,
            out_dim,
        }
    }

    /// Loads `weight [out, in]` (and `bias [out]` if `bias`) relative to `vb`, with torch's
    /// default init `U(±1/sqrt(in))` for the generator.
    pub fn load(vb: &Vb, in_dim: usize, out_dim: usize, bias: bool) -> Self {
        let w = vb.get(&[out_dim, in_dim], "weight", Init::linear(in_dim));
        let b = bias.then(|| vb.get(&[out_dim], "bias", Init::linear(in_dim)));
        Self::new(w, b)
    }

    /// Input features.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Output features.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// The weight `[out, in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias `[out]`, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// `out[n, out_dim] = x[n, in_dim] · Wᵀ + b`. Allocates nothing.
    ///
    /// # Panics
    /// If `x` or `out` is shorter than `n` rows.
    pub fn forward(&self, x: &[f32], n: usize, out: &mut [f32]) {
        self.forward_impl(x, n, out, false);
    }

    /// `out[n, out_dim] += x · Wᵀ + b` (fused residual add). Allocates nothing.
    ///
    /// # Panics
    /// If `x` or `out` is shorter than `n` rows.
    pub fn forward_add(&self, x: &[f32], n: usize, out: &mut [f32]) {
        self.forward_impl(x, n, out, true);
    }

    fn forward_impl(&self, x: &[f32], n: usize, out: &mut [f32], accumulate: bool) {
        let (k, m) = (self.in_dim, self.out_dim);
        assert!(
            x.len() >= n * k,
            "Linear: input has {} values, needs {n}x{k}",
            x.len()
        );
        assert!(
            out.len() >= n * m,
            "Linear: output has {} values, needs {n}x{m}",
            out.len()
        );
        let out = &mut out[..n * m];
        match (&self.bias, accumulate) {
            (Some(b), false) => {
                for row in out.chunks_exact_mut(m) {
                    row.copy_from_slice(&b.data);
                }
                matmul_xwt(out, x, &self.weight.data, n, k, m, true);
            }
            (Some(b), true) => {
                for row in out.chunks_exact_mut(m) {
                    row.iter_mut().zip(b.data.iter()).for_each(|(o, b)| *o += b);
                }
                matmul_xwt(out, x, &self.weight.data, n, k, m, true);
            }
            (None, acc) => matmul_xwt(out, x, &self.weight.data, n, k, m, acc),
        }
    }

    /// Naive reference twin of [`Linear::forward`].
    pub fn forward_reference(&self, x: &[f32], n: usize, out: &mut [f32]) {
        let (k, m) = (self.in_dim, self.out_dim);
        for i in 0..n {
            for j in 0..m {
                let mut s = self.bias.as_ref().map_or(0.0, |b| f64::from(b.data[j]));
                for t in 0..k {
                    s += f64::from(x[i * k + t]) * f64::from(self.weight.data[j * k + t]);
                }
                out[i * m + j] = s as f32;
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
        let src = WeightSource::generator(7);
        let lin = Linear::load(&src.root().pp("fc"), 40, 24, true);
        let x = randn(5 * 40, 3);
        let mut a = vec![0.0; 5 * 24];
        let mut b = vec![0.0; 5 * 24];
        lin.forward(&x, 5, &mut a);
        lin.forward_reference(&x, 5, &mut b);
        assert_close(&a, &b, 1e-5);
        let mut c = b.clone();
        lin.forward_add(&x, 5, &mut c);
        let b2: Vec<f32> = b.iter().map(|v| 2.0 * v).collect();
        assert_close(&c, &b2, 1e-5);

        let w = Tensor::new(&[2, 2], vec![1., 2., 3., 4.]).unwrap();
        let bias = Tensor::new(&[2], vec![0.5, -1.]).unwrap();
        let lin = Linear::new(w, Some(bias));
        let mut o = [0.0; 2];
        lin.forward(&[1., 1.], 1, &mut o);
        assert_eq!(o, [3.5, 6.0]);
    }
}
