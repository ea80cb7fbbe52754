//! Convolution as a packed bf16 GEMM on AMX tiles (`tdpbf16ps`) or AVX512-BF16 (`vdpbf16ps`),
//! fp32 accumulation, with the fp32 kernel's fused epilogue (bias, residual add, ReLU).
//!
//! **AMX**: the pair panels re-laid as one 16-position column after the other (each a run of
//! contiguous 16-pair × 16-position B tiles), holding the whole receptive field (up to
//! [`AMX_BH`] words per thread; the position block shrinks to fit, see [`amx_blocks`]); the
//! weights as contiguous 16-channel × 16-pair A tiles (`[⌈cout/16⌉][⌈K/32⌉][16][16]` pairs,
//! zero padded, 64-byte aligned). Blocks of 2 × 2 tiles (32 channels × 32 positions; 1 × 3,
//! 16 × 48, below [`DEEP_STEPS`]): per 32 receptive-field rows two A and two B loads and four
//! `tdpbf16ps` into four 16×16 fp32 C
//! tiles, which stay in the tile unit over the whole depth: the output is stored once,
//! through a per-thread buffer into the AVX-512 epilogue (not once per 128-row block as in
//! the fp32 kernel, whose C lives in registers). Each task loads the tile configuration and
//! releases the tile state when done.
//!
//! **AVX512-BF16**:
//! Same blocking as [`crate::conv_gemm`] (8 output channels × 48 positions per micro-tile,
//! 24 zmm accumulators, tasks over image × position block × channel block on the crate's
//! pool), with the receptive field taken in pairs: `vdpbf16ps` adds `a₀b₀ + a₁b₁` of two bf16
//! pairs into each fp32 lane. So the weights are packed once at load as bf16 pairs
//! `a[(mb·K₂ + r₂)·MR + i] = (W[mb·MR+i][2r₂+1] << 16) | W[..][2r₂]` (`K₂ = ⌈K/2⌉`, zero
//! padded), and each task packs its `KC × NB` block of the im2col matrix in fp32 (the fp32
//! kernel's packer) and converts it (`vcvtne2ps2bf16`, nearest-even) into pair panels
//! `b[(panel·kc₂ + r₂)·NR + q] = (X̂[2r₂+1][q] << 16) | X̂[2r₂][q]`. Nothing is allocated
//! per call. The twin is the portable bf16 path of [`crate::Conv2d`] (bf16-rounded inputs on
//! im2col + the fp32 GEMM): both multiply the same bf16 values exactly and differ only in the order of
//! the fp32 sums.

#[cfg(target_arch = "x86_64")]
use crate::amx::pairs16;
use crate::amx::{ATiles, CBuf, KT, Line, amx_begin, amx_block, amx_end, pair, words, words_mut};
use crate::conv_gemm::{Geom, KC, MR, NB, NR, Residual, TaskGrid, depth_step, pack_b};
#[cfg(target_arch = "x86_64")]
use crate::conv_gemm::{store_row, tail_masks};
use crate::parallel::{self, SyncPtr};
use crate::precision::Bf16Kernel;

/// Output channels of one AMX tile row block.
const MT: usize = 16;
/// Tile steps (16 pairs each) from which the AMX kernel takes 2 × 2 tile blocks (32 channels ×
/// 32 positions: four products per two A and two B loads). Shallower fields (the 1x1 convs on
/// 64 and 128 channels), whose time is the output's store stream, take 1 × 3 blocks (16
/// channels × 48 positions, half as many output rows at a time): measured in `bench_conv`,
/// the 1x1 64->256 with a residual 19-25 ms as 1 × 3 against 30-31 ms as 2 × 2.
const DEEP_STEPS: usize = 8;
/// Words (bf16 pairs) of the AMX kernel's per-thread pair-panel buffer: 1 MiB, half this
/// CPU's L2, so that one position block's panels over the whole receptive field stay there
/// while every 16-channel block reads them.
const AMX_BH: usize = 1 << 18;

