//! Convolution as a packed GEMM on AVX-512 (or AVX2 + FMA) with a fused epilogue.
//!
//! `out[img][co][p] = act(Σ_r W[co][r] · X̂[img][r][p] + bias[co] (+ residual[img][co][p]))`
//! where `r = (ci, i, j)` runs over the receptive field and `p` over the output positions.
//! The weights are packed once at load into 8-row micro-panels (`[co/8][K][8]`); the im2col
//! matrix `X̂` is never materialised: each thread packs only a `KC × NB` block of it straight
//! from the CHW input into 48-column micro-panels (L2-resident), and an 8×48 register-blocked
//! micro-kernel (24 zmm accumulators) multiplies it. Bias, residual add (or, accumulating, the
//! output's own values: the residual in place) and ReLU are applied to the accumulators before
//! the single store. Work is split over (image, position block, channel
//! block) tasks on the crate's persistent pool; nothing is allocated per call.
//!
//! The micro-kernel is picked once per process ([`kernel`]): the 8×48 AVX-512 one, or on
//! x86-64 CPUs without AVX-512 its AVX2 + FMA twin ([`crate::conv_gemm_avx2`], the same
//! packing and tile as four 4×24 sub-tiles, the same bits). The twin for tests is
//! `Conv2d::forward_reference` (direct loops, f64 accumulation); on CPUs with neither (and
//! off x86-64) `Conv2d` keeps its portable im2col + GEMM path.

use crate::parallel::{self, SyncPtr};

/// Rows (output channels) of a micro-tile.
pub(crate) const MR: usize = 8;
/// Columns (output positions) of a micro-tile: three 16-lane vectors.
pub(crate) const NR: usize = 48;
/// Depth of a packed block of the receptive field: a channel block's `MR × KC` weights (4 KiB)
/// stay in L1 while the block's `KC × NR` input micro-panels (24 KiB each) stream from L2.
pub(crate) const KC: usize = 128;
/// Output bytes per image above which [`micro`] prefetches its tile (a core's L2 on the
/// machine it was measured on).
const PREFETCH_ABOVE_BYTES: usize = 2 << 20;
/// Output positions of one task's packed block (16 micro-panels: a `KC × NB` block is 384 KiB,
/// L2-resident; 4 panels made each output row's runs too short for the prefetcher).
pub(crate) const NB: usize = 16 * NR;
/// The smallest position block [`TaskGrid`] makes to give every thread work (4 panels).
const MIN_NB: usize = 4 * NR;

/// Receptive fields up to this deep run as one depth block in [`conv`] (the 7×7 stem's 147:
/// its large output is then stored once instead of stored, reloaded and stored again; its
/// `KC_ONE × NR` panels are 30 KiB).
const KC_ONE: usize = 160;

/// Depth of each packed block: `k` split evenly into blocks of at most [`KC`] (so no short
/// last block, e.g. the stem's 147 = 74 + 73 rather than 128 + 19).
pub(crate) fn depth_step(k: usize) -> usize {
    k.div_ceil(k.div_ceil(KC).max(1)).max(1)
}

/// How one packed conv call splits into pool tasks: each task is one image's block of at most
/// [`NB`] output positions and a chunk of its micro-panel rows (output channels). Where there
/// are fewer (image, block) units than four per thread, the positions split into more, smaller
/// blocks first (down to [`MIN_NB`]: a 44 x 80 map on its own takes 8 blocks of 480, and its
/// 3x3/2 conv runs 1.17x faster than as 5 blocks in 2 channel chunks), then the channels, at
/// least 64 per chunk (each chunk packs its input block again).
#[derive(Clone, Copy, Debug)]
pub(crate) struct TaskGrid {
    p: usize,
    pblocks: usize,
    /// Positions per block (a multiple of [`NR`], at most [`NB`]).
    pstep: usize,
    mblocks: usize,
    mchunks: usize,
    tasks: usize,
}

/// One task of a [`TaskGrid`]: image `img`, positions `p0..p0 + nb`, micro-panel rows
/// `m_lo..m_hi`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct ConvTask {
    pub img: usize,
    pub p0: usize,
    pub nb: usize,
    pub m_lo: usize,
    pub m_hi: usize,
}

