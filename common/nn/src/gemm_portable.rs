//! A portable packed fp32 GEMM in plain Rust: the sequential product of [`crate::matmul`] on
//! targets other than x86_64 (where faer falls through to a kernel that allocates a packing
//! buffer per product). It compiles, and is tested, on every target.
//!
//! `dst (=|+=) lhs · rhs` with BLIS-style blocking: the depth `k` is cut into blocks of at most
//! `KC` = 256 (split evenly, so there is no short last block), the columns into panels of at
//! most `NC` = 2048, the rows into blocks of at most `MC` = 128. For each (column panel, depth
//! block) the `KC × NC` block of `rhs` is packed into 8-wide slivers, then for each row block
//! the `MC × KC` block of `lhs` into 8-tall slivers (edges padded with zeros), and an 8 × 8
//! register-blocked micro-kernel on fixed-size arrays (which LLVM vectorizes: 16 NEON
//! accumulator registers and `fmla` on aarch64) multiplies a pair of slivers. Every depth block
//! is summed from zero in the accumulators and then added to `dst` (stored over it on the first
//! block of a replacing product): the blocked summation the x86 convolution kernel uses, which
//! keeps fp32 sums of long depths closer to the exact value than one running sum.
//!
//! Operands are read through their row and column strides while packing (any faer
//! `MatRef`: row-major, column-major, transposed, strided, reversed), and `dst` is written
//! through its strides. The packing buffers live in per-thread storage reserved for the
//! largest blocks on a thread's first product: a thread allocates on its first product, never
//! after.

use std::cell::RefCell;

use faer::{Accum, MatMut, MatRef};

use crate::seq::ensure;

/// Rows of a micro-tile (two 4-lane NEON vectors of `lhs` values per depth step).
const MR: usize = 8;
/// Columns of a micro-tile: `MR × NR` accumulators are 16 NEON registers of the 32.
const NR: usize = 8;
/// Largest depth block: one `KC × NR` sliver of `rhs` (8 KiB) stays in L1.
const KC: usize = 256;
/// Largest row block: the packed `MC × KC` block of `lhs` (128 KiB) stays in L2.
const MC: usize = 128;
/// Largest column panel: the packed `KC × NC` panel of `rhs` (2 MiB).
const NC: usize = 2048;

/// The packing buffers of one thread (reserved for the largest blocks on its first product).
struct Packing {
    /// `lhs` block: `⌈mc/MR⌉` slivers of `kc × MR`.
    a: Vec<f32>,
    /// `rhs` panel: `⌈nc/NR⌉` slivers of `kc × NR`.
    b: Vec<f32>,
}

thread_local! {
    /// This thread's packing buffers.
    static PACKING: RefCell<Packing> = const {
        RefCell::new(Packing {
            a: Vec::new(),
            b: Vec::new(),
        })
    };
}

/// An operand's base pointer and strides (elements, either sign).
#[derive(Clone, Copy)]
struct Strided {
    ptr: *const f32,
    rs: isize,
    cs: isize,
}

impl Strided {
    /// Address of element `(i, j)` (computed without dereferencing).
    fn at(self, i: usize, j: usize) -> *const f32 {
        self.ptr
            .wrapping_offset(i as isize * self.rs)
            .wrapping_offset(j as isize * self.cs)
    }
}