/// The AMX kernel's blocking for `k2` receptive-field pairs: (pairs per depth block, a
/// multiple of [`KT`]; positions per block, a multiple of [`NR`] in `NR..=NB`). One depth
/// block holds the whole (padded) field unless a single panel of it exceeds [`AMX_BH`].
fn amx_blocks(k2: usize) -> (usize, usize) {
    let cap = (AMX_BH / NR) / KT * KT;
    let kd2 = k2.next_multiple_of(KT).min(cap);
    let nb = (AMX_BH / (kd2 * NR) * NR).clamp(NR, NB);
    (kd2, nb)
}

/// A conv's weights as bf16 pairs for one kernel, and the bias padded to whole panels.
#[derive(Clone, Debug)]
pub(crate) struct PackedBf16 {
    /// AVX512-BF16: `[cout/MR][k2][MR]`; AMX: `[cout/MT][⌈k2/KT⌉][MT][KT]` (one A tile
    /// after the other); zero padded to whole lines.
    a: Vec<Line>,
    bias: Vec<f32>,
    cout: usize,
    /// Pairs of the receptive field, `⌈K/2⌉`.
    k2: usize,
    /// The kernel the layout is for (AMX or AVX512-BF16).
    amx: bool,
}

/// Depth of a packed block: the fp32 kernel's, rounded up to an even count so that blocks
/// start on a pair (only the last block of an odd `k` is odd; its missing half-pair is 0).
fn depth_step_even(k: usize) -> usize {
    let s = depth_step(k);
    (s + (s & 1)).min(KC)
}

impl PackedBf16 {
    /// Rounds `weight [cout, k]` (row-major) to bf16 pairs for `kernel` (AMX or AVX512-BF16;
    /// the portable kernel has no packed form) and keeps `bias [cout]` (none = 0).
    pub(crate) fn new(
        weight: &[f32],
        bias: Option<&[f32]>,
        cout: usize,
        k: usize,
        kernel: Bf16Kernel,
    ) -> Self {
        let amx = kernel == Bf16Kernel::Amx;
        let mr = if amx { MT } else { MR };
        let (mblocks, k2) = (cout.div_ceil(mr), k.div_ceil(2));
        let steps = k2.div_ceil(KT);
        let len = if amx {
            mblocks * steps * MT * KT
        } else {
            mblocks * k2 * MR
        };
        let mut lines = vec![Line([0; 16]); len.div_ceil(16)];
        let a = words_mut(&mut lines);
        for co in 0..cout {
            let (mb, i) = (co / mr, co % mr);
            let row = &weight[co * k..(co + 1) * k];
            for r2 in 0..k2 {
                let hi = row.get(2 * r2 + 1).copied().unwrap_or(0.0);
                let at = if amx {
                    ((mb * steps + r2 / KT) * MT + i) * KT + r2 % KT
                } else {
                    (mb * k2 + r2) * MR + i
                };
                a[at] = pair(row[2 * r2], hi);
            }
        }
        let mut b = vec![0.0; mblocks * mr];
        if let Some(bias) = bias {
            b[..cout].copy_from_slice(&bias[..cout]);
        }
        Self {
            a: lines,
            bias: b,
            cout,
            k2,
            amx,
        }
    }

    /// The packed weights as words.
    fn a(&self) -> &[u32] {
        words(&self.a)
    }

    /// Floats (4-byte words) of per-thread scratch one call needs: the fp32 block and its
    /// bf16-pair panels (the AMX kernel's over the whole depth).
    pub(crate) fn scratch_per_thread() -> usize {
        KC * NB + Self::pair_words()
    }

    /// Words of the per-thread pair-panel buffer.
    fn pair_words() -> usize {
        AMX_BH.max(KC.div_ceil(2) * NB)
    }
}