impl TaskGrid {
    /// The grid of `n` images of `p` output positions and `mblocks` micro-panels of `mr`
    /// channels, for `threads` threads.
    pub(crate) fn new(n: usize, p: usize, mblocks: usize, mr: usize, threads: usize) -> Self {
        Self::with_block(n, p, mblocks, mr, threads, NB)
    }

    /// [`TaskGrid::new`] with position blocks of at most `nb_max` (a multiple of [`NR`],
    /// at least [`NR`]) instead of [`NB`].
    pub(crate) fn with_block(
        n: usize,
        p: usize,
        mblocks: usize,
        mr: usize,
        threads: usize,
        nb_max: usize,
    ) -> Self {
        let want = 4 * threads;
        let mut pblocks = p.div_ceil(nb_max);
        if threads > 1 && n * pblocks < want {
            // more, smaller position blocks rather than channel chunks (each chunk packs its
            // block again), down to blocks of MIN_NB positions
            pblocks = pblocks.max(want.div_ceil(n).min(p / MIN_NB.min(nb_max)));
        }
        let pstep = p.div_ceil(pblocks.max(1)).next_multiple_of(NR).min(nb_max);
        let pblocks = p.div_ceil(pstep);
        let units = n * pblocks;
        let mchunks = if threads > 1 && units < want {
            want.div_ceil(units).min(mblocks * mr / 64).max(1)
        } else {
            1
        };
        Self {
            p,
            pblocks,
            pstep,
            mblocks,
            mchunks,
            tasks: units * mchunks,
        }
    }

    /// Tasks of the call.
    pub(crate) fn tasks(&self) -> usize {
        self.tasks
    }

    /// Task `t`, or None where its channel chunk is empty (more chunks than micro-panels).
    pub(crate) fn task(&self, t: usize) -> Option<ConvTask> {
        let (unit, mc) = (t / self.mchunks, t % self.mchunks);
        let (img, pb) = (unit / self.pblocks, unit % self.pblocks);
        let p0 = pb * self.pstep;
        let mstep = self.mblocks.div_ceil(self.mchunks);
        let m_lo = (mc * mstep).min(self.mblocks);
        let m_hi = ((mc + 1) * mstep).min(self.mblocks);
        (m_lo < m_hi).then_some(ConvTask {
            img,
            p0,
            nb: self.pstep.min(self.p - p0),
            m_lo,
            m_hi,
        })
    }
}

/// What a packed conv adds to its sums besides the bias, before the ReLU.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Residual<'a> {
    /// Nothing.
    None,
    /// A buffer laid out like the output (a ResNet block's separate identity).
    Add(&'a [f32]),
    /// The output's own values: the residual is already in place, the sums start from it.
    InPlace,
}

impl<'a> Residual<'a> {
    /// The separate buffer, if any.
    pub(crate) fn buffer(self) -> Option<&'a [f32]> {
        match self {
            Residual::Add(r) => Some(r),
            Residual::None | Residual::InPlace => None,
        }
    }

    /// Whether the sums start from the output's values.
    pub(crate) fn in_place(self) -> bool {
        matches!(self, Residual::InPlace)
    }
}

/// Geometry of one convolution (one image).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Geom {
    pub cin: usize,
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub oh: usize,
    pub ow: usize,
}

impl Geom {
    pub(crate) fn k(&self) -> usize {
        self.cin * self.kh * self.kw
    }
    pub(crate) fn p(&self) -> usize {
        self.oh * self.ow
    }
}

/// Weights packed for the micro-kernel: `a[(mb·K + r)·MR + i] = W[mb·MR + i][r]` (0-padded rows)
/// and the bias padded to whole micro-panels.
#[derive(Clone, Debug)]
pub(crate) struct Packed {
    a: Vec<f32>,
    bias: Vec<f32>,
    cout: usize,
}

/// The micro-kernel this CPU runs the packed convolution on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Kernel {
    /// 8×48 on 24 zmm accumulators (AVX-512F).
    Avx512,
    /// Four 4×24 sub-tiles on 12 ymm accumulators (AVX2 + FMA, no AVX-512).
    Avx2Fma,
}

/// This CPU's packed micro-kernel, or None (no AVX2 + FMA, or not x86-64: the portable path
/// runs). std caches the feature bits: a call is a load and a test.
pub(crate) fn kernel() -> Option<Kernel> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            Some(Kernel::Avx512)
        } else if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            Some(Kernel::Avx2Fma)
        } else {
            None
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        None
    }
}