/// `dst (=|+=) lhs · rhs` on the calling thread: [`Accum::Replace`] overwrites `dst` (whatever
/// it held, NaN included), [`Accum::Add`] adds to it. Any strides; `k = 0` gives zeros (or
/// leaves `dst` as it is when adding). Allocates only on a thread's first product.
///
/// # Panics
/// If the shapes do not chain (`lhs` is `m × k`, `rhs` `k × n`, `dst` `m × n`).
pub fn gemm(dst: MatMut<'_, f32>, beta: Accum, lhs: MatRef<'_, f32>, rhs: MatRef<'_, f32>) {
    let (m, n, k) = (dst.nrows(), dst.ncols(), lhs.ncols());
    assert!(
        lhs.nrows() == m && rhs.nrows() == k && rhs.ncols() == n,
        "gemm_portable: dst {m}x{n} != lhs {}x{k} · rhs {}x{}",
        lhs.nrows(),
        rhs.nrows(),
        rhs.ncols()
    );
    let c = (dst.as_ptr_mut(), dst.row_stride(), dst.col_stride());
    let overwrite = matches!(beta, Accum::Replace);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if overwrite {
            for i in 0..m {
                for j in 0..n {
                    // SAFETY: (i, j) is inside the m × n view `dst` borrows mutably.
                    unsafe { *c.0.wrapping_offset(i as isize * c.1 + j as isize * c.2) = 0.0 };
                }
            }
        }
        return;
    }
    let a = Strided {
        ptr: lhs.as_ptr(),
        rs: lhs.row_stride(),
        cs: lhs.col_stride(),
    };
    let b = Strided {
        ptr: rhs.as_ptr(),
        rs: rhs.row_stride(),
        cs: rhs.col_stride(),
    };
    let step = k.div_ceil(k.div_ceil(KC));
    PACKING.with_borrow_mut(|buf| {
        if buf.b.capacity() == 0 {
            // A thread's first product reserves the largest blocks (2.1 MiB), so no later
            // product on it allocates, whatever its size (a pool worker makes its first one
            // when it starts: `matmul::warm_up_thread`).
            buf.a.reserve_exact(MC.div_ceil(MR) * KC * MR);
            buf.b.reserve_exact(NC.div_ceil(NR) * KC * NR);
        }
        for jc in (0..n).step_by(NC) {
            let nc = NC.min(n - jc);
            let nsl = nc.div_ceil(NR);
            let mut pc = 0;
            while pc < k {
                let kc = step.min(k - pc);
                let bp = ensure(&mut buf.b, nsl * kc * NR);
                for (s, sliver) in bp.chunks_exact_mut(kc * NR).enumerate() {
                    let j = jc + s * NR;
                    // SAFETY: columns j..j+lanes and rows pc..pc+kc are inside `rhs`.
                    unsafe { pack::<NR>(sliver, b.at(pc, j), b.cs, b.rs, NR.min(n - j), kc) };
                }
                let first = overwrite && pc == 0;
                for ic in (0..m).step_by(MC) {
                    let mc = MC.min(m - ic);
                    let ap = ensure(&mut buf.a, mc.div_ceil(MR) * kc * MR);
                    for (s, sliver) in ap.chunks_exact_mut(kc * MR).enumerate() {
                        let i = ic + s * MR;
                        // SAFETY: rows i..i+lanes and columns pc..pc+kc are inside `lhs`.
                        unsafe { pack::<MR>(sliver, a.at(i, pc), a.rs, a.cs, MR.min(m - i), kc) };
                    }
                    for (sj, bs) in bp.chunks_exact(kc * NR).enumerate() {
                        let j = jc + sj * NR;
                        for (si, as_) in ap.chunks_exact(kc * MR).enumerate() {
                            let i = ic + si * MR;
                            let acc = micro_kernel(as_, bs);
                            let tile = c.0.wrapping_offset(i as isize * c.1 + j as isize * c.2);
                            let (rows, cols) = (MR.min(m - i), NR.min(n - j));
                            // SAFETY: the tile's rows × cols from (i, j) are inside `dst`.
                            unsafe { store(&acc, tile, c.1, c.2, rows, cols, first) };
                        }
                    }
                }
                pc += kc;
            }
        }
    });
}

