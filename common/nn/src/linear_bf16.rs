//! The bf16 linear on AMX tiles: `y [m, n] (= | +=) x [m, k] · Wᵀ (+ b)` with bf16 inputs and
//! fp32 sums, for [`crate::Linear`] in bf16 mode on a CPU with AMX.
//!
//! The token rows are the A operand: each task converts its 32 rows of `x` to bf16
//! (`vcvtne2ps2bf16`, nearest-even) into a per-thread buffer, row-major, so that an A tile is
//! 16 rows × 32 consecutive inputs of a row (the bf16 pairs AMX wants are just consecutive
//! values). The weight is the B operand, packed once at load as contiguous 16-pair × 16-feature
//! tiles (`[⌈n/16⌉][⌈k/32⌉][16][16]` pairs, zero padded). Each task takes 32 rows and a chunk of
//! 32-feature column blocks, runs [`crate::amx::amx_block`] in 2 × 2 tiles over the whole depth
//! and adds the bias (and the output, for `forward_add`) in the AVX-512 store.
//!
//! The twin is the portable bf16 path of [`crate::Linear`] (inputs and weights rounded to bf16,
//! the fp32 GEMM): the same bf16 products, summed in another order.

use std::cell::RefCell;

use crate::amx::{
    ATiles, CBuf, CT, KT, Line, amx_begin, amx_block, amx_end, pair, words, words_mut,
};
use crate::matmul::{Epilogue, split_range};
use crate::parallel::{self, SyncPtr};

/// Rows of `x` per task (two A tiles).
const MB: usize = 32;
/// Output features per column block (two B tiles).
const NB: usize = 32;

thread_local! {
    /// This thread's bf16 rows of `x` (reserved for inputs up to [`RESERVED_DEPTH`] wide on a
    /// thread's first use, grown past that, then reused: no allocation per call).
    static ROWS: RefCell<Vec<Line>> = const { RefCell::new(Vec::new()) };
}

/// Input width that a thread's row buffer holds from its first use on (`MB` rows of it as bf16
/// pairs: 256 KiB), wider than every linear of the model (at most 1024 inputs).
const RESERVED_DEPTH: usize = 4096;

/// [`RESERVED_DEPTH`] as lines of the row buffer (`MB` rows of its bf16 pairs).
const RESERVED_LINES: usize = MB * RESERVED_DEPTH.div_ceil(2) / 16;

/// Reserves this thread's row buffer ([`RESERVED_DEPTH`]); a pool worker calls it when it
/// starts, so its first bf16 product after a process's warm-up frames allocates nothing.
pub(crate) fn warm_up_thread() {
    if !crate::precision::amx() {
        return;
    }
    ROWS.with(|buf| {
        let mut buf = buf.borrow_mut();
        let len = buf.len();
        if buf.capacity() < RESERVED_LINES {
            buf.reserve_exact(RESERVED_LINES - len);
        }
    });
}

/// A Linear's weight `[n, k]` as AMX B tiles.
#[derive(Clone, Debug)]
pub(crate) struct PackedLinearBf16 {
    b: Vec<Line>,
    n: usize,
    k: usize,
    /// Tile steps over the depth, `⌈k/32⌉`.
    steps: usize,
}

impl PackedLinearBf16 {
    /// Rounds `weight [n, k]` (row-major, torch's `[out, in]`) to bf16 pairs in B tiles.
    pub(crate) fn new(weight: &[f32], n: usize, k: usize) -> Self {
        let (k2, blocks) = (k.div_ceil(2), n.div_ceil(16));
        let steps = k2.div_ceil(KT);
        let mut lines = vec![Line([0; 16]); blocks * steps * KT];
        let b = words_mut(&mut lines);
        for j in 0..n {
            let row = &weight[j * k..(j + 1) * k];
            for r2 in 0..k2 {
                let hi = row.get(2 * r2 + 1).copied().unwrap_or(0.0);
                b[((j / 16 * steps + r2 / KT) * KT + r2 % KT) * 16 + j % 16] =
                    pair(row[2 * r2], hi);
            }
        }
        Self {
            b: lines,
            n,
            k,
            steps,
        }
    }
}