/// Whether this CPU runs the packed kernel ([`kernel`]).
pub(crate) fn available() -> bool {
    kernel().is_some()
}

impl Packed {
    /// Packs `weight [cout, k]` (row-major) and `bias [cout]` (none = 0).
    pub(crate) fn new(weight: &[f32], bias: Option<&[f32]>, cout: usize, k: usize) -> Self {
        let mblocks = cout.div_ceil(MR);
        let mut a = vec![0.0; mblocks * k * MR];
        for co in 0..cout {
            let (mb, i) = (co / MR, co % MR);
            for r in 0..k {
                a[(mb * k + r) * MR + i] = weight[co * k + r];
            }
        }
        let mut b = vec![0.0; mblocks * MR];
        if let Some(bias) = bias {
            b[..cout].copy_from_slice(&bias[..cout]);
        }
        Self { a, bias: b, cout }
    }

    /// Floats of per-thread packing scratch one call needs.
    pub(crate) fn scratch_per_thread() -> usize {
        KC.max(KC_ONE) * NB
    }
}

/// Packs rows `kb..kb+kc` of image `x`'s im2col matrix for positions `p0..p0+nb` into
/// micro-panels: `dst[(panel·kc + kk)·NR + q]` (positions past `nb` are 0).
pub(crate) fn pack_b(
    g: &Geom,
    x: &[f32],
    kb: usize,
    kc: usize,
    p0: usize,
    nb: usize,
    dst: &mut [f32],
) {
    let (h, w, ow, s) = (g.h, g.w, g.ow, g.stride);
    let pointwise = g.kh == 1 && g.kw == 1 && s == 1 && g.pad == 0;
    let panels = nb.div_ceil(NR);
    for kk in 0..kc {
        let r = kb + kk;
        let (ci, i, j) = (r / (g.kh * g.kw), (r / g.kw) % g.kh, r % g.kw);
        let plane = &x[ci * h * w..(ci + 1) * h * w];
        for panel in 0..panels {
            let row = &mut dst[(panel * kc + kk) * NR..(panel * kc + kk + 1) * NR];
            let q0 = p0 + panel * NR;
            let len = NR.min(p0 + nb - q0);
            row[len..].fill(0.0);
            if pointwise {
                row[..len].copy_from_slice(&plane[q0..q0 + len]);
                continue;
            }
            let mut p = q0;
            while p < q0 + len {
                let (oy, ox) = (p / ow, p % ow);
                let run = (q0 + len - p).min(ow - ox);
                let seg = &mut row[p - q0..p - q0 + run];
                p += run;
                let iy = (oy * s + i) as isize - g.pad as isize;
                if iy < 0 || iy >= h as isize {
                    seg.fill(0.0);
                    continue;
                }
                let src = &plane[iy as usize * w..(iy as usize + 1) * w];
                let ix0 = (ox * s + j) as isize - g.pad as isize;
                if s == 1 {
                    // valid t: 0 <= ix0 + t < w
                    let lo = (-ix0).clamp(0, run as isize) as usize;
                    let hi = (w as isize - ix0).clamp(lo as isize, run as isize) as usize;
                    seg[..lo].fill(0.0);
                    let a = (ix0 + lo as isize) as usize;
                    seg[lo..hi].copy_from_slice(&src[a..a + (hi - lo)]);
                    seg[hi..].fill(0.0);
                } else {
                    // valid t: 0 <= ix0 + t·s < w
                    let (si, wi, ri) = (s as isize, w as isize, run as isize);
                    let lo = ((-ix0).max(0) + si - 1) / si;
                    let hi = ((wi - ix0).max(0) + si - 1) / si;
                    let (lo, hi) = (lo.min(ri) as usize, hi.clamp(lo.min(ri), ri) as usize);
                    seg[..lo].fill(0.0);
                    if hi > lo {
                        let a = (ix0 + (lo * s) as isize) as usize;
                        strided_copy(&src[a..], s, &mut seg[lo..hi]);
                    }
                    seg[hi..].fill(0.0);
                }
            }
        }
    }
}

