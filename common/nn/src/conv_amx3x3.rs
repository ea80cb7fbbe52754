//! The 3×3 stride-1 padding-1 convolution on AMX tiles as an implicit GEMM: no im2col.
//!
//! Each call first converts its input once into a padded, channel-pair-blocked bf16 copy,
//! `xb[img][row][cb][r][col]` = the pair (channel `32·cb + 2r`, channel `32·cb + 2r + 1`) at
//! input pixel (`row − 1`, `col − 1`), zero outside the image (`col` runs to `w + 18`, so a
//! 16-column tile that starts in the last columns stays inside the copy). Then a B tile — 16
//! pairs × 16 output positions — of kernel offset (ky, kx), channel block `cb` and output
//! row `y`, columns `x0..x0 + 16`, is simply 16 rows of 16 consecutive words of that copy:
//! `xb[img][y + ky][cb][0..16][x0 + kx..]`, rows `w + 18` words apart. The weights are packed
//! once as contiguous A tiles in the same order (offset-major, then channel block). Per output
//! row and 32 output columns, 2 × 2 tile blocks (32 channels × 32 positions) accumulate over
//! the 9 offsets × `cin/32` blocks in the tile unit and go once through the bf16 kernel's
//! epilogue (bias, residual, ReLU). Against the im2col path ([`crate::conv_bf16`]) this
//! removes the nine-fold fp32 pack and its conversion; the products and their fp32 sums are
//! the same bf16 values in another order (the twin is the portable bf16 path).
//!
//! Taken where AMX is available, `cin` is a multiple of 32 and the map is at least one tile
//! wide (the ResNet 3x3 convs and the FPN's output convs).

#[cfg(target_arch = "x86_64")]
use crate::amx::pairs16;
use crate::amx::{
    ATiles, BTiles, CBuf, CT, KT, Line, amx_accumulate, amx_begin, amx_end, amx_store, amx_zero,
    pair, words, words_mut,
};
use crate::conv_bf16::store_tile;
use crate::conv_gemm::Residual;
use crate::parallel::{self, SyncPtr};

/// Output channels per A tile.
const MT: usize = 16;
/// Channels per block (one tile step: 16 pairs).
const CB: usize = 2 * KT;
/// Columns of right padding past the image in the converted copy.
const RIGHT_PAD: usize = 17;

/// A 3×3 conv's weights as AMX A tiles, `[⌈cout/16⌉][9][cin/32][16][16]` pairs.
#[derive(Clone, Debug)]
pub(crate) struct Packed3x3 {
    a: Vec<Line>,
    bias: Vec<f32>,
    cin: usize,
    cout: usize,
}

impl Packed3x3 {
    /// Packs `weight [cout, cin, 3, 3]` (row-major, bf16-rounded or not: rounded here) and
    /// `bias [cout]`; None unless `cin` is a positive multiple of 32.
    pub(crate) fn new(
        weight: &[f32],
        bias: Option<&[f32]>,
        cout: usize,
        cin: usize,
    ) -> Option<Self> {
        if cin == 0 || !cin.is_multiple_of(CB) {
            return None;
        }
        let (mblocks, steps) = (cout.div_ceil(MT), 9 * cin / CB);
        let mut lines = vec![Line([0; 16]); mblocks * steps * MT * KT / 16];
        let a = words_mut(&mut lines);
        for co in 0..cout {
            let (mb, i) = (co / MT, co % MT);
            for o in 0..9 {
                for c in (0..cin).step_by(2) {
                    let at = |ch: usize| weight[(co * cin + ch) * 9 + o];
                    let step = o * (cin / CB) + c / CB;
                    let j = (c % CB) / 2;
                    a[((mb * steps + step) * MT + i) * KT + j] = pair(at(c), at(c + 1));
                }
            }
        }
        let mut b = vec![0.0; mblocks * MT];
        if let Some(bias) = bias {
            b[..cout].copy_from_slice(&bias[..cout]);
        }
        Some(Self {
            a: lines,
            bias: b,
            cin,
            cout,
        })
    }
}

/// Row length, in words, of the converted copy of a `w`-wide map.
fn copy_width(w: usize) -> usize {
    (w + 1 + RIGHT_PAD).next_multiple_of(16)
}

/// Words of scratch one call on `n` images of `h × w` needs: the converted copies.
pub(crate) fn scratch_words(n: usize, cin: usize, h: usize, w: usize) -> usize {
    n * (h + 2) * (cin / 2) * copy_width(w)
}