/// `out[m, n] = act(out (0|+) x[m, k] · Wᵀ + bias)` on the tile unit (`accumulate` adds into
/// `out`; the epilogue's bias is added in the store, its activation to each stored block), on
/// up to `threads` pool threads.
///
/// # Panics
/// If AMX is not available or a slice is shorter than its dims (callers check first).
pub(crate) fn forward(
    wts: &PackedLinearBf16,
    x: &[f32],
    m: usize,
    out: &mut [f32],
    ep: Epilogue<'_>,
    accumulate: bool,
    threads: usize,
) {
    let bias = ep.bias;
    assert!(crate::precision::amx(), "linear_bf16: AMX not available");
    let (n, k) = (wts.n, wts.k);
    assert!(x.len() >= m * k && out.len() >= m * n);
    if let Some(b) = bias {
        assert!(b.len() >= n);
    }
    if m == 0 || n == 0 {
        return;
    }
    let (rblocks, cblocks) = (m.div_ceil(MB), n.div_ceil(NB));
    let want = 4 * threads.max(1);
    let chunks = if rblocks >= want {
        1
    } else {
        want.div_ceil(rblocks).min(cblocks)
    };
    let k2p = wts.steps * KT;
    let tiles = words(&wts.b);
    let outp = SyncPtr(out.as_mut_ptr());
    let task = |t: usize, _thread: usize| {
        let (rb, chunk) = (t / chunks, t % chunks);
        let (c_lo, c_hi) = split_range(cblocks, chunks, chunk);
        if c_lo == c_hi {
            return;
        }
        let o = outp;
        let (r0, rows) = (rb * MB, MB.min(m - rb * MB));
        ROWS.with(|buf| {
            let mut buf = buf.borrow_mut();
            let lines = MB * k2p / 16;
            if buf.len() < lines {
                if buf.capacity() == 0 {
                    buf.reserve_exact(RESERVED_LINES.max(lines));
                }
                buf.resize(lines, Line([0; 16]));
            }
            let xb = words_mut(&mut buf[..lines]);
            // SAFETY: `x` holds rows r0..r0+rows of k floats, `xb` MB rows of k2p words
            // (k2p ≥ ⌈k/2⌉); AMX implies AVX512-BF16.
            unsafe { to_bf16_rows(&x[r0 * k..(r0 + rows) * k], rows, k, k2p, xb) };
            let mut ctile = CBuf::new();
            // SAFETY: AMX is available and permitted (asserted above).
            unsafe { amx_begin() };
            let mi = if rows > 16 { 2 } else { 1 };
            let a = ATiles {
                rows: [xb.as_ptr(), xb[(mi - 1) * 16 * k2p..].as_ptr()],
                stride: k2p * 4,
                step: KT,
            };
            for cb in c_lo..c_hi {
                let (c0, cols) = (cb * NB, NB.min(n - cb * NB));
                let nj = if cols > 16 { 2 } else { 1 };
                let col = |j: usize| tiles[(2 * cb + j.min(nj - 1)) * wts.steps * 256..].as_ptr();
                // SAFETY: `a` addresses MB rows of k2p words (steps·KT = k2p pairs each), the
                // B columns `steps` contiguous tiles each (the packing pads to whole tiles).
                unsafe {
                    amx_block(
                        wts.steps,
                        a,
                        [col(0), col(1), col(1)],
                        [mi, nj],
                        &mut ctile.0,
                    )
                };
                for i in 0..mi {
                    let rr = 16.min(rows - 16 * i);
                    // SAFETY: rows r0+16i.. (rr of them) and columns c0..c0+cols lie inside
                    // `out` and belong to this task alone (tasks cover disjoint row blocks and
                    // column ranges); `bias` (if any) has n ≥ c0 + cols values.
                    unsafe {
                        store(
                            &ctile.0[16 * i * CT..],
                            o.0.add((r0 + 16 * i) * n + c0),
                            n,
                            rr,
                            cols,
                            bias.map_or(std::ptr::null(), |b| b[c0..].as_ptr()),
                            accumulate,
                        );
                    }
                    for r in 0..rr {
                        // SAFETY: the row just stored, this task's alone (as above).
                        let row = unsafe {
                            std::slice::from_raw_parts_mut(
                                o.0.add((r0 + 16 * i + r) * n + c0),
                                cols,
                            )
                        };
                        ep.act.apply(row);
                    }
                }
            }
            // SAFETY: AMX is available.
            unsafe { amx_end() };
        });
    };
    parallel::parallel_for(rblocks * chunks, threads, &task);
    crate::matmul::clear_upper_simd_state();
}

