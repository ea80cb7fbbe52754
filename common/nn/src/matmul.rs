//! Allocation-free fp32 matmul for row-major slices, split over the crate's persistent thread
//! pool for large products. Every fp32 product of the crate goes through `gemm_seq`: faer's
//! sequential kernel on x86_64, the crate's portable packed GEMM ([`crate::gemm_portable`])
//! elsewhere (faer's fallback kernel there allocates a packing buffer per product).

use faer::{Accum, MatMut, MatRef};

use crate::activation::Activation;
use crate::parallel::{self, SyncPtr};

/// Below this many multiply-adds a product runs single-threaded (thread fan-out costs more).
const PAR_THRESHOLD: usize = 1 << 20;

/// Tasks per thread of a split product (dynamic balancing when another process steals a core).
const TASKS_PER_THREAD: usize = 3;

/// Rows per thread from which a product is split into one block of rows per thread.
const ROWS_PER_THREAD: usize = 192;

/// Output columns from which a product with enough rows is split into row blocks.
const MIN_COLS_FOR_ROW_BLOCKS: usize = 128;

/// Narrowest slice of the split dimension one task gets.
const MIN_SPLIT: usize = 32;

/// Clears the upper halves of the AVX registers (`vzeroupper`) after a faer kernel.
///
/// faer's SIMD kernels can return with dirty upper YMM/ZMM state; every legacy-SSE instruction
/// executed afterwards (libm `expf`, all non-AVX code in this and other crates) then pays a
/// state-transition penalty — measured at ~60× on `f32::exp` loops. Call after every direct
/// faer call (in each task that made one).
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

/// `dst (=|+=) lhs · rhs` on one thread, any strides: the one entry point of every fp32 product
/// in the crate. On x86_64 faer `Par::Seq` (its x86 kernel reuses a per-thread packing buffer);
/// elsewhere [`crate::gemm_portable::gemm`] (per-thread packing buffers that only grow). Either
/// allocates nothing after a thread's first product.
pub(crate) fn gemm_seq(
    dst: MatMut<'_, f32>,
    beta: Accum,
    lhs: MatRef<'_, f32>,
    rhs: MatRef<'_, f32>,
) {
    #[cfg(target_arch = "x86_64")]
    {
        faer::linalg::matmul::matmul(dst, beta, lhs, rhs, 1.0f32, faer::Par::Seq);
        clear_upper_simd_state();
    }
    #[cfg(not(target_arch = "x86_64"))]
    crate::gemm_portable::gemm(dst, beta, lhs, rhs);
}

/// Runs one product of [`WARM_UP_SIZE`]³ on this thread so that the thread-local state of the
/// sequential kernel (faer's packing memory, allocated on a thread's first product; the portable
/// GEMM's buffers) exists before the thread's first real product, and reserves the AMX
/// linear's row buffer: a pool worker calls it when it starts, so the first product it joins
/// after a process's warm-up frames allocates nothing.
pub(crate) fn warm_up_thread() {
    crate::linear_bf16::warm_up_thread();
    let n = WARM_UP_SIZE;
    let (a, b) = (vec![0.5f32; n * n], vec![0.25f32; n * n]);
    let mut c = vec![0.0f32; n * n];
    let d = MatMut::from_row_major_slice_mut(&mut c, n, n);
    gemm_seq(
        d,
        Accum::Replace,
        MatRef::from_row_major_slice(&a, n, n),
        MatRef::from_row_major_slice(&b, n, n),
    );
}

/// Side of [`warm_up_thread`]'s product: large enough for faer's blocked kernel (not its
/// small-matrix path).
const WARM_UP_SIZE: usize = 128;

/// Splits `[0, len)` into `parts` near-equal ranges aligned to 16; returns range `i`.
pub(crate) fn split_range(len: usize, parts: usize, i: usize) -> (usize, usize) {
    let step = len.div_ceil(parts).next_multiple_of(16).max(16);
    let a = (i * step).min(len);
    (a, ((i + 1) * step).min(len))
}

/// What each task of a product does to its block of the output after the GEMM, while the
/// block is in cache: add a bias (one value per output column), then an activation.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Epilogue<'a> {
    /// `[n]` values added to every row.
    pub bias: Option<&'a [f32]>,
    /// Applied after the bias.
    pub act: Activation,
}

impl Epilogue<'_> {
    /// The plain product.
    pub const NONE: Epilogue<'static> = Epilogue {
        bias: None,
        act: Activation::Identity,
    };

    /// Applies the epilogue to columns `c0..c0 + cols` of `rows` rows at `dst` (row stride
    /// `ld`).
    ///
    /// # Safety
    /// The block lies inside one buffer that no other thread touches meanwhile; `bias`, if any,
    /// has at least `c0 + cols` values.
    unsafe fn apply(&self, dst: *mut f32, ld: usize, rows: usize, c0: usize, cols: usize) {
        if self.bias.is_none() && self.act == Activation::Identity {
            return;
        }
        for r in 0..rows {
            // SAFETY: row r's columns c0..c0+cols are inside the block (caller's contract).
            let row = unsafe { std::slice::from_raw_parts_mut(dst.add(r * ld + c0), cols) };
            if let Some(b) = self.bias {
                row.iter_mut()
                    .zip(&b[c0..c0 + cols])
                    .for_each(|(v, b)| *v += b);
            }
            self.act.apply(row);
        }
    }
}