/// `out [n, cout, h, w] = conv3x3(x [n, cin, h, w])` (+ residual, ReLU, as
/// [`crate::conv_gemm::conv`]); `scratch` holds [`scratch_words`] words (as f32).
///
/// # Panics
/// If AMX is not available or a buffer is too short (callers check first).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv(
    wts: &Packed3x3,
    x: &[f32],
    n: usize,
    (h, w): (usize, usize),
    out: &mut [f32],
    residual: Residual<'_>,
    relu: bool,
    scratch: &mut [f32],
    threads: usize,
) {
    assert!(crate::precision::amx(), "conv_amx3x3: AMX not available");
    let (cin, cout, p) = (wts.cin, wts.cout, h * w);
    let (accumulate, residual) = (residual.in_place(), residual.buffer());
    assert!(x.len() >= n * cin * p && out.len() >= n * cout * p);
    if let Some(r) = residual {
        assert!(r.len() >= n * cout * p);
    }
    let wp = copy_width(w);
    let (blocks, img_words) = (cin / CB, (h + 2) * (cin / 2) * wp);
    assert!(scratch.len() >= n * img_words);
    if n == 0 || p == 0 || cout == 0 {
        return;
    }
    // SAFETY: f32 and u32 have one size and alignment; every bit pattern is a valid u32.
    let xb = unsafe {
        std::slice::from_raw_parts_mut(scratch.as_mut_ptr().cast::<u32>(), n * img_words)
    };
    // 1. The converted copy, one padded row (all channel blocks) per task.
    let xp = SyncPtr(xb.as_mut_ptr().cast::<f32>());
    parallel::parallel_for(n * (h + 2), threads, &|t, _| {
        let (img, row) = (t / (h + 2), t % (h + 2));
        let q = xp;
        let len = (cin / 2) * wp;
        // SAFETY: task t writes only its own padded row of its image's copy, inside `xb`.
        let dst = unsafe {
            std::slice::from_raw_parts_mut(q.0.cast::<u32>().add((img * (h + 2) + row) * len), len)
        };
        if row == 0 || row == h + 1 {
            dst.fill(0);
            return;
        }
        let src = &x[img * cin * p..(img + 1) * cin * p];
        // SAFETY: AMX implies AVX512-BF16; `src` holds `cin` planes of `h·w`, `dst` one padded
        // row of `cin/2` pair rows of `wp ≥ w + 1` words.
        unsafe { convert_row(src, cin, h, w, row - 1, wp, dst) };
    });
    // 2. Output rows × channel chunks, 2 × 2 tile blocks over 9 offsets × channel blocks.
    let mblocks = cout.div_ceil(MT);
    let want = 4 * threads.max(1);
    let out_rows = n * h;
    let chunks = if out_rows >= want {
        1
    } else {
        want.div_ceil(out_rows).min(mblocks.div_ceil(2))
    };
    let mstep = mblocks.div_ceil(chunks);
    let steps = 9 * blocks;
    let tiles = words(&wts.a);
    let xb = &*xb;
    let outp = SyncPtr(out.as_mut_ptr());
    let task = |t: usize, _thread: usize| {
        let (r, chunk) = (t / chunks, t % chunks);
        let (img, y) = (r / h, r % h);
        let (m_lo, m_hi) = (
            (chunk * mstep).min(mblocks),
            ((chunk + 1) * mstep).min(mblocks),
        );
        if m_lo == m_hi {
            return;
        }
        let o = outp;
        let copy = &xb[img * img_words..(img + 1) * img_words];
        let mut ctile = CBuf::new();
        // SAFETY: AMX is available and permitted (asserted above).
        unsafe { amx_begin() };
        for mb in (m_lo..m_hi).step_by(2) {
            let mi = 2.min(m_hi - mb);
            for x0 in (0..w).step_by(32) {
                let nj = if w - x0 > 16 { 2 } else { 1 };
                // SAFETY: AMX begun; every A tile of the 9·blocks steps lies inside `tiles`
                // (mb + mi − 1 < mblocks); every B tile reads 16 rows of 16 words at
                // `(y + ky, cb, r, x0 + 16j + kx)` with `x0 + 16j + kx + 16 ≤ w + 18 ≤ wp`,
                // inside this image's copy.
                unsafe {
                    amx_zero();
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let off = ky * 3 + kx;
                            let a_at =
                                |m: usize| tiles[((m * steps + off * blocks) * MT * KT)..].as_ptr();
                            let a = ATiles {
                                rows: [a_at(mb), a_at(mb + mi - 1)],
                                stride: KT * 4,
                                step: MT * KT,
                            };
                            let col = |j: usize| {
                                let c0 = x0 + 16 * j.min(nj - 1) + kx;
                                copy[(y + ky) * (cin / 2) * wp + c0..].as_ptr()
                            };
                            let b = BTiles {
                                cols: [col(0), col(1), col(1)],
                                stride: wp * 4,
                                step: KT * wp,
                            };
                            amx_accumulate(blocks, a, b, [mi, nj]);
                        }
                    }
                    amx_store([mi, nj], &mut ctile.0);
                }
                let cols = (16 * nj).min(w - x0);
                for i in 0..mi {
                    let rows = MT.min(cout - (mb + i) * MT);
                    let c_off = (img * cout + (mb + i) * MT) * p + y * w + x0;
                    let res = residual.map(|r| &r[c_off..]);
                    // SAFETY: the tile (rows × cols at row stride p from c_off) lies inside
                    // `out` and belongs to this task alone (tasks cover disjoint (image, row,
                    // channel-chunk) ranges); AVX-512F is present.
                    unsafe {
                        store_tile(
                            ctile.0[16 * i * CT..].as_ptr(),
                            o.0.add(c_off),
                            p,
                            rows,
                            cols,
                            !accumulate,
                            true,
                            wts.bias[(mb + i) * MT..].as_ptr(),
                            res.map_or(std::ptr::null(), |r| r.as_ptr()),
                            relu,
                        );
                    }
                }
            }
        }
        // SAFETY: AMX is available.
        unsafe { amx_end() };
    };
    parallel::parallel_for(out_rows * chunks, threads, &task);
    crate::matmul::clear_upper_simd_state();
}