/// Writes `rows` rows of `x [rows, k]` as bf16 into `xb` (row stride `k2p` words, the pairs
/// past `⌈k/2⌉` zero) and zeroes its rows `rows..MB`.
///
/// # Safety
/// AVX512-BF16 must be available; `x` holds `rows·k` floats, `xb` `MB·k2p` words, `k2p` a
/// multiple of 16 with `k2p ≥ ⌈k/2⌉`, `rows ≤ MB`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn to_bf16_rows(x: &[f32], rows: usize, k: usize, k2p: usize, xb: &mut [u32]) {
    use std::arch::x86_64::*;
    assert!(x.len() >= rows * k && xb.len() >= MB * k2p && rows <= MB && 2 * k2p >= k);
    let mask = |valid: usize| ((1u32 << valid.min(16)) - 1) as __mmask16;
    // SAFETY: masked loads read only the row's k floats; stores stay within the row's k2p
    // words (asserted extents); the transmute reinterprets 32 bf16 as 16 words.
    unsafe {
        for r in 0..rows {
            let src = x.as_ptr().add(r * k);
            let dst = xb.as_mut_ptr().add(r * k2p);
            for c in 0..k2p / 16 {
                let at = 32 * c;
                let left = k.saturating_sub(at);
                let lo = _mm512_maskz_loadu_ps(mask(left), src.add(at.min(k)));
                let hi =
                    _mm512_maskz_loadu_ps(mask(left.saturating_sub(16)), src.add((at + 16).min(k)));
                let both: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
                _mm512_storeu_si512(dst.add(16 * c).cast(), both);
            }
        }
    }
    xb[rows * k2p..MB * k2p].fill(0);
}

/// `out[r][..cols] (= | +=) ctile[r][..cols] + bias[..cols]` for `r < rows` (C row stride
/// [`CT`], output row stride `ldc`).
///
/// # Safety
/// AVX-512F must be available; `ctile` holds `rows` rows of CT floats, `c` addresses `rows`
/// rows of `cols ≤ 32` floats at stride `ldc`, `bias` `cols` floats unless null.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn store(
    ctile: &[f32],
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    bias: *const f32,
    accumulate: bool,
) {
    use std::arch::x86_64::*;
    assert!(ctile.len() >= rows.saturating_sub(1) * CT + cols && cols <= NB);
    // SAFETY: masked loads and stores touch only the `cols` valid lanes of each row.
    unsafe {
        for r in 0..rows {
            for v in 0..cols.div_ceil(16) {
                let m = ((1u32 << (cols - 16 * v).min(16)) - 1) as __mmask16;
                let mut acc = _mm512_maskz_loadu_ps(m, ctile.as_ptr().add(r * CT + 16 * v));
                if !bias.is_null() {
                    acc = _mm512_add_ps(acc, _mm512_maskz_loadu_ps(m, bias.add(16 * v)));
                }
                let dst = c.add(r * ldc + 16 * v);
                if accumulate {
                    acc = _mm512_add_ps(acc, _mm512_maskz_loadu_ps(m, dst));
                }
                _mm512_mask_storeu_ps(dst, m, acc);
            }
        }
    }
}

/// Non-x86 builds never call the AMX linear (`Linear` packs none there).
#[cfg(not(target_arch = "x86_64"))]
unsafe fn to_bf16_rows(_x: &[f32], _rows: usize, _k: usize, _k2p: usize, _xb: &mut [u32]) {
    unreachable!("linear_bf16::to_bf16_rows without AVX512-BF16")
}

/// Non-x86 builds never call the AMX linear (`Linear` packs none there).
#[cfg(not(target_arch = "x86_64"))]
unsafe fn store(
    _ctile: &[f32],
    _c: *mut f32,
    _ldc: usize,
    _rows: usize,
    _cols: usize,
    _bias: *const f32,
    _accumulate: bool,
) {
    unreachable!("linear_bf16::store without AVX-512")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weight_tiles_hold_pairs_by_feature_column() {
        // n 18, k 40: two column blocks of two steps; feature 17's pair 19 sits in block 1,
        // step 1, pair row 3, column 1.
        let w: Vec<f32> = (0..18 * 40).map(|v| v as f32).collect();
        let p = PackedLinearBf16::new(&w, 18, 40);
        assert_eq!((p.steps, words(&p.b).len()), (2, 2 * 2 * 256));
        let at = ((2 + 1) * KT + 3) * 16 + 1;
        assert_eq!(words(&p.b)[at], pair(w[17 * 40 + 38], w[17 * 40 + 39]));
        assert_eq!(words(&p.b)[at + 1], 0);
    }
}