/// One call of the bf16 convolution: `x [n, cin, h, w]` → `out [n, cout, oh, ow]`
/// (a [`Residual::Add`] buffer like `out`), as [`crate::conv_gemm::conv`]. `pack` must hold
/// `threads · PackedBf16::scratch_per_thread()` floats.
///
/// # Panics
/// If AVX512-BF16 is not available or a buffer is too short (callers check first).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv(
    g: &Geom,
    wts: &PackedBf16,
    x: &[f32],
    n: usize,
    out: &mut [f32],
    residual: Residual<'_>,
    relu: bool,
    pack: &mut [f32],
    threads: usize,
) {
    let (accumulate, residual) = (residual.in_place(), residual.buffer());
    if wts.amx {
        assert!(crate::precision::amx(), "conv_bf16: AMX not available");
    } else {
        assert!(
            crate::precision::avx512_bf16(),
            "conv_bf16: AVX512-BF16 not available"
        );
    }
    let (k, p, cout) = (g.k(), g.p(), wts.cout);
    assert_eq!(
        wts.k2,
        k.div_ceil(2),
        "conv_bf16: weights packed for another depth"
    );
    let in_len = g.cin * g.h * g.w;
    assert!(x.len() >= n * in_len && out.len() >= n * cout * p);
    if let Some(r) = residual {
        assert!(r.len() >= n * cout * p);
    }
    let per = PackedBf16::scratch_per_thread();
    assert!(pack.len() >= threads.max(1) * per);
    if n == 0 || p == 0 || cout == 0 {
        return;
    }
    let amx = wts.amx;
    let mr = if amx { MT } else { MR };
    let k2 = wts.k2;
    let (kd2, nb_max) = if amx { amx_blocks(k2) } else { (0, NB) };
    let grid = TaskGrid::with_block(n, p, cout.div_ceil(mr), mr, threads, nb_max);
    let outp = SyncPtr(out.as_mut_ptr());
    let packp = SyncPtr(pack.as_mut_ptr());
    let task = |t: usize, thread: usize| {
        let Some(c) = grid.task(t) else {
            return;
        };
        let (img, p0, nb) = (c.img, c.p0, c.nb);
        let (o, pk) = (outp, packp);
        // SAFETY: each pool thread index owns its own `per`-float slice of `pack`; its tail is
        // viewed as u32 words (same size and alignment, every bit pattern valid).
        let (f, bh) = unsafe {
            let base = pk.0.add(thread * per);
            (
                std::slice::from_raw_parts_mut(base, KC * NB),
                std::slice::from_raw_parts_mut(
                    base.add(KC * NB).cast::<u32>(),
                    PackedBf16::pair_words(),
                ),
            )
        };
        let ximg = &x[img * in_len..(img + 1) * in_len];
        let panels = nb.div_ceil(NR);
        if amx {
            let mut ctile = CBuf::new();
            // SAFETY: AMX is available and permitted (asserted above).
            unsafe { amx_begin() };
            let steps = k2.div_ceil(KT);
            // Depth blocks of `kd2` pairs (one, unless a panel of the whole field exceeds the
            // buffer); each is packed in fp32 chunks of at most KC rows into its pair panels.
            let mut kd0 = 0;
            while kd0 < k {
                let kd = (2 * kd2).min(k - kd0);
                let prow = kd.div_ceil(2).next_multiple_of(KT);
                let kstep = depth_step_even(kd);
                let mut kb = kd0;
                while kb < kd0 + kd {
                    let kc = kstep.min(kd0 + kd - kb);
                    pack_b(g, ximg, kb, kc, p0, nb, f);
                    // SAFETY: `f` holds `panels` fp32 panels of `kc × NR`; `bh` holds
                    // `panels · prow · NR ≤ AMX_BH` words (`amx_blocks`); `kb - kd0` is even
                    // (even chunks) and `(kb - kd0)/2 + ⌈kc/2⌉ ≤ prow`; AVX512-BF16 present.
                    unsafe {
                        to_pairs(
                            f,
                            bh,
                            panels,
                            kc,
                            (kb - kd0) / 2,
                            prow,
                            kb + kc == kd0 + kd,
                            PairLayout::columns(prow),
                        )
                    };
                    kb += kc;
                }
                // 2 × 2 tile blocks: 32 channels × 32 positions, two A and two B tiles per
                // step for four products (edges 2 × 1, 1 × 2, 1 × 1).
                let cols16 = nb.div_ceil(16);
                let tiles = wts.a();
                let a_at = |mb: usize| ((mb * steps + kd0 / 2 / KT) * MT * KT).min(tiles.len());
                let (mstep, jstep) = if prow / KT >= DEEP_STEPS {
                    (2, 2)
                } else {
                    (1, 3)
                };
                for mb in (c.m_lo..c.m_hi).step_by(mstep) {
                    let mi = mstep.min(c.m_hi - mb);
                    let a = ATiles {
                        rows: [
                            tiles[a_at(mb)..].as_ptr(),
                            tiles[a_at(mb + mi - 1)..].as_ptr(),
                        ],
                        stride: KT * 4,
                        step: MT * KT,
                    };
                    for j in (0..cols16).step_by(jstep) {
                        let nj = jstep.min(cols16 - j);
                        let col = |t: usize| bh[(j + t.min(nj - 1)) * prow * 16..].as_ptr();
                        let b = [col(0), col(1), col(2)];
                        // SAFETY: `a` points at channel blocks' `prow / KT` contiguous A tiles
                        // (the packing pads to whole tiles), `b` at 16-position columns of
                        // `prow` rows of 16 words (`PairLayout::columns`), `ctile` holds
                        // CTILE floats (row stride CT = NR).
                        unsafe { amx_block(prow / KT, a, b, [mi, nj], &mut ctile.0) };
                        for i in 0..mi {
                            let rows = MT.min(cout - (mb + i) * MT);
                            let cols = (16 * nj).min(nb - 16 * j);
                            let c_off = (img * cout + (mb + i) * MT) * p + p0 + 16 * j;
                            let res = residual.map(|r| &r[c_off..]);
                            // SAFETY: the out tile (rows × cols at row stride p from c_off)
                            // lies inside `out` and is this task's alone (tasks cover
                            // disjoint (image, positions, channel-block) ranges).
                            unsafe {
                                store_tile(
                                    ctile.0[i * MT * NR..].as_ptr(),
                                    o.0.add(c_off),
                                    p,
                                    rows,
                                    cols,
                                    kd0 == 0 && !accumulate,
                                    kd0 + kd == k,
                                    wts.bias[(mb + i) * MT..].as_ptr(),
                                    res.map_or(std::ptr::null(), |r| r.as_ptr()),
                                    relu,
                                );
                            }
                        }
                    }
                }
                kd0 += kd;
            }
            // SAFETY: AMX is available (asserted above).
            unsafe { amx_end() };
            return;
        }
        let kstep = depth_step_even(k);
        let mut kb = 0;
        while kb < k {
            let kc = kstep.min(k - kb);
            let kc2 = kc.div_ceil(2);
            pack_b(g, ximg, kb, kc, p0, nb, f);
            // SAFETY: `f` holds `panels` fp32 panels of `kc × NR`, `bh` room for as many pair
            // panels of `kc2 ≤ KC/2` rows; AVX512-BF16 is present (asserted above).
            unsafe { to_pairs(f, bh, panels, kc, 0, kc2, false, PairLayout::rows(kc2)) };
            // Channel block outer, positions inner, as in the fp32 kernel (`conv_gemm`): each
            // output row is written in one run of `nb` positions.
            for mb in c.m_lo..c.m_hi {
                let rows = MR.min(cout - mb * MR);
                let a = &wts.a()[(mb * k2 + kb / 2) * MR..(mb * k2 + kb / 2 + kc2) * MR];
                let bias = &wts.bias[mb * MR..(mb + 1) * MR];
                for panel in 0..panels {
                    let cols = NR.min(nb - panel * NR);
                    let b = &bh[panel * kc2 * NR..(panel + 1) * kc2 * NR];
                    let c_off = (img * cout + mb * MR) * p + p0 + panel * NR;
                    let res = residual.map(|r| &r[c_off..]);
                    // SAFETY: the tile (rows × cols at row stride p from c_off) lies inside
                    // `out` (asserted lengths) and belongs to this task alone (tasks cover
                    // disjoint (image, positions, channel-block) ranges); AVX512-BF16 is present.
                    unsafe {
                        micro(
                            kc2,
                            a.as_ptr(),
                            b.as_ptr(),
                            o.0.add(c_off),
                            p,
                            rows,
                            cols,
                            kb == 0 && !accumulate,
                            kb + kc == k,
                            bias.as_ptr(),
                            res.map_or(std::ptr::null(), |r| r.as_ptr()),
                            relu,
                        );
                    }
                }
            }
            kb += kc;
        }
    };
    parallel::parallel_for(grid.tasks(), threads, &task);
    crate::matmul::clear_upper_simd_state();
}