/// One padded row of the converted copy: for every channel pair `(2q, 2q + 1)` of input row
/// `y`, `dst[q·wp + 1 + x]` = the pair at column `x`; columns 0 and `w + 1..wp` zero.
///
/// # Safety
/// AVX512-BF16 (with AVX512-BW) must be available; `src` holds `cin` planes of `h·w` floats,
/// `dst` `cin/2` rows of `wp ≥ w + 1` words.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn convert_row(
    src: &[f32],
    cin: usize,
    h: usize,
    w: usize,
    y: usize,
    wp: usize,
    dst: &mut [u32],
) {
    use std::arch::x86_64::*;
    assert!(src.len() >= cin * h * w && dst.len() >= cin / 2 * wp && wp > w && y < h);
    // SAFETY: masked loads read only the row's `w` floats; stores stay inside the pair row.
    unsafe {
        for q in 0..cin / 2 {
            let lo = src.as_ptr().add((2 * q * h + y) * w);
            let hi = src.as_ptr().add(((2 * q + 1) * h + y) * w);
            let row = &mut dst[q * wp..(q + 1) * wp];
            row[0] = 0;
            row[w + 1..].fill(0);
            let out = row.as_mut_ptr().add(1);
            for x in (0..w).step_by(16) {
                let m = ((1u32 << (w - x).min(16)) - 1) as __mmask16;
                let l = _mm512_maskz_loadu_ps(m, lo.add(x));
                let hh = _mm512_maskz_loadu_ps(m, hi.add(x));
                _mm512_mask_storeu_epi32(out.add(x).cast(), m, pairs16(l, hh));
            }
        }
    }
}

/// Non-x86 builds never call the AMX kernel (`bf16_kernel` is `Portable` there).
#[cfg(not(target_arch = "x86_64"))]
unsafe fn convert_row(
    _s: &[f32],
    _c: usize,
    _h: usize,
    _w: usize,
    _y: usize,
    _wp: usize,
    _d: &mut [u32],
) {
    unreachable!("conv_amx3x3::convert_row without AVX512-BF16")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_go_offset_major_then_channel_block() {
        // cout 1, cin 64: channel 35's weight at offset 4 (ky 1, kx 1) pairs with channel 34
        // in step 4·2 + 1, column (34 % 32) / 2 = 1, high half.
        let w: Vec<f32> = (0..64 * 9).map(|v| v as f32).collect();
        let p = Packed3x3::new(&w, None, 1, 64).expect("cin 64");
        let got = words(&p.a)[(9) * MT * KT + 1];
        assert_eq!(got, pair(w[34 * 9 + 4], w[35 * 9 + 4]));
        assert!(Packed3x3::new(&w, None, 1, 48).is_none());
        assert_eq!(copy_width(20), 48);
    }
}