/// `dst[m, n] = epilogue(dst (0|+) lhs[m, k] · rhs[k, n])`, `dst` row-major with row stride
/// `ld`.
///
/// Large products are split into independent [`gemm_seq`] products on the crate's persistent
/// pool ([`crate::parallel`]): one block of rows per thread when there are many rows, otherwise
/// several slices of the longer side per thread; each task applies the epilogue to its own
/// block. No allocation per call.
fn gemm(
    dst: &mut [f32],
    ld: usize,
    beta: Accum,
    lhs: MatRef<'_, f32>,
    rhs: MatRef<'_, f32>,
    ep: Epilogue<'_>,
) {
    let (m, k, n) = (lhs.nrows(), lhs.ncols(), rhs.ncols());
    let threads = parallel::threads_for(m.saturating_mul(n).saturating_mul(k), PAR_THRESHOLD);
    // Many rows and enough columns: one block of rows per thread (faer's kernel runs best on
    // whole rows of the output; measured on the heads' 480- and 900-row products at 2 threads,
    // 5-30 % faster than column slices). Otherwise slices of the longer side, several per
    // thread.
    let row_blocks = m >= ROWS_PER_THREAD * threads && n >= MIN_COLS_FOR_ROW_BLOCKS;
    let by_cols = !row_blocks && n >= m;
    let split = if by_cols { n } else { m };
    let per_thread = if row_blocks { 1 } else { TASKS_PER_THREAD };
    let tasks = (threads * per_thread).min(split / MIN_SPLIT).max(1);
    assert!(
        n <= ld && dst.len() >= (m - 1) * ld + n,
        "matmul: dst too short"
    );
    if threads <= 1 || tasks <= 1 {
        // (faer 0.24.4's `from_row_major_slice_with_stride_mut` builds a column-major view, so
        // the strided view is made from raw parts here.)
        // SAFETY: `m` rows of `n` values at stride `ld` lie inside `dst` (asserted above).
        let d = unsafe { MatMut::from_raw_parts_mut(dst.as_mut_ptr(), m, n, ld as isize, 1) };
        gemm_seq(d, beta, lhs, rhs);
        // SAFETY: the whole product, on this thread; the bias has n values (`product` checks).
        unsafe { ep.apply(dst.as_mut_ptr(), ld, m, 0, n) };
        return;
    }
    let base = SyncPtr(dst.as_mut_ptr());
    parallel::parallel_for(tasks, threads, &|t, _| {
        let (a, b) = split_range(split, tasks, t);
        if a == b {
            return;
        }
        let p = base;
        if by_cols {
            // SAFETY: columns a..b of every row: disjoint between tasks, inside `dst` (checked).
            let d = unsafe { MatMut::from_raw_parts_mut(p.0.add(a), m, b - a, ld as isize, 1) };
            gemm_seq(d, beta, lhs, rhs.subcols(a, b - a));
            // SAFETY: the same block, this task's alone; the bias has n ≥ b values (`product`).
            unsafe { ep.apply(p.0, ld, m, a, b - a) };
        } else {
            // SAFETY: rows a..b: disjoint between tasks, inside `dst` (checked).
            let d =
                unsafe { MatMut::from_raw_parts_mut(p.0.add(a * ld), b - a, n, ld as isize, 1) };
            gemm_seq(d, beta, lhs.subrows(a, b - a), rhs);
            // SAFETY: as above, rows a..b.
            unsafe { ep.apply(p.0.add(a * ld), ld, b - a, 0, n) };
        }
    });
}

fn accum(accumulate: bool) -> Accum {
    if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    }
}

fn check(out: usize, a: usize, b: usize, m: usize, k: usize, n: usize) {
    assert!(a >= m * k, "matmul: lhs has {a} values, needs {m}x{k}");
    assert!(b >= k * n, "matmul: rhs has {b} values, needs {k}x{n}");
    assert!(out >= m * n, "matmul: out has {out} values, needs {m}x{n}");
}

/// The products' shared tail: the empty cases (`m` or `n` 0: nothing; `k` 0: a zero product,
/// then the epilogue), then the split GEMM into row-major `out`.
fn product(
    out: &mut [f32],
    accumulate: bool,
    lhs: MatRef<'_, f32>,
    rhs: MatRef<'_, f32>,
    ep: Epilogue<'_>,
) {
    let (m, k, n) = (lhs.nrows(), lhs.ncols(), rhs.ncols());
    if m == 0 || n == 0 {
        return;
    }
    if let Some(b) = ep.bias {
        assert!(
            b.len() >= n,
            "matmul: bias has {} values, needs {n}",
            b.len()
        );
    }
    if k == 0 {
        if !accumulate {
            out[..m * n].fill(0.0);
        }
        // SAFETY: `out` holds the m x n product (checked by the callers); the bias n values.
        unsafe { ep.apply(out.as_mut_ptr(), n, m, 0, n) };
        return;
    }
    gemm(&mut out[..m * n], n, accum(accumulate), lhs, rhs, ep);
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
    matmul_xwt_epilogue(out, x, w, [m, k, n], accumulate, Epilogue::NONE);
}