/// Where [`to_pairs`] writes: the 16 words of pair row `r` of a panel's 16-position column
/// `v` (0..3) start at `panel·panel + r·row + v·col` words.
#[derive(Clone, Copy, Debug)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))] // read by the x86 kernels only
struct PairLayout {
    panel: usize,
    row: usize,
    col: usize,
}

impl PairLayout {
    /// The AVX512-BF16 kernel's: NR-word rows, `prow` rows per panel.
    fn rows(prow: usize) -> Self {
        Self {
            panel: prow * NR,
            row: NR,
            col: 16,
        }
    }

    /// The AMX kernel's: each 16-position column on its own (`prow` rows of 16 words, one B
    /// tile after the other), column `3·panel + v`.
    fn columns(prow: usize) -> Self {
        Self {
            panel: 3 * prow * 16,
            row: 16,
            col: prow * 16,
        }
    }
}

/// Converts `panels` fp32 panels `f[(panel·kc + kk)·NR + q]` into bf16 pair rows `r0 + r₂`,
/// `r₂ < ⌈kc/2⌉`, of `bh` laid out as `at` (nearest-even; an odd `kc`'s last pair has a 0 high
/// half); with `pad`, rows `r0 + ⌈kc/2⌉..prow` of each panel are zeroed.
///
/// # Safety
/// AVX512-BF16 (with AVX512-BW) must be available; `f` holds `panels·kc·NR` floats and `bh`
/// `panels·prow·NR` words, `r0 + ⌈kc/2⌉ ≤ prow`; `at` is [`PairLayout::rows`] or
/// [`PairLayout::columns`] of `prow`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
#[allow(clippy::too_many_arguments)]
unsafe fn to_pairs(
    f: &[f32],
    bh: &mut [u32],
    panels: usize,
    kc: usize,
    r0: usize,
    prow: usize,
    pad: bool,
    at: PairLayout,
) {
    use std::arch::x86_64::*;
    let kc2 = kc.div_ceil(2);
    assert!(r0 + kc2 <= prow && f.len() >= panels * kc * NR && bh.len() >= panels * prow * NR);
    // SAFETY: loads and stores stay within the asserted extents.
    unsafe {
        let zero = _mm512_setzero_ps();
        for panel in 0..panels {
            if pad {
                for r in r0 + kc2..prow {
                    for v in 0..NR / 16 {
                        let w = panel * at.panel + r * at.row + v * at.col;
                        bh[w..w + 16].fill(0);
                    }
                }
            }
            for r2 in 0..kc2 {
                let lo = f.as_ptr().add((panel * kc + 2 * r2) * NR);
                let has_hi = 2 * r2 + 1 < kc;
                let row = bh.as_mut_ptr().add(panel * at.panel + (r0 + r2) * at.row);
                for v in 0..NR / 16 {
                    let dst = row.add(v * at.col);
                    let l = _mm512_loadu_ps(lo.add(16 * v));
                    let h = if has_hi {
                        _mm512_loadu_ps(lo.add(NR + 16 * v))
                    } else {
                        zero
                    };
                    _mm512_storeu_si512(dst.cast(), pairs16(l, h));
                }
            }
        }
    }
}