/// `dst[t] = src[t·s]` for every `t` (`src` holds at least `(dst.len() − 1)·s + 1` values):
/// the strided gather of a stride-`s` conv's im2col rows, vectorised for stride 2.
///
/// # Panics
/// If `src` is too short.
fn strided_copy(src: &[f32], s: usize, dst: &mut [f32]) {
    let n = dst.len();
    assert!(
        n == 0 || src.len() > (n - 1) * s,
        "strided_copy: source too short"
    );
    #[cfg(target_arch = "x86_64")]
    let done = match (s, kernel()) {
        // SAFETY: AVX-512F is present; the kernel reads `src[..2·done]` only (it stops
        // where a 32-float load would pass the end) and writes `dst[..done]`.
        (2, Some(Kernel::Avx512)) => unsafe { stride2_avx512(src, dst) },
        // SAFETY: AVX2 is present (AVX2 + FMA kernel); as above with 16-float loads.
        (2, Some(Kernel::Avx2Fma)) => unsafe { crate::conv_gemm_avx2::stride2(src, dst) },
        _ => 0,
    };
    #[cfg(not(target_arch = "x86_64"))]
    let done = 0;
    for (d, v) in dst[done..]
        .iter_mut()
        .zip(src[done * s..].iter().step_by(s))
    {
        *d = *v;
    }
}

/// The stride-2 gather on AVX-512: two 16-float loads deinterleaved into 16 outputs by one
/// permute. Returns how many outputs it wrote (a multiple of 16; the caller does the rest).
///
/// # Safety
/// AVX-512F must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn stride2_avx512(src: &[f32], dst: &mut [f32]) -> usize {
    use std::arch::x86_64::*;
    let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let mut t = 0;
    while t + 16 <= dst.len() && 2 * t + 32 <= src.len() {
        // SAFETY: `src[2t..2t+32]` and `dst[t..t+16]` are in bounds (loop condition).
        unsafe {
            let a = _mm512_loadu_ps(src.as_ptr().add(2 * t));
            let b = _mm512_loadu_ps(src.as_ptr().add(2 * t + 16));
            _mm512_storeu_ps(dst.as_mut_ptr().add(t), _mm512_permutex2var_ps(a, even, b));
        }
        t += 16;
    }
    t
}

