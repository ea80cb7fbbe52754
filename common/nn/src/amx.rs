//! The AMX tile unit (`tdpbf16ps`: bf16 pairs in, fp32 sums): the tile configuration, the
//! per-thread begin / release, and one blocked tile kernel shared by the bf16 convolution
//! ([`crate::conv_bf16`]) and the bf16 linear ([`crate::linear_bf16`]). Stable `asm!`; callers
//! check [`crate::precision::amx`] (CPUID and Linux's tile-state permission) first.

/// Pairs (32 bf16 values) of one tile step.
pub(crate) const KT: usize = 16;
/// Row stride, in floats, of the C buffer [`amx_block`] stores into (three 16-column tiles).
pub(crate) const CT: usize = 48;
/// Floats of that C buffer: 32 rows of [`CT`].
pub(crate) const CTILE: usize = 32 * CT;

/// Where [`amx_accumulate`] reads its (one or two) A tiles.
#[derive(Clone, Copy, Debug)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))] // read by the x86 kernels only
pub(crate) struct ATiles {
    /// First row of each A tile at step 0.
    pub rows: [*const u32; 2],
    /// Bytes between a tile's rows.
    pub stride: usize,
    /// Words from one step's tile to the next.
    pub step: usize,
}

/// Where [`amx_accumulate`] reads its (up to three) B tiles.
#[derive(Clone, Copy, Debug)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))] // read by the x86 kernels only
pub(crate) struct BTiles {
    /// First row of each B tile at step 0.
    pub cols: [*const u32; 3],
    /// Bytes between a tile's rows.
    pub stride: usize,
    /// Words from one step's tile to the next.
    pub step: usize,
}

/// One cache line of bf16 pairs: packed operands are a `Vec` of these, so every AMX tile row
/// (64 bytes) lies in one line.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(64))]
pub(crate) struct Line(pub(crate) [u32; 16]);

/// The C buffer one [`amx_store`] writes (on a task's stack), 64-byte aligned.
#[repr(C, align(64))]
pub(crate) struct CBuf(pub(crate) [f32; CTILE]);

impl CBuf {
    /// A zeroed buffer.
    pub(crate) fn new() -> Self {
        Self([0.0; CTILE])
    }
}

/// `lo` and `hi` (16 floats each) rounded to bf16 (nearest-even) as 16 pair words: word `q`
/// holds `lo[q]` in its low half and `hi[q]` in its high half, as [`pair`] packs them.
///
/// # Safety
/// AVX512-BF16 (with AVX512-BW) must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(crate) unsafe fn pairs16(
    lo: std::arch::x86_64::__m512,
    hi: std::arch::x86_64::__m512,
) -> std::arch::x86_64::__m512i {
    use std::arch::x86_64::*;
    /// Lane 2q takes element q (the low row), lane 2q + 1 element 16 + q (the high row).
    const IDX: [i16; 32] = {
        let mut idx = [0i16; 32];
        let mut i = 0;
        while i < 32 {
            idx[i] = ((i / 2) + 16 * (i % 2)) as i16;
            i += 1;
        }
        idx
    };
    // SAFETY: `IDX` is 64 bytes; the transmute reinterprets 32 bf16 as 16 words.
    unsafe {
        let both: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
        _mm512_permutexvar_epi16(_mm512_loadu_si512(IDX.as_ptr().cast()), both)
    }
}

/// A pair of bf16 bit patterns in one word: `lo` (the even index) in the low half, as AMX and
/// `vdpbf16ps` read them.
pub(crate) fn pair(lo: f32, hi: f32) -> u32 {
    let bits = crate::precision::bf16_bits;
    u32::from(bits(lo)) | (u32::from(bits(hi)) << 16)
}

/// `lines` as words.
pub(crate) fn words(lines: &[Line]) -> &[u32] {
    // SAFETY: `Line` is `repr(C)` over 16 u32 with no padding (64 bytes): the lines are
    // `16 · len` contiguous, initialised u32 words.
    unsafe { std::slice::from_raw_parts(lines.as_ptr().cast::<u32>(), lines.len() * 16) }
}

/// `lines` as mutable words.
pub(crate) fn words_mut(lines: &mut [Line]) -> &mut [u32] {
    // SAFETY: as in `words`; the borrow is unique.
    unsafe { std::slice::from_raw_parts_mut(lines.as_mut_ptr().cast::<u32>(), lines.len() * 16) }
}

/// The 64-byte AMX tile configuration: palette 1, tiles 0..8 of 16 rows × 64 bytes (C: four
/// 16×16 fp32 tiles, A: two of 16 rows × 16 pairs, B: two of 16 pairs × 16 columns).
#[cfg(target_arch = "x86_64")]
#[repr(C, align(64))]
struct TileConfig([u8; 64]);