/// The 8×48 bf16 micro-kernel: `C (= | +=) A·B` over `kc2` pairs, then on the last depth
/// block `+ bias`, `+ residual`, ReLU; stores `rows × cols` of the tile.
///
/// # Safety
/// AVX512-BF16 (with AVX512-BW) must be available; `a` holds `kc2·MR`, `b` `kc2·NR` words;
/// `c` (and `res` unless null) address `rows` rows of `cols` floats at stride `ldc`; `bias`
/// holds `MR` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
#[allow(clippy::too_many_arguments)]
unsafe fn micro(
    kc2: usize,
    a: *const u32,
    b: *const u32,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    first: bool,
    last: bool,
    bias: *const f32,
    res: *const f32,
    relu: bool,
) {
    use std::arch::x86_64::*;
    let m = tail_masks(cols);
    // Blocked summation, as the fp32 kernel (`conv_gemm::store_row` adds the earlier blocks).
    let mut acc = [[_mm512_setzero_ps(); 3]; MR];
    // SAFETY (whole body): pointers and extents as documented by the caller; masked loads and
    // stores touch only the valid `cols` lanes, rows past `rows` are never addressed; the
    // transmutes reinterpret 64-byte vectors of bf16 pairs.
    unsafe {
        for kk in 0..kc2 {
            let bp = b.add(kk * NR);
            let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(bp.cast()));
            let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(bp.add(16).cast()));
            let b2: __m512bh = std::mem::transmute(_mm512_loadu_si512(bp.add(32).cast()));
            let ap = a.add(kk * MR);
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(*ap.add(r) as i32));
                acc_r[0] = _mm512_dpbf16_ps(acc_r[0], av, b0);
                acc_r[1] = _mm512_dpbf16_ps(acc_r[1], av, b1);
                acc_r[2] = _mm512_dpbf16_ps(acc_r[2], av, b2);
            }
        }
        for (r, acc_r) in acc.iter().enumerate().take(rows) {
            let res_r = if res.is_null() { res } else { res.add(r * ldc) };
            store_row(
                *acc_r,
                c.add(r * ldc),
                &m,
                first,
                last,
                *bias.add(r),
                res_r,
                relu,
            );
        }
    }
}