/// One call of the packed convolution; see the module docs. `x [n, cin, h, w]`,
/// `out [n, cout, oh, ow]`, a [`Residual::Add`] buffer like `out`. `pack` must hold
/// `threads · Packed::scratch_per_thread()` floats for `threads = parallel::num_threads()`.
///
/// # Panics
/// If the kernel is not [`available`] or a buffer is too short (callers check first).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv(
    g: &Geom,
    wts: &Packed,
    x: &[f32],
    n: usize,
    out: &mut [f32],
    residual: Residual<'_>,
    relu: bool,
    pack: &mut [f32],
    threads: usize,
) {
    let kernel = kernel().expect("conv_gemm: neither AVX-512F nor AVX2 + FMA available");
    let (accumulate, residual) = (residual.in_place(), residual.buffer());
    let (k, p, cout) = (g.k(), g.p(), wts.cout);
    let in_len = g.cin * g.h * g.w;
    assert!(x.len() >= n * in_len && out.len() >= n * cout * p);
    if let Some(r) = residual {
        assert!(r.len() >= n * cout * p);
    }
    assert!(pack.len() >= threads.max(1) * Packed::scratch_per_thread());
    if n == 0 || p == 0 || cout == 0 {
        return;
    }
    let grid = TaskGrid::new(n, p, cout.div_ceil(MR), MR, threads);
    // An image's output larger than a core's L2 (2 MiB here) is not in cache when a tile is
    // stored: prefetch each tile's rows (measured: the 88x160 1x1 convs with a residual 1.46x
    // faster, the small late-stage maps, whose outputs stay cached, 0.95x with it).
    let prefetch = cout * p * 4 > PREFETCH_ABOVE_BYTES;
    let outp = SyncPtr(out.as_mut_ptr());
    let packp = SyncPtr(pack.as_mut_ptr());
    let per = Packed::scratch_per_thread();
    let task = |t: usize, thread: usize| {
        let Some(c) = grid.task(t) else {
            return;
        };
        let (img, p0, nb) = (c.img, c.p0, c.nb);
        let (o, pk) = (outp, packp);
        // SAFETY: each pool thread index owns its own `per`-float slice of `pack`.
        let buf = unsafe { std::slice::from_raw_parts_mut(pk.0.add(thread * per), per) };
        let ximg = &x[img * in_len..(img + 1) * in_len];
        let panels = nb.div_ceil(NR);
        let kstep = if k <= KC_ONE { k } else { depth_step(k) };
        let mut kb = 0;
        while kb < k {
            let kc = kstep.min(k - kb);
            pack_b(g, ximg, kb, kc, p0, nb, buf);
            // Channel block outer, positions inner: each output (and residual) row is then
            // written in one run of `nb` positions, a stream the hardware prefetcher follows,
            // instead of 4 short pieces for every channel in turn (1x1 convs with a residual
            // on the 88 x 160 maps 1.3-1.45x faster, measured in `bench_conv`); the `KC × NB`
            // block is read from L2 once per channel block, the `MR × KC` weights stay in L1.
            for mb in c.m_lo..c.m_hi {
                let rows = MR.min(cout - mb * MR);
                let a = &wts.a[(mb * k + kb) * MR..(mb * k + kb + kc) * MR];
                let bias = &wts.bias[mb * MR..(mb + 1) * MR];
                for panel in 0..panels {
                    let cols = NR.min(nb - panel * NR);
                    let b = &buf[panel * kc * NR..(panel + 1) * kc * NR];
                    let c_off = (img * cout + mb * MR) * p + p0 + panel * NR;
                    let res = residual.map(|r| &r[c_off..]);
                    // SAFETY: the tile (rows × cols at row stride p from c_off) lies inside
                    // `out` (asserted lengths) and belongs to this task alone (tasks cover
                    // disjoint (image, positions, channel-block) ranges); `kernel` was detected.
                    unsafe {
                        micro(
                            kernel,
                            kc,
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
                            prefetch,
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

/// `c[co·ldc + q] = Σ_r A[co][r] · b[r·NR + q]` for one packed `[k × NR]` panel `b` and every
/// output channel of `wts` (no bias or epilogue); stores `cols` columns of each row.
///
/// # Panics
/// If the kernel is not [`available`] or a buffer is too short.
pub(crate) fn gemm_panel(
    wts: &Packed,
    b: &[f32],
    k: usize,
    c: &mut [f32],
    ldc: usize,
    cols: usize,
) {
    let kernel = kernel().expect("conv_gemm: neither AVX-512F nor AVX2 + FMA available");
    let cout = wts.cout;
    assert!(b.len() >= k * NR && cols <= NR && cols <= ldc && c.len() >= cout * ldc);
    assert!(wts.a.len() >= cout.div_ceil(MR) * k * MR);
    let zeros = [0.0f32; MR];
    let kstep = depth_step(k);
    let mut kb = 0;
    while kb < k {
        let kc = kstep.min(k - kb);
        for mb in 0..cout.div_ceil(MR) {
            let rows = MR.min(cout - mb * MR);
            let a = &wts.a[(mb * k + kb) * MR..(mb * k + kb + kc) * MR];
            // SAFETY: `rows` rows of `cols` floats at stride `ldc` from row `mb·MR` lie inside
            // `c` (asserted); `a`/`b` hold `kc` steps; `kernel` was detected.
            unsafe {
                micro(
                    kernel,
                    kc,
                    a.as_ptr(),
                    b[kb * NR..].as_ptr(),
                    c.as_mut_ptr().add(mb * MR * ldc),
                    ldc,
                    rows,
                    cols,
                    kb == 0,
                    false,
                    zeros.as_ptr(),
                    std::ptr::null(),
                    false,
                    false,
                );
            }
        }
        kb += kc;
    }
}

/// [`micro_avx512`] or its AVX2 + FMA twin, as `kernel` says.
///
/// # Safety
/// `kernel` must have been detected on this CPU ([`kernel`]); the rest as [`micro_avx512`].
#[allow(clippy::too_many_arguments)]
#[inline]
unsafe fn micro(
    kernel: Kernel,
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    first: bool,
    last: bool,
    bias: *const f32,
    res: *const f32,
    relu: bool,
    prefetch: bool,
) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the kernel's features were detected (caller), extents as documented.
    unsafe {
        match kernel {
            Kernel::Avx512 => micro_avx512(
                kc, a, b, c, ldc, rows, cols, first, last, bias, res, relu, prefetch,
            ),
            Kernel::Avx2Fma => crate::conv_gemm_avx2::micro(
                kc, a, b, c, ldc, rows, cols, first, last, bias, res, relu, prefetch,
            ),
        };
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (
            kernel, kc, a, b, c, ldc, rows, cols, first, last, bias, res, relu, prefetch,
        );
        unreachable!("conv_gemm::micro off x86-64 ([`kernel`] is None there)")
    }
}

/// The 8×48 micro-kernel: `C (= | +=) A·B`, then on the last depth block `+ bias`,
/// `+ residual`, ReLU; stores `rows × cols` of the tile. With `prefetch` it first asks for
/// the tile's output and residual rows ([`prefetch_tile`]).
///
/// # Safety
/// AVX-512F must be available; `a` holds `kc·MR`, `b` `kc·NR` floats; `c` (and `res` unless
/// null) address `rows` rows of `cols` floats at stride `ldc`; `bias` holds `MR` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn micro_avx512(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    first: bool,
    last: bool,
    bias: *const f32,
    res: *const f32,
    relu: bool,
    prefetch: bool,
) {
    use std::arch::x86_64::*;
    let m = tail_masks(cols);
    // Each depth block sums from zero and is then added to the blocks before it (blocked
    // summation, as BLAS does): the rounding grows with `k/kc + kc`, not with `k` as one long
    // chain through every block would. Default parity's worst key (`f1.det.final_embed`,
    // docs/parity-and-benchmarks.md): direct 9.8e-5 as a chain, 8.5e-5 blocked.
    let mut acc = [[_mm512_setzero_ps(); 3]; MR];
    // SAFETY (whole body): pointers and extents as documented by the caller; masked loads and
    // stores touch only the valid `cols` lanes, rows past `rows` are never addressed.
    unsafe {
        if prefetch {
            prefetch_tile(c, ldc, rows, if last { res } else { std::ptr::null() });
        }
        for kk in 0..kc {
            let bp = b.add(kk * NR);
            let b0 = _mm512_loadu_ps(bp);
            let b1 = _mm512_loadu_ps(bp.add(16));
            let b2 = _mm512_loadu_ps(bp.add(32));
            let ap = a.add(kk * MR);
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*ap.add(r));
                acc_r[0] = _mm512_fmadd_ps(av, b0, acc_r[0]);
                acc_r[1] = _mm512_fmadd_ps(av, b1, acc_r[1]);
                acc_r[2] = _mm512_fmadd_ps(av, b2, acc_r[2]);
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

/// Starts loading a micro-tile's output rows (for writing) and its residual rows (unless
/// null) while the depth loop runs: a tile's rows lie in `rows` different channel planes,
/// so the hardware prefetcher does not see them coming, and the epilogue's loads and the
/// stores' read-for-ownership would otherwise stall on memory (the 1×1 convs with a short
/// depth and a residual wait on them most). The addresses are computed with wrapping
/// arithmetic and only prefetched, never dereferenced: a tail tile's line past the end of the
/// buffer is harmless.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn prefetch_tile(c: *const f32, ldc: usize, rows: usize, res: *const f32) {
    use std::arch::x86_64::{_MM_HINT_ET0, _MM_HINT_T0, _mm_prefetch};
    for r in 0..rows {
        let row = c.wrapping_add(r * ldc).cast::<i8>();
        for line in [0, 64, 128, 191] {
            // SAFETY: a prefetch is a hint: it never faults and has no other effect.
            unsafe { _mm_prefetch::<_MM_HINT_ET0>(row.wrapping_add(line)) };
        }
        if !res.is_null() {
            let rrow = res.wrapping_add(r * ldc).cast::<i8>();
            for line in [0, 64, 128, 191] {
                // SAFETY: as above.
                unsafe { _mm_prefetch::<_MM_HINT_T0>(rrow.wrapping_add(line)) };
            }
        }
    }
}

/// Lane masks of a micro-tile row's three 16-float vectors when `cols` of its [`NR`] columns
/// are valid.
#[cfg(target_arch = "x86_64")]
pub(crate) fn tail_masks(cols: usize) -> [std::arch::x86_64::__mmask16; 3] {
    std::array::from_fn(|v| {
        let valid = cols.saturating_sub(16 * v).min(16);
        ((1u32 << valid) - 1) as std::arch::x86_64::__mmask16
    })
}

/// The epilogue every micro-kernel (fp32, AVX512-BF16, AMX) shares for one output row: the
/// row's depth-block sum `acc` plus the earlier blocks already in `row` (unless `first`:
/// blocked summation), then on the last depth block `+ bias`, `+ res_row` (unless null) and
/// ReLU; stored under the masks `m`.
///
/// # Safety
/// AVX-512F must be available; `row` (and `res_row` unless null) address the valid lanes of
/// `m`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn store_row(
    acc: [std::arch::x86_64::__m512; 3],
    row: *mut f32,
    m: &[std::arch::x86_64::__mmask16; 3],
    first: bool,
    last: bool,
    bias: f32,
    res_row: *const f32,
    relu: bool,
) {
    use std::arch::x86_64::*;
    // SAFETY: extents as documented by the caller; masked loads and stores touch only the
    // valid lanes.
    unsafe {
        for (v, &a) in acc.iter().enumerate() {
            let mut y = a;
            if !first {
                y = _mm512_add_ps(_mm512_maskz_loadu_ps(m[v], row.add(16 * v)), y);
            }
            if last {
                y = _mm512_add_ps(y, _mm512_set1_ps(bias));
                if !res_row.is_null() {
                    y = _mm512_add_ps(y, _mm512_maskz_loadu_ps(m[v], res_row.add(16 * v)));
                }
                if relu {
                    // (zero first: MAXPS returns its second operand on NaN, so NaN propagates
                    // as in torch)
                    y = _mm512_max_ps(_mm512_setzero_ps(), y);
                }
            }
            _mm512_mask_storeu_ps(row.add(16 * v), m[v], y);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_grid_covers_every_position_and_channel_block_once() {
        for &(n, p, mblocks, mr, threads) in &[
            (1, 220, 64, 8, 2),
            (6, 220, 64, 8, 2),
            (1, 14080, 8, 8, 2),
            (1, 3520, 16, 8, 2),
            (2, 50, 3, 16, 4),
            (1, 1, 1, 8, 1),
        ] {
            let grid = TaskGrid::new(n, p, mblocks, mr, threads);
            let mut hits = vec![0u8; n * p * mblocks];
            for t in 0..grid.tasks() {
                if let Some(c) = grid.task(t) {
                    for q in c.p0..c.p0 + c.nb {
                        for m in c.m_lo..c.m_hi {
                            hits[(c.img * p + q) * mblocks + m] += 1;
                        }
                    }
                }
            }
            assert!(
                hits.iter().all(|&h| h == 1),
                "{n} x {p} positions, {mblocks} blocks"
            );
        }
        // a small late-stage map on two threads splits its channels, at least 64 per chunk
        let g = TaskGrid::new(1, 220, 64, 8, 2);
        assert_eq!(g.tasks(), 2 * 4);
        // one 44 x 80 map: 8 position blocks of 480 (the last 160), no channel split
        let g = TaskGrid::new(1, 3520, 16, 8, 2);
        let tasks: Vec<ConvTask> = (0..g.tasks()).filter_map(|t| g.task(t)).collect();
        assert_eq!(tasks.len(), 8);
        assert!(tasks.iter().all(|c| (c.m_lo, c.m_hi) == (0, 16)));
        assert_eq!(tasks[7].nb, 3520 - 7 * 480);
        // a smaller block cap (the AMX kernel's deep receptive fields): blocks of at most 2 panels
        let g = TaskGrid::with_block(6, 220, 32, 16, 2, 2 * NR);
        let tasks: Vec<ConvTask> = (0..g.tasks()).filter_map(|t| g.task(t)).collect();
        assert_eq!(tasks.len(), 6 * 3);
        assert!(tasks.iter().all(|c| c.nb <= 2 * NR && c.p0 % (2 * NR) == 0));
    }

    #[test]
    fn strided_copy_gathers_every_sth_value() {
        let src: Vec<f32> = (0..200).map(|v| v as f32).collect();
        for s in [2, 3] {
            for n in [0, 1, 15, 16, 17, 33, 64] {
                // the shortest source this length allows, and a longer one
                for len in [(n.max(1) - 1) * s + 1, src.len()] {
                    let mut dst = vec![-1.0; n];
                    strided_copy(&src[..len], s, &mut dst);
                    let want: Vec<f32> = (0..n).map(|t| (t * s) as f32).collect();
                    assert_eq!(dst, want, "stride {s}, {n} values from {len}");
                }
            }
        }
    }
}