/// `lanes ≤ W` lanes by `depth` values of a strided operand, element `(l, p)` at
/// `src + l·lane_stride + p·depth_stride`, copied into `out[p·W + l]` with the pad lanes zero.
///
/// # Safety
/// Every such element for `l < lanes`, `p < depth` must be a readable `f32`.
unsafe fn pack<const W: usize>(
    out: &mut [f32],
    src: *const f32,
    lane_stride: isize,
    depth_stride: isize,
    lanes: usize,
    depth: usize,
) {
    let (rows, _) = out[..depth * W].as_chunks_mut::<W>();
    if lanes < W {
        for row in rows.iter_mut() {
            row[lanes..].fill(0.0);
        }
    }
    if depth_stride.unsigned_abs() < lane_stride.unsigned_abs() {
        // Depth is the closer dimension in memory: walk it innermost.
        for l in 0..lanes {
            let s = src.wrapping_offset(l as isize * lane_stride);
            for (p, row) in rows.iter_mut().enumerate() {
                // SAFETY: (l, p) is an element of the operand (the caller's contract).
                row[l] = unsafe { *s.wrapping_offset(p as isize * depth_stride) };
            }
        }
    } else {
        for (p, row) in rows.iter_mut().enumerate() {
            let s = src.wrapping_offset(p as isize * depth_stride);
            if lane_stride == 1 {
                // SAFETY: lanes 0..lanes of depth p are consecutive elements of the operand.
                row[..lanes].copy_from_slice(unsafe { std::slice::from_raw_parts(s, lanes) });
            } else {
                for (l, v) in row[..lanes].iter_mut().enumerate() {
                    // SAFETY: (l, p) is an element of the operand (the caller's contract).
                    *v = unsafe { *s.wrapping_offset(l as isize * lane_stride) };
                }
            }
        }
    }
}

/// `a·b + c`, fused where the target has a fused multiply-add (always on aarch64), else a
/// multiply and an add (a libm `fmaf` call per element would be far slower).
#[inline(always)]
fn fmadd(a: f32, b: f32, c: f32) -> f32 {
    #[cfg(any(target_arch = "aarch64", target_feature = "fma"))]
    {
        a.mul_add(b, c)
    }
    #[cfg(not(any(target_arch = "aarch64", target_feature = "fma")))]
    {
        a * b + c
    }
}

/// The `MR × NR` tile `Σ_p a[p]ᵀ b[p]` of a packed `lhs` sliver (`a[p·MR + i]`) and `rhs`
/// sliver (`b[p·NR + j]`) of the same depth, summed from zero.
#[inline(always)]
fn micro_kernel(a: &[f32], b: &[f32]) -> [[f32; NR]; MR] {
    let (a, _) = a.as_chunks::<MR>();
    let (b, _) = b.as_chunks::<NR>();
    let mut acc = [[0.0f32; NR]; MR];
    for (ap, bp) in a.iter().zip(b) {
        for (row, &ai) in acc.iter_mut().zip(ap) {
            for (c, &bj) in row.iter_mut().zip(bp) {
                *c = fmadd(ai, bj, *c);
            }
        }
    }
    acc
}