/// [`matmul_xwt`] with an [`Epilogue`] for `[m, k, n]`: `out = act(out (0|+) x · wᵀ + bias)`,
/// the bias and the activation applied by each task to its block right after its product.
///
/// # Panics
/// If a slice is shorter than its stated dims.
pub(crate) fn matmul_xwt_epilogue(
    out: &mut [f32],
    x: &[f32],
    w: &[f32],
    [m, k, n]: [usize; 3],
    accumulate: bool,
    ep: Epilogue<'_>,
) {
    check(out.len(), x.len(), w.len(), m, k, n);
    let lhs = MatRef::from_row_major_slice(&x[..m * k], m, k);
    let rhs = MatRef::from_row_major_slice(&w[..n * k], n, k).transpose();
    product(out, accumulate, lhs, rhs, ep);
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
    let lhs = MatRef::from_row_major_slice(&a[..m * k], m, k);
    let rhs = MatRef::from_row_major_slice(&b[..k * n], k, n);
    product(out, accumulate, lhs, rhs, Epilogue::NONE);
}

/// `out[m,n] (=|+=) a[k,m]ᵀ · w[n,k]ᵀ`: `a` stored `k × m` (an im2col buffer, a channels-first
/// image), `w` in the Linear layout; `out` row-major. A convolution computes its channels-last
/// output `[positions, C_out]` this way from `col[K, positions]` and `W[C_out, K]`. Allocates
/// nothing.
///
/// # Panics
/// If a slice is shorter than its stated dims.
pub fn matmul_atwt(
    out: &mut [f32],
    a: &[f32],
    w: &[f32],
    m: usize,
    k: usize,
    n: usize,
    accumulate: bool,
) {
    check(out.len(), a.len(), w.len(), m, k, n);
    let lhs = MatRef::from_row_major_slice(&a[..k * m], k, m).transpose();
    let rhs = MatRef::from_row_major_slice(&w[..n * k], n, k).transpose();
    product(out, accumulate, lhs, rhs, Epilogue::NONE);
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

    /// `(m, k, n)` of the product tests: the last four are above the parallel threshold, split
    /// by rows, by columns, by rows with few columns, and (on two or more threads) into one
    /// block of rows per thread.
    const SHAPES: [(usize, usize, usize); 7] = [
        (1, 1, 1),
        (3, 5, 7),
        (17, 64, 33),
        (130, 257, 129),
        (37, 300, 1001),
        (600, 128, 64),
        (481, 64, 256),
    ];

    #[test]
    fn xwt_matches_reference() {
        for &(m, k, n) in &SHAPES {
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
    fn epilogue_adds_the_bias_then_the_activation_in_every_task() {
        for &(m, k, n) in &SHAPES {
            let x = randn(m * k, 5);
            let w = randn(n * k, 6);
            let bias = randn(n, 7);
            let mut plain = vec![0.0; m * n];
            matmul_xwt_reference(&mut plain, &x, &w, m, k, n);
            for act in [Activation::Identity, Activation::Relu, Activation::Gelu] {
                let ep = Epilogue {
                    bias: Some(&bias),
                    act,
                };
                let mut got = vec![0.0; m * n];
                matmul_xwt_epilogue(&mut got, &x, &w, [m, k, n], false, ep);
                let want: Vec<f32> = plain
                    .iter()
                    .enumerate()
                    .map(|(i, p)| act.reference(p + bias[i % n]))
                    .collect();
                assert_close(&got, &want, 1e-4);
                // accumulate: out + x·wᵀ + bias
                let mut acc = vec![1.0; m * n];
                let ep = Epilogue {
                    bias: Some(&bias),
                    act: Activation::Identity,
                };
                matmul_xwt_epilogue(&mut acc, &x, &w, [m, k, n], true, ep);
                let want: Vec<f32> = (0..m * n).map(|i| 1.0 + plain[i] + bias[i % n]).collect();
                assert_close(&acc, &want, 1e-4);
            }
        }
    }

    #[test]
    fn atwt_matches_the_transposed_operands() {
        // Above the parallel threshold too (split by rows, then by columns).
        for &(m, k, n) in &[(1, 1, 1), (3, 5, 7), (130, 257, 129), (1001, 300, 37)] {
            let a = randn(k * m, 3);
            let w = randn(n * k, 4);
            let mut at = vec![0.0; m * k];
            for i in 0..m {
                for t in 0..k {
                    at[i * k + t] = a[t * m + i];
                }
            }
            let (mut got, mut want) = (vec![0.0; m * n], vec![0.0; m * n]);
            matmul_atwt(&mut got, &a, &w, m, k, n, false);
            matmul_xwt_reference(&mut want, &at, &w, m, k, n);
            assert_close(&got, &want, 1e-4);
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
