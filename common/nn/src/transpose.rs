//! The channels-first → channels-last transpose of a feature map (`[C, HW]` → `[HW, C]`): how
//! the packed conv kernels' channels-first output reaches the channels-last layout the
//! deformable sampler reads. On the crate's pool over blocks of positions, in 16 × 16 register
//! tiles with AVX-512F (16 loads, a fixed 64-shuffle transpose, 16 stores of 64 bytes), the
//! edges and other CPUs by the scalar twin.

use crate::parallel::{self, SyncPtr};

/// Positions per pool task.
const BLOCK: usize = 256;
/// Values from which the transpose runs on the pool's threads.
const PAR_VALUES: usize = 1 << 16;

/// `dst[p·C + c] = src[c·HW + p]` for `c < C`, `p < HW`.
///
/// # Panics
/// If `src` or `dst` is shorter than `C·HW`.
pub(crate) fn chw_to_hwc(src: &[f32], c: usize, hw: usize, dst: &mut [f32]) {
    assert!(
        src.len() >= c * hw && dst.len() >= c * hw,
        "chw_to_hwc: buffers shorter than {c} x {hw}"
    );
    let threads = parallel::threads_for(c * hw, PAR_VALUES);
    let dp = SyncPtr(dst.as_mut_ptr());
    parallel::parallel_for(hw.div_ceil(BLOCK), threads, &|b, _| {
        let (p0, p1) = (b * BLOCK, (b * BLOCK + BLOCK).min(hw));
        let d = dp;
        // SAFETY: block `b` writes only the rows `p0..p1` of `dst` (`c` values each), inside
        // `dst` (asserted); blocks are disjoint.
        let rows = unsafe { std::slice::from_raw_parts_mut(d.0.add(p0 * c), (p1 - p0) * c) };
        block(src, c, hw, p0, p1, rows);
    });
}

/// Positions `p0..p1` of the transpose into `rows` (`(p1 − p0)·C` values).
fn block(src: &[f32], c: usize, hw: usize, p0: usize, p1: usize, rows: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        let (c16, p16) = (c / 16 * 16, p0 + (p1 - p0) / 16 * 16);
        for c0 in (0..c16).step_by(16) {
            for q in (p0..p16).step_by(16) {
                // SAFETY: AVX-512F is present; the 16 × 16 tile (channels c0.., positions q..)
                // lies inside `src` and, transposed, inside `rows`.
                unsafe { tile16(src, hw, c0, q, &mut rows[(q - p0) * c + c0..], c) };
            }
        }
        // the channel tail at every position, the position tail of the tiled channels
        scalar(src, c, hw, c16..c, p0..p1, p0, rows);
        scalar(src, c, hw, 0..c16, p16..p1, p0, rows);
        return;
    }
    scalar(src, c, hw, 0..c, p0..p1, p0, rows);
}

/// The scalar twin over channels `cs` and positions `ps` of a `c`-channel map (`rows` starts
/// at position `base`).
fn scalar(
    src: &[f32],
    c: usize,
    hw: usize,
    cs: std::ops::Range<usize>,
    ps: std::ops::Range<usize>,
    base: usize,
    rows: &mut [f32],
) {
    for ch in cs {
        let s = &src[ch * hw..];
        for p in ps.clone() {
            rows[(p - base) * c + ch] = s[p];
        }
    }
}

/// One 16 × 16 tile: `dst[j·ldd + i] = src[(c0 + i)·hw + q + j]`.
///
/// # Safety
/// AVX-512F must be available; `src` holds 16 rows of 16 values from `c0·hw + q` at stride
/// `hw`, `dst` 16 rows of 16 values at stride `ldd`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile16(src: &[f32], hw: usize, c0: usize, q: usize, dst: &mut [f32], ldd: usize) {
    use std::arch::x86_64::*;
    assert!(src.len() >= (c0 + 15) * hw + q + 16 && dst.len() >= 15 * ldd + 16);
    // SAFETY: loads and stores within the asserted extents.
    unsafe {
        let r: [__m512; 16] =
            std::array::from_fn(|i| _mm512_loadu_ps(src.as_ptr().add((c0 + i) * hw + q)));
        // 32-bit, then 64-bit interleaves within 128-bit lanes, then two rounds of lane
        // shuffles: out[k] is column k of the tile.
        let mut t = [_mm512_setzero_ps(); 16];
        for k in 0..8 {
            t[2 * k] = _mm512_unpacklo_ps(r[2 * k], r[2 * k + 1]);
            t[2 * k + 1] = _mm512_unpackhi_ps(r[2 * k], r[2 * k + 1]);
        }
        let pd = |v: __m512| _mm512_castps_pd(v);
        let ps = |v: __m512d| _mm512_castpd_ps(v);
        let mut u = [_mm512_setzero_ps(); 16];
        for g in 0..4 {
            let (a, b, c, d) = (t[4 * g], t[4 * g + 1], t[4 * g + 2], t[4 * g + 3]);
            u[4 * g] = ps(_mm512_unpacklo_pd(pd(a), pd(c)));
            u[4 * g + 1] = ps(_mm512_unpackhi_pd(pd(a), pd(c)));
            u[4 * g + 2] = ps(_mm512_unpacklo_pd(pd(b), pd(d)));
            u[4 * g + 3] = ps(_mm512_unpackhi_pd(pd(b), pd(d)));
        }
        let mut v = [_mm512_setzero_ps(); 16];
        for h in 0..2 {
            for j in 0..4 {
                let (x, y) = (u[8 * h + j], u[8 * h + 4 + j]);
                v[8 * h + j] = _mm512_shuffle_f32x4::<0x88>(x, y);
                v[8 * h + 4 + j] = _mm512_shuffle_f32x4::<0xdd>(x, y);
            }
        }
        for j in 0..8 {
            let lo = _mm512_shuffle_f32x4::<0x88>(v[j], v[8 + j]);
            let hi = _mm512_shuffle_f32x4::<0xdd>(v[j], v[8 + j]);
            _mm512_storeu_ps(dst.as_mut_ptr().add(j * ldd), lo);
            _mm512_storeu_ps(dst.as_mut_ptr().add((8 + j) * ldd), hi);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_index_definition_on_ragged_sizes() {
        // whole tiles, channel and position tails, several pool blocks, a single row
        for &(c, hw) in &[(16, 16), (37, 531), (256, 880), (3, 7), (64, 1), (1, 300)] {
            let src: Vec<f32> = (0..c * hw).map(|v| v as f32).collect();
            let mut dst = vec![f32::NAN; c * hw];
            chw_to_hwc(&src, c, hw, &mut dst);
            for p in 0..hw {
                for ch in 0..c {
                    assert_eq!(dst[p * c + ch], src[ch * hw + p], "{c} x {hw}: ({ch}, {p})");
                }
            }
        }
    }
}