/// Writes the top-left `rows × cols` of a tile to `dst` at `c` (strides `rs`, `cs`): stored
/// over it if `overwrite`, else added to it.
///
/// # Safety
/// Every `c + i·rs + j·cs` for `i < rows`, `j < cols` must be a writable `f32` nobody else
/// accesses during the call.
unsafe fn store(
    acc: &[[f32; NR]; MR],
    c: *mut f32,
    rs: isize,
    cs: isize,
    rows: usize,
    cols: usize,
    overwrite: bool,
) {
    for (i, row) in acc.iter().enumerate().take(rows) {
        let r = c.wrapping_offset(i as isize * rs);
        if cs == 1 {
            // SAFETY: columns 0..cols of row i are consecutive writable elements of `dst`.
            let out = unsafe { std::slice::from_raw_parts_mut(r, cols) };
            if overwrite {
                out.copy_from_slice(&row[..cols]);
            } else {
                for (o, v) in out.iter_mut().zip(row) {
                    *o += v;
                }
            }
        } else {
            for (j, v) in row.iter().enumerate().take(cols) {
                let p = r.wrapping_offset(j as isize * cs);
                // SAFETY: (i, j) is an element of `dst` (the caller's contract).
                unsafe {
                    if overwrite {
                        *p = *v;
                    } else {
                        *p += v;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matmul::matmul_xwt_reference;
    use crate::testutil::{assert_close, randn};

    /// How an operand is laid out in its storage.
    #[derive(Clone, Copy, Debug)]
    enum Layout {
        /// Row-major, `pad` spare values after each row.
        Rows { pad: usize },
        /// Column-major, `pad` spare values after each column.
        Cols { pad: usize },
    }

    /// Storage of the logical `r × c` row-major `v` in `layout` (spare values NaN, so a read
    /// outside the view shows).
    fn lay_out(v: &[f32], r: usize, c: usize, layout: Layout) -> Vec<f32> {
        match layout {
            Layout::Rows { pad } => {
                let mut s = vec![f32::NAN; r * (c + pad)];
                for i in 0..r {
                    s[i * (c + pad)..i * (c + pad) + c].copy_from_slice(&v[i * c..(i + 1) * c]);
                }
                s
            }
            Layout::Cols { pad } => {
                let mut s = vec![f32::NAN; c * (r + pad)];
                for i in 0..r {
                    for j in 0..c {
                        s[j * (r + pad) + i] = v[i * c + j];
                    }
                }
                s
            }
        }
    }

    fn view(s: &[f32], r: usize, c: usize, layout: Layout) -> MatRef<'_, f32> {
        match layout {
            Layout::Rows { pad } => MatRef::from_row_major_slice_with_stride(s, r, c, c + pad),
            Layout::Cols { pad } => MatRef::from_column_major_slice_with_stride(s, r, c, r + pad),
        }
    }

    fn view_mut(s: &mut [f32], r: usize, c: usize, layout: Layout) -> MatMut<'_, f32> {
        match layout {
            // (A row-major m × n view is the transpose of a column-major n × m one.)
            Layout::Rows { pad } => {
                MatMut::from_column_major_slice_with_stride_mut(s, c, r, c + pad).transpose_mut()
            }
            Layout::Cols { pad } => {
                MatMut::from_column_major_slice_with_stride_mut(s, r, c, r + pad)
            }
        }
    }

    /// The logical row-major `r × c` matrix a `dst` storage holds.
    fn read_back(s: &[f32], r: usize, c: usize, layout: Layout) -> Vec<f32> {
        let mut v = vec![0.0; r * c];
        for i in 0..r {
            for j in 0..c {
                v[i * c + j] = match layout {
                    Layout::Rows { pad } => s[i * (c + pad) + j],
                    Layout::Cols { pad } => s[j * (r + pad) + i],
                };
            }
        }
        v
    }

    /// `lhs [m,k] · rhs [k,n]` through [`gemm`] with the given layouts against the f64
    /// reference, replacing (over NaN) and then accumulating (onto the first result).
    fn check(m: usize, k: usize, n: usize, la: Layout, lb: Layout, lc: Layout) {
        let a = randn(m * k, (m * 31 + k) as u64);
        let w = randn(n * k, (n * 17 + k) as u64); // rhs = wᵀ
        let mut want = vec![0.0; m * n];
        matmul_xwt_reference(&mut want, &a, &w, m, k, n);
        let mut b = vec![0.0; k * n];
        for j in 0..n {
            for t in 0..k {
                b[t * n + j] = w[j * k + t];
            }
        }
        let (sa, sb) = (lay_out(&a, m, k, la), lay_out(&b, k, n, lb));
        let mut sc = lay_out(&vec![f32::NAN; m * n], m, n, lc);
        let what = format!("{m}x{k}x{n} lhs {la:?} rhs {lb:?} dst {lc:?}");
        gemm(
            view_mut(&mut sc, m, n, lc),
            Accum::Replace,
            view(&sa, m, k, la),
            view(&sb, k, n, lb),
        );
        let got = read_back(&sc, m, n, lc);
        assert!(got.iter().all(|v| v.is_finite()), "{what}: non-finite");
        assert_close(&got, &want, 1e-4);
        gemm(
            view_mut(&mut sc, m, n, lc),
            Accum::Add,
            view(&sa, m, k, la),
            view(&sb, k, n, lb),
        );
        let twice: Vec<f32> = want.iter().map(|v| 2.0 * v).collect();
        assert_close(&read_back(&sc, m, n, lc), &twice, 1e-4);
        // The padding of a strided dst is never written.
        let untouched = sc.iter().filter(|v| v.is_nan()).count();
        assert_eq!(untouched, sc.len() - m * n, "{what}: wrote outside dst");
    }

    #[test]
    fn odd_shapes_and_every_layout_match_the_reference() {
        let layouts = [
            Layout::Rows { pad: 0 },
            Layout::Rows { pad: 3 },
            Layout::Cols { pad: 0 },
            Layout::Cols { pad: 5 },
        ];
        for &(m, k, n) in &[
            (1, 1, 1),
            (3, 5, 7),
            (MR, 9, NR),
            (MR + 1, 33, NR - 1),
            (17, 64, 33),
        ] {
            for &la in &layouts {
                for &lb in &layouts {
                    for &lc in &layouts[..2] {
                        check(m, k, n, la, lb, lc);
                    }
                }
            }
            check(m, k, n, layouts[2], layouts[0], layouts[3]);
        }
    }

    #[test]
    fn products_crossing_every_block_boundary_match_the_reference() {
        let (rows, cols, colp) = (
            Layout::Rows { pad: 0 },
            Layout::Cols { pad: 0 },
            Layout::Cols { pad: 2 },
        );
        // Depth over KC (even split: 2 and 3 blocks), rows over MC, columns over NC.
        check(MC + MR + 3, KC + 1, 2 * NR + 5, rows, rows, rows);
        check(2 * MC + 1, 2 * KC + 7, NR + 3, cols, rows, colp);
        check(5, KC + 40, NC + NR + 2, rows, cols, rows);
        check(MC + 1, 70, NC + 1, rows, rows, cols);
    }

    #[test]
    fn the_linear_layout_and_reversed_strides_match_the_reference() {
        // x · wᵀ with w row-major (the Linear layout), and negative strides on both sides.
        let (m, k, n) = (13, 300, 21);
        let x = randn(m * k, 7);
        let w = randn(n * k, 8);
        let mut want = vec![0.0; m * n];
        matmul_xwt_reference(&mut want, &x, &w, m, k, n);
        let mut got = vec![0.0; m * n];
        let lhs = MatRef::from_row_major_slice(&x, m, k);
        let rhs = MatRef::from_row_major_slice(&w, n, k).transpose();
        gemm(
            view_mut(&mut got, m, n, Layout::Rows { pad: 0 }),
            Accum::Replace,
            lhs,
            rhs,
        );
        assert_close(&got, &want, 1e-4);
        // Rows of lhs and columns of rhs reversed: dst reversed both ways.
        let mut rev = vec![0.0; m * n];
        gemm(
            view_mut(&mut rev, m, n, Layout::Rows { pad: 0 })
                .reverse_rows_mut()
                .reverse_cols_mut(),
            Accum::Replace,
            lhs.reverse_rows(),
            rhs.reverse_cols(),
        );
        assert_close(&rev, &want, 1e-4);
    }

    #[test]
    fn empty_depth_gives_zeros_or_leaves_dst() {
        let mut d = vec![f32::NAN; 6];
        let (a, b) = ([0.0f32; 0], [0.0f32; 0]);
        let lhs = MatRef::from_row_major_slice(&a, 2, 0);
        let rhs = MatRef::from_row_major_slice(&b, 0, 3);
        gemm(
            MatMut::from_row_major_slice_mut(&mut d, 2, 3),
            Accum::Replace,
            lhs,
            rhs,
        );
        assert_eq!(d, vec![0.0; 6]);
        d.fill(4.0);
        gemm(
            MatMut::from_row_major_slice_mut(&mut d, 2, 3),
            Accum::Add,
            lhs,
            rhs,
        );
        assert_eq!(d, vec![4.0; 6]);
    }

    #[test]
    #[should_panic(expected = "gemm_portable: dst 2x3 != lhs 2x4 · rhs 5x3")]
    fn shapes_that_do_not_chain_panic_naming_them() {
        let mut d = vec![0.0f32; 6];
        let a = vec![0.0f32; 8];
        let b = vec![0.0f32; 15];
        gemm(
            MatMut::from_row_major_slice_mut(&mut d, 2, 3),
            Accum::Replace,
            MatRef::from_row_major_slice(&a, 2, 4),
            MatRef::from_row_major_slice(&b, 5, 3),
        );
    }
}
