//! Thin, allocation-free wrappers over faer's fp32 matmul for row-major slices.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// Below this many multiply-adds a product runs single-threaded (thread fan-out costs more).
const PAR_THRESHOLD: usize = 1 << 20;

fn par_for(m: usize, n: usize, k: usize) -> Par {
    if m.saturating_mul(n).saturating_mul(k) >= PAR_THRESHOLD && rayon::current_num_threads() > 1 {
        Par::rayon(0)
    } else {
        Par::Seq
    }
}

/// Clears the upper halves of the AVX registers (`vzeroupper`) after a faer kernel.
///
/// faer's SIMD kernels can return with dirty upper YMM/ZMM state; every legacy-SSE instruction
/// executed afterwards (libm `expf`, all non-AVX code in this and other crates) then pays a
/// state-transition penalty — measured at ~60× on `f32::exp` loops. Call after every direct
/// faer call (in each rayon task that made one).
#[inline]
pub(crate) fn clear_upper_simd_state() {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx")]
        fn zeroupper() {
            std::arch::x86_64::_mm256_zeroupper();
        }
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: AVX support was just detected at run time.
            unsafe { zeroupper() }
        }
    }
}

/// [`clear_upper_simd_state`] on this thread and, after a parallel product, on every rayon
/// worker (the workers ran faer kernels too).
fn after_faer(par: Par) {
    if matches!(par, Par::Rayon(_)) {
        rayon::broadcast(|_| clear_upper_simd_state());
    }
    clear_upper_simd_state();
}

fn check(out: usize, a: usize, b: usize, m: usize, k: usize, n: usize) {
    assert!(a >= m * k, "matmul: lhs has {a} values, needs {m}x{k}");
    assert!(b >= k * n, "matmul: rhs has {b} values, needs {k}x{n}");
    assert!(out >= m * n, "matmul: out has {out} values, needs {m}x{n}");
}

/// `out[m,n] (=|+=) x[m,k] · w[n,k]ᵀ` — the Linear layout (weight rows are output features).
///
/// `accumulate` adds into `out` instead of overwriting it. Allocates nothing.
///
/// # Panics
/// If a slice is shorter than its stated dims.
pub fn matmul_xwt(
    out: &mut [f32],
    x: &[f32],
    w: &[f32],
    m: usize,
    k: usize,
    n: usize,
    accumulate: bool,
) {
    check(out.len(), x.len(), w.len(), m, k, n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            out[..m * n].fill(0.0);
        }
        return;
    }
    let dst = MatMut::from_row_major_slice_mut(&mut out[..m * n], m, n);
    let lhs = MatRef::from_row_major_slice(&x[..m * k], m, k);
    let rhs = MatRef::from_row_major_slice(&w[..n * k], n, k).transpose();
    let beta = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    let par = par_for(m, n, k);
    matmul(dst, beta, lhs, rhs, 1.0f32, par);
    after_faer(par);
}

/// `out[m,n] (=|+=) a[m,k] · b[k,n]` for row-major operands. Allocates nothing.
///
/// # Panics
/// If a slice is shorter than its stated dims.
pub fn matmul_nn(
    out: &mut [f32],
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    accumulate: bool,
) {
    check(out.len(), a.len(), b.len(), m, k, n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            out[..m * n].fill(0.0);
        }
        return;
    }
    let dst = MatMut::from_row_major_slice_mut(&mut out[..m * n], m, n);
    let lhs = MatRef::from_row_major_slice(&a[..m * k], m, k);
    let rhs = MatRef::from_row_major_slice(&b[..k * n], k, n);
    let beta = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    let par = par_for(m, n, k);
    matmul(dst, beta, lhs, rhs, 1.0f32, par);
    after_faer(par);
}

/// Naive reference for [`matmul_xwt`] (f64 accumulation), kept for tests and parity checks.
pub fn matmul_xwt_reference(out: &mut [f32], x: &[f32], w: &[f32], m: usize, k: usize, n: usize) {
    for i in 0..m {
        for j in 0..n {
            let mut s = 0.0f64;
            for t in 0..k {
                s += f64::from(x[i * k + t]) * f64::from(w[j * k + t]);
            }
            out[i * n + j] = s as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{assert_close, randn};

    #[test]
    fn xwt_matches_reference() {
        for &(m, k, n) in &[(1, 1, 1), (3, 5, 7), (17, 64, 33), (130, 257, 129)] {
            let x = randn(m * k, 1);
            let w = randn(n * k, 2);
            let mut a = vec![0.0; m * n];
            let mut b = vec![0.0; m * n];
            matmul_xwt(&mut a, &x, &w, m, k, n, false);
            matmul_xwt_reference(&mut b, &x, &w, m, k, n);
            assert_close(&a, &b, 1e-4);
            // accumulate doubles
            matmul_xwt(&mut a, &x, &w, m, k, n, true);
            let b2: Vec<f32> = b.iter().map(|v| 2.0 * v).collect();
            assert_close(&a, &b2, 1e-4);
        }
    }

    #[test]
    fn nn_hand_checked() {
        // [[1,2],[3,4]] · [[5,6],[7,8]] = [[19,22],[43,50]]
        let mut o = [0.0; 4];
        matmul_nn(&mut o, &[1., 2., 3., 4.], &[5., 6., 7., 8.], 2, 2, 2, false);
        assert_eq!(o, [19., 22., 43., 50.]);
    }
}
