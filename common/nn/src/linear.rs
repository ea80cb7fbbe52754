//! `Linear`: `y = x Wᵀ + b` (PyTorch `nn.Linear`), keys `weight [out, in]`, `bias [out]`.
//!
//! In bf16 mode ([`Linear::with_precision`]) the weight is rounded to bf16 once and every call
//! rounds its input to bf16 and sums in fp32: on AMX tiles where the CPU has them
//! ([`crate::linear_bf16`]), elsewhere (AVX512-BF16 without AMX, aarch64) on the fp32 GEMM with
//! the input rounded into a per-thread buffer (the portable path, and the AMX kernel's twin).

use std::cell::RefCell;

use crate::activation::Activation;
use crate::linear_bf16::{self, PackedLinearBf16};
use crate::matmul::{Epilogue, matmul_xwt_epilogue};
use crate::parallel;
use crate::precision::{Bf16Kernel, Precision, bf16_kernel, round_bf16};
use crate::weights::{Init, Tensor, Vb};

/// Multiply-adds from which a bf16 call runs on the pool's threads (below: inline).
const PAR_WORK: usize = 1 << 20;

thread_local! {
    /// The portable bf16 path's rounded input (grown on first use, then reused).
    static ROUNDED: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// A fully connected layer with torch's layout: `weight [out, in]`, optional `bias [out]`.
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    in_dim: usize,
    out_dim: usize,
    /// bf16 mode: `weight` holds the bf16-rounded weight and inputs are rounded per call.
    bf16: bool,
    /// The weight as AMX tiles (bf16 mode on a CPU with AMX only).
    packed_bf16: Option<PackedLinearBf16>,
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
            bf16: false,
            packed_bf16: None,
        }
    }

    /// Runs this layer at `precision`. `Bf16` rounds the weight to bf16 once, here, and each
    /// call rounds its input to bf16 and accumulates in fp32 (AMX tiles where available; see
    /// the module docs); the bias stays fp32. Where the CPU has no bf16 kernel at all (x86-64
    /// without AVX512-BF16) the layer stays fp32, as [`crate::precision::resolve`] reports.
    /// `Fp32` after `Bf16` does not restore the rounded weight.
    pub fn with_precision(self, precision: Precision) -> Self {
        match (precision, bf16_kernel()) {
            (Precision::Bf16, Some(kernel)) => self.with_bf16_kernel(kernel),
            _ => self,
        }
    }

    /// bf16 on a given kernel (tests run the portable one on x86 as the AMX kernel's twin).
    pub(crate) fn with_bf16_kernel(mut self, kernel: Bf16Kernel) -> Self {
        // rounding is idempotent: a second call only re-picks the kernel
        let rounded: Vec<f32> = self.weight.data.iter().map(|w| round_bf16(*w)).collect();
        self.weight.data = rounded.into();
        self.bf16 = true;
        self.packed_bf16 = (kernel == Bf16Kernel::Amx)
            .then(|| PackedLinearBf16::new(&self.weight.data, self.out_dim, self.in_dim));
        self
    }

    /// The precision this layer runs at.
    pub fn precision(&self) -> Precision {
        if self.bf16 {
            Precision::Bf16
        } else {
            Precision::Fp32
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

    /// `out[n, out_dim] = x[n, in_dim] · Wᵀ + b`. Allocates nothing (in bf16 mode, after a
    /// per-thread buffer has grown to the largest input on its first calls).
    ///
    /// # Panics
    /// If `x` or `out` is shorter than `n` rows.
    pub fn forward(&self, x: &[f32], n: usize, out: &mut [f32]) {
        self.forward_impl(x, n, out, false, Activation::Identity);
    }

    /// `out[n, out_dim] = act(x · Wᵀ + b)`: the activation fused into the product (each task
    /// applies it to its block of `out` while it is in cache). Allocates as
    /// [`Linear::forward`].
    ///
    /// # Panics
    /// If `x` or `out` is shorter than `n` rows.
    pub fn forward_act(&self, x: &[f32], n: usize, out: &mut [f32], act: Activation) {
        self.forward_impl(x, n, out, false, act);
    }

    /// `out[n, out_dim] += x · Wᵀ + b` (fused residual add). Allocates as [`Linear::forward`].
    ///
    /// # Panics
    /// If `x` or `out` is shorter than `n` rows.
    pub fn forward_add(&self, x: &[f32], n: usize, out: &mut [f32]) {
        self.forward_impl(x, n, out, true, Activation::Identity);
    }

    fn forward_impl(
        &self,
        x: &[f32],
        n: usize,
        out: &mut [f32],
        accumulate: bool,
        act: Activation,
    ) {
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
        let ep = Epilogue {
            bias: self.bias.as_ref().map(|b| &b.data[..]),
            act,
        };
        if let Some(packed) = &self.packed_bf16 {
            let threads = parallel::threads_for(n * k * m, PAR_WORK);
            linear_bf16::forward(packed, x, n, out, ep, accumulate, threads);
            return;
        }
        if self.bf16 {
            ROUNDED.with(|buf| {
                let mut buf = buf.borrow_mut();
                if buf.len() < n * k {
                    buf.resize(n * k, 0.0);
                }
                let rounded = &mut buf[..n * k];
                rounded
                    .iter_mut()
                    .zip(&x[..n * k])
                    .for_each(|(r, v)| *r = round_bf16(*v));
                matmul_xwt_epilogue(out, rounded, &self.weight.data, [n, k, m], accumulate, ep);
            });
            return;
        }
        matmul_xwt_epilogue(out, x, &self.weight.data, [n, k, m], accumulate, ep);
    }

    /// Naive reference twin of [`Linear::forward`] (f64 sums). In bf16 mode the weight is the
    /// rounded one and the input is rounded as it is read: the exact bf16 products.
    pub fn forward_reference(&self, x: &[f32], n: usize, out: &mut [f32]) {
        let (k, m) = (self.in_dim, self.out_dim);
        let read: fn(f32) -> f32 = if self.bf16 { round_bf16 } else { |v| v };
        for i in 0..n {
            for j in 0..m {
                let mut s = self.bias.as_ref().map_or(0.0, |b| f64::from(b.data[j]));
                for t in 0..k {
                    s += f64::from(read(x[i * k + t])) * f64::from(self.weight.data[j * k + t]);
                }
                out[i * m + j] = s as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{assert_close, randn, rel_l2};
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
        // the fused activations, below and above the parallel threshold
        for rows in [5, 700] {
            let lin = Linear::load(&src.root().pp("big"), 40, 64, true);
            let x = randn(rows * 40, 4);
            let mut plain = vec![0.0; rows * 64];
            lin.forward_reference(&x, rows, &mut plain);
            for act in [Activation::Identity, Activation::Relu, Activation::Gelu] {
                let mut got = vec![f32::NAN; rows * 64];
                lin.forward_act(&x, rows, &mut got, act);
                let want: Vec<f32> = plain.iter().map(|&v| act.reference(v)).collect();
                assert_close(&got, &want, 1e-5);
            }
        }

        let w = Tensor::new(&[2, 2], vec![1., 2., 3., 4.]).unwrap();
        let bias = Tensor::new(&[2], vec![0.5, -1.]).unwrap();
        let lin = Linear::new(w, Some(bias));
        let mut o = [0.0; 2];
        lin.forward(&[1., 1.], 1, &mut o);
        assert_eq!(o, [3.5, 6.0]);
    }

    #[test]
    fn bf16_matches_the_bf16_reference_and_stays_near_fp32() {
        let src = WeightSource::generator(9);
        if bf16_kernel().is_none() {
            eprintln!("bf16 linear: this CPU has no bf16 kernel; the layers stay fp32 (checked)");
        }
        // rows below, at and past one 32-row block and tile; odd and deep inputs; feature
        // counts below one tile, between tiles and of several column blocks; with and without
        // a bias
        for (t, &(rows, k, n, bias)) in [
            (1, 8, 5, true),
            (17, 45, 40, true),
            (37, 256, 70, false),
            (100, 1030, 33, true),
            (480, 256, 1024, true),
        ]
        .iter()
        .enumerate()
        {
            let fp32 = Linear::load(&src.root().pp(t), k, n, bias);
            let lin = fp32.clone().with_precision(Precision::Bf16);
            assert_eq!(lin.precision(), crate::precision::resolve(Precision::Bf16));
            assert_eq!(
                lin.packed_bf16.is_some(),
                bf16_kernel() == Some(Bf16Kernel::Amx)
            );
            let portable = fp32.clone().with_bf16_kernel(Bf16Kernel::Portable);
            let x = randn(rows * k, 20 + t as u64);
            let mut a = vec![0.0; rows * n];
            let mut b = vec![0.0; rows * n];
            portable.forward(&x, rows, &mut a);
            portable.forward_reference(&x, rows, &mut b);
            assert_close(&a, &b, 1e-4);
            let mut out = vec![f32::NAN; rows * n];
            lin.forward(&x, rows, &mut out);
            let mut twin = vec![0.0; rows * n];
            lin.forward_reference(&x, rows, &mut twin);
            assert_close(&out, &twin, 1e-4);
            let mut acc = twin.clone();
            lin.forward_add(&x, rows, &mut acc);
            let doubled: Vec<f32> = twin.iter().map(|v| 2.0 * v).collect();
            assert_close(&acc, &doubled, 1e-4);
            // the fused activations, on the AMX store and on the portable path, each against
            // its own layer's reference (`lin` is fp32 where the CPU has no bf16 kernel)
            for act in [Activation::Relu, Activation::Gelu] {
                for (layer, reference) in [(&lin, &twin), (&portable, &b)] {
                    let want: Vec<f32> = reference.iter().map(|&v| act.reference(v)).collect();
                    let mut got = vec![f32::NAN; rows * n];
                    layer.forward_act(&x, rows, &mut got, act);
                    assert_close(&got, &want, 1e-4);
                }
            }
            let mut exact = vec![0.0; rows * n];
            fp32.forward_reference(&x, rows, &mut exact);
            let err = rel_l2(&out, &exact);
            eprintln!("bf16 linear case {t}: rel. L2 error vs fp32 {err:.2e}");
            if lin.precision() == Precision::Bf16 {
                assert!(err > 0.0 && err < 8e-3, "case {t}: bf16 rel. error {err}");
            } else {
                let mut plain = vec![0.0; rows * n];
                fp32.forward(&x, rows, &mut plain);
                assert_eq!(out, plain);
            }
        }
    }
}