/// The AMX kernel's epilogue: `out (= | +=) ctile`, then on the last depth block `+ bias`,
/// `+ residual`, ReLU; stores `rows × cols`.
///
/// # Safety
/// AVX-512F must be available; `ctile` holds MT·NR floats; `c` (and `res` unless null)
/// address `rows` rows of `cols` floats at stride `ldc`; `bias` holds `rows` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn store_tile(
    ctile: *const f32,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    first: bool,
    last: bool,
    bias: *const f32,
    res: *const f32,
    relu: bool,
) {
    use std::arch::x86_64::*;
    let m = tail_masks(cols);
    // SAFETY: extents as documented; `ctile` holds full NR-float rows.
    unsafe {
        for r in 0..rows {
            let t = ctile.add(r * NR);
            let acc = [
                _mm512_loadu_ps(t),
                _mm512_loadu_ps(t.add(16)),
                _mm512_loadu_ps(t.add(32)),
            ];
            let res_r = if res.is_null() { res } else { res.add(r * ldc) };
            store_row(
                acc,
                c.add(r * ldc),
                &m,
                first,
                last,
                *bias.add(r),
                res_r,
                relu,
            );
        }
    }
}

/// Non-x86 builds never call the AMX kernel (`bf16_kernel` is `Portable` there).
#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn store_tile(
    _ctile: *const f32,
    _c: *mut f32,
    _ldc: usize,
    _rows: usize,
    _cols: usize,
    _first: bool,
    _last: bool,
    _bias: *const f32,
    _res: *const f32,
    _relu: bool,
) {
    unreachable!("conv_bf16::store_tile without AMX")
}