#[cfg(target_arch = "x86_64")]
const TILE_CONFIG: TileConfig = {
    let mut c = [0u8; 64];
    c[0] = 1;
    let mut t = 0;
    while t < 8 {
        c[16 + 2 * t] = 64; // bytes per row (u16, little-endian)
        c[48 + t] = 16; // rows
        t += 1;
    }
    TileConfig(c)
};

/// Loads [`TILE_CONFIG`] on this thread.
///
/// # Safety
/// AMX must be available and this process permitted the tile state.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn amx_begin() {
    // SAFETY: a valid 64-byte-aligned palette-1 configuration (caller: AMX present).
    unsafe {
        std::arch::asm!("ldtilecfg [{0}]", in(reg) TILE_CONFIG.0.as_ptr(), options(nostack));
    }
}

/// Releases this thread's tile state.
///
/// # Safety
/// AMX must be available.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn amx_end() {
    // SAFETY: TILERELEASE only returns the tiles to their init state.
    unsafe { std::arch::asm!("tilerelease", options(nostack, nomem)) };
}

/// One AMX block over `steps` tile steps with contiguous B tiles: [`amx_zero`], then
/// [`amx_accumulate`] with B tile `j` of step `s` at `b[j] + 256·s` words (rows 64 bytes
/// apart), then [`amx_store`] into `ctile`.
///
/// # Safety
/// As [`amx_accumulate`] and [`amx_store`].
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn amx_block(
    steps: usize,
    a: ATiles,
    b: [*const u32; 3],
    shape: [usize; 2],
    ctile: &mut [f32],
) {
    let b = BTiles {
        cols: b,
        stride: KT * 4,
        step: KT * 16,
    };
    // SAFETY: forwarded to the caller.
    unsafe {
        amx_zero();
        amx_accumulate(steps, a, b, shape);
        amx_store(shape, ctile);
    }
}

/// Zeroes the C tiles (tmm0..3).
///
/// # Safety
/// [`amx_begin`] ran on this thread.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn amx_zero() {
    // SAFETY: tiles 0..3 are configured (`TILE_CONFIG`).
    unsafe {
        std::arch::asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack, nomem)
        );
    }
}

/// `C[i][j] += Σ_s A_i(s) · B_j(s)` over `steps` tile steps for `i < shape[0]`, `j <
/// shape[1]` (2 × 2, 2 × 1, 1 × 2, 1 × 1 or 1 × 3), in fp32 from bf16 pairs. A tile `i` (16
/// rows × 16 pairs) of step `s` starts at `a.rows[i] + s·a.step` words, its rows `a.stride`
/// bytes apart; B tile `j` (16 pairs × 16 columns) at `b.cols[j] + s·b.step` words, its rows
/// `b.stride` bytes apart. C stays in tmm0..3 (`C[0][0]`, `C[0][1]`, `C[1][0]` or, in a 1 × 3
/// block, `C[0][2]`, `C[1][1]`); A tiles use tmm4..5, B tiles tmm5..7.
///
/// # Safety
/// [`amx_begin`] ran on this thread; the A and B tiles of every step lie in readable memory.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn amx_accumulate(steps: usize, a: ATiles, b: BTiles, shape: [usize; 2]) {
    let (sa, sb) = (a.stride, b.stride);
    let (a, bs) = ((a.rows, a.step), b);
    // SAFETY (whole body): extents as documented by the caller; tiles 0..7 are configured
    // 16 × 64 bytes (`TILE_CONFIG`).
    unsafe {
        for s in 0..steps {
            let (a0, a1) = (a.0[0].add(s * a.1), a.0[1].add(s * a.1));
            let (b0, b1, b2) = (
                bs.cols[0].add(s * bs.step),
                bs.cols[1].add(s * bs.step),
                bs.cols[2].add(s * bs.step),
            );
            match shape {
                [1, 3] => std::arch::asm!(
                    "tileloadd tmm4, [{a0} + {sa}*1]",
                    "tileloadd tmm6, [{b0} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tileloadd tmm7, [{b1} + {sb}*1]",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tileloadd tmm5, [{b2} + {sb}*1]",
                    "tdpbf16ps tmm2, tmm4, tmm5",
                    a0 = in(reg) a0,
                    b0 = in(reg) b0,
                    b1 = in(reg) b1,
                    b2 = in(reg) b2,
                    sb = in(reg) sb,
                    sa = in(reg) sa,
                    options(nostack, readonly)
                ),
                [2, 2] => std::arch::asm!(
                    "tileloadd tmm4, [{a0} + {sa}*1]",
                    "tileloadd tmm6, [{b0} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tileloadd tmm5, [{a1} + {sa}*1]",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tileloadd tmm7, [{b1} + {sb}*1]",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    a0 = in(reg) a0,
                    a1 = in(reg) a1,
                    b0 = in(reg) b0,
                    b1 = in(reg) b1,
                    sb = in(reg) sb,
                    sa = in(reg) sa,
                    options(nostack, readonly)
                ),
                [2, _] => std::arch::asm!(
                    "tileloadd tmm4, [{a0} + {sa}*1]",
                    "tileloadd tmm6, [{b0} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tileloadd tmm5, [{a1} + {sa}*1]",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    a0 = in(reg) a0,
                    a1 = in(reg) a1,
                    b0 = in(reg) b0,
                    sb = in(reg) sb,
                    sa = in(reg) sa,
                    options(nostack, readonly)
                ),
                [_, 2] => std::arch::asm!(
                    "tileloadd tmm4, [{a0} + {sa}*1]",
                    "tileloadd tmm6, [{b0} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tileloadd tmm7, [{b1} + {sb}*1]",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    a0 = in(reg) a0,
                    b0 = in(reg) b0,
                    b1 = in(reg) b1,
                    sb = in(reg) sb,
                    sa = in(reg) sa,
                    options(nostack, readonly)
                ),
                _ => std::arch::asm!(
                    "tileloadd tmm4, [{a0} + {sa}*1]",
                    "tileloadd tmm6, [{b0} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    a0 = in(reg) a0,
                    b0 = in(reg) b0,
                    sb = in(reg) sb,
                    sa = in(reg) sa,
                    options(nostack, readonly)
                ),
            }
        }
    }
}

/// Stores the C tiles of a `shape` block: `C[i][j]` at `ctile + 16·i·CT + 16·j` (row stride
/// [`CT`] floats; in a 1 × 3 block `C[0][2]` at `ctile + 32`).
///
/// # Safety
/// [`amx_begin`] ran on this thread; `ctile` holds [`CTILE`] floats.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn amx_store(shape: [usize; 2], ctile: &mut [f32]) {
    assert!(ctile.len() >= CTILE);
    let sc = CT * 4;
    let c = ctile.as_mut_ptr();
    // SAFETY: the four 16 × 64-byte stores stay within `ctile` (asserted).
    unsafe {
        // C(0, 2) of a 1 × 3 block sits in tmm2, where a 2 × 2 block keeps C(1, 0).
        let c1 = c.add(16);
        let c2 = if shape == [1, 3] {
            c.add(32)
        } else {
            c.add(16 * CT)
        };
        std::arch::asm!(
            "tilestored [{c0} + {s}*1], tmm0",
            "tilestored [{c1} + {s}*1], tmm1",
            "tilestored [{c2} + {s}*1], tmm2",
            "tilestored [{c3} + {s}*1], tmm3",
            c0 = in(reg) c,
            c1 = in(reg) c1,
            c2 = in(reg) c2,
            c3 = in(reg) c.add(16 * CT + 16),
            s = in(reg) sc,
            options(nostack)
        );
    }
}

/// Non-x86 builds never call the AMX kernel (`bf16_kernel` is `Portable` there).
#[cfg(not(target_arch = "x86_64"))]
pub(crate) unsafe fn amx_begin() {
    unreachable!("amx::amx_begin without AMX")
}

/// Non-x86 builds never call the AMX kernel (`bf16_kernel` is `Portable` there).
#[cfg(not(target_arch = "x86_64"))]
pub(crate) unsafe fn amx_zero() {
    unreachable!("amx::amx_zero without AMX")
}

/// Non-x86 builds never call the AMX kernel (`bf16_kernel` is `Portable` there).
#[cfg(not(target_arch = "x86_64"))]
pub(crate) unsafe fn amx_accumulate(_steps: usize, _a: ATiles, _b: BTiles, _shape: [usize; 2]) {
    unreachable!("amx::amx_accumulate without AMX")
}

/// Non-x86 builds never call the AMX kernel (`bf16_kernel` is `Portable` there).
#[cfg(not(target_arch = "x86_64"))]
pub(crate) unsafe fn amx_store(_shape: [usize; 2], _ctile: &mut [f32]) {
    unreachable!("amx::amx_store without AMX")
}

/// Non-x86 builds never call the AMX kernel (`bf16_kernel` is `Portable` there).
#[cfg(not(target_arch = "x86_64"))]
pub(crate) unsafe fn amx_end() {
    unreachable!("amx::amx_end without AMX")
}

/// Non-x86 builds never call the AMX kernel (`bf16_kernel` is `Portable` there).
#[cfg(not(target_arch = "x86_64"))]
pub(crate) unsafe fn amx_block(
    _steps: usize,
    _a: ATiles,
    _b: [*const u32; 3],
    _shape: [usize; 2],
    _c: &mut [f32],
) {
    unreachable!("amx::amx_block without AMX")
}