/// Non-x86 builds never call the AVX512-BF16 kernel (`bf16_kernel` is `Portable` there).
#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn to_pairs(
    _f: &[f32],
    _bh: &mut [u32],
    _panels: usize,
    _kc: usize,
    _r0: usize,
    _prow: usize,
    _pad: bool,
    _at: PairLayout,
) {
    unreachable!("conv_bf16::to_pairs without AVX512-BF16")
}

/// Non-x86 builds never call the AVX512-BF16 kernel (`bf16_kernel` is `Portable` there).
#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn micro(
    _kc2: usize,
    _a: *const u32,
    _b: *const u32,
    _c: *mut f32,
    _ldc: usize,
    _rows: usize,
    _cols: usize,
    _first: bool,
    _last: bool,
    _bias: *const f32,
    _res: *const f32,
    _relu: bool,
) {
    unreachable!("conv_bf16::micro without AVX512-BF16")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weight_pairs_put_the_even_index_low_and_pad_odd_depths() {
        // cout 2, k 3: row 0 = [1, 2, 3], row 1 = [-1, 0.5, 4].
        let w = [1.0, 2.0, 3.0, -1.0, 0.5, 4.0];
        let p = PackedBf16::new(&w, None, 2, 3, Bf16Kernel::Avx512Bf16);
        assert_eq!(p.k2, 2);
        assert_eq!(p.a()[0], 0x4000_3F80); // (2, 1)
        assert_eq!(p.a()[1], 0x3F00_BF80); // (0.5, -1)
        assert_eq!(p.a()[MR], 0x0000_4040); // (0, 3)
        assert_eq!(p.a()[MR + 1], 0x0000_4080); // (0, 4)
        assert!(p.a()[2..MR].iter().all(|&v| v == 0));
        assert_eq!(depth_step_even(147), 74);
        assert_eq!(depth_step_even(9), 10.min(KC));
        assert_eq!(depth_step_even(2304) % 2, 0);
        // AMX: one 16 x 16 A tile per channel block and 16 pairs, rows of 16 pairs.
        let p = PackedBf16::new(&w, Some(&[0.5, 1.5]), 2, 3, Bf16Kernel::Amx);
        assert_eq!(p.a().len(), MT * KT);
        assert_eq!(&p.a()[..3], &[0x4000_3F80, 0x0000_4040, 0]);
        assert_eq!(&p.a()[KT..KT + 3], &[0x3F00_BF80, 0x0000_4080, 0]);
        assert_eq!(p.bias.len(), MT);
        assert_eq!(&p.bias[..3], &[0.5, 1.5, 0.0]);
        // 18 channels, 20 pairs: two channel blocks of two tiles each; channel 17's pair 19
        // sits in block 1, tile 1, row 1, column 3.
        let w: Vec<f32> = (0..18 * 40).map(|v| v as f32).collect();
        let p = PackedBf16::new(&w, None, 18, 40, Bf16Kernel::Amx);
        assert_eq!(p.a().len(), 2 * 2 * MT * KT);
        let at = ((2 + 1) * MT + 1) * KT + 3;
        assert_eq!(p.a()[at], pair(w[17 * 40 + 38], w[17 * 40 + 39]));
        assert_eq!(p.a()[at + 1], 0);
        assert_eq!(p.bias.len(), 2 * MT);
    }

    #[test]
    fn amx_blocks_keep_one_panel_of_the_whole_field_in_the_buffer() {
        // the stem (147 rows: 74 pairs) and a 1x1 on 64 channels: the largest block
        assert_eq!(amx_blocks(74), (80, NB));
        assert_eq!(amx_blocks(32), (32, NB));
        // layer3's 3x3 (2304 rows): four panels; layer4's (4608 rows): two
        assert_eq!(amx_blocks(1152), (1152, 4 * NR));
        assert_eq!(amx_blocks(2304), (2304, 2 * NR));
        // deeper than one panel of the buffer: depth blocks of whole tiles, one panel
        let (kd2, nb) = amx_blocks(6000);
        assert_eq!((kd2 % KT, nb), (0, NR));
        assert!(kd2 * NR <= AMX_BH && (kd2 + KT) * NR > AMX_BH);
    }
}
