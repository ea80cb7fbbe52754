//! The AVX2 + FMA twin of [`crate::conv_gemm`]'s micro-kernel, for x86-64 CPUs without
//! AVX-512 (AMD Zen 2/3, Intel client cores).
//!
//! It reads the same packed operands (weights in 8-row micro-panels `[K][8]`, the input block
//! in 48-column micro-panels `[K][48]`) and writes the same `8 × 48` tile, so the task grid,
//! the packing, Winograd and every caller are shared. With 16 ymm registers the tile cannot be
//! held at once (it is 48 vectors of 8): it is computed as four `4 × 24` sub-tiles, each 12
//! accumulators + 3 input vectors + a broadcast weight, over the whole depth block. The two
//! row halves of one column half run back to back, so their `KC × 24` input half-panel
//! (12 KiB at `KC` = 128) is read from L1 the second time. Each output is summed over the
//! depth block in the same order with the same fused multiply-adds as the AVX-512 kernel
//! (one FMA per depth step, from zero, then added to the earlier blocks), so the two kernels
//! give the same bits; the unit test below compares them on CPUs that have both.
//!
//! The stride-2 gather of the strided convs' im2col rows ([`stride2`]) is here too.

use std::arch::x86_64::*;

use crate::conv_gemm::{MR, NR};

/// Columns of a sub-tile: three 8-lane vectors.
const SUB_COLS: usize = 24;
/// Rows of a sub-tile.
const SUB_ROWS: usize = 4;

/// Lane masks of a sub-tile row's three vectors when `cols` of its 24 columns are valid
/// (`-1` = valid lane, as `vmaskmovps` reads them).
#[target_feature(enable = "avx2")]
fn masks(cols: usize) -> [__m256i; 3] {
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    std::array::from_fn(|v| {
        let valid = cols.saturating_sub(8 * v).min(8) as i32;
        _mm256_cmpgt_epi32(_mm256_set1_epi32(valid), lanes)
    })
}

/// The `8 × 48` micro-kernel on AVX2 + FMA: `C (= | +=) A·B`, then on the last depth block
/// `+ bias`, `+ residual`, ReLU; stores `rows × cols` of the tile (the same contract as the
/// AVX-512 kernel in [`crate::conv_gemm`]). With `prefetch` it first asks for the tile's output
/// and residual rows.
///
/// # Safety
/// AVX2 and FMA must be available; `a` holds `kc·MR`, `b` `kc·NR` floats; `c` (and `res`
/// unless null) address `rows` rows of `cols` floats at stride `ldc`; `bias` holds `MR`
/// floats; `rows ≤ MR`, `cols ≤ NR`.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn micro(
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
    if prefetch {
        crate::conv_gemm::prefetch_tile(c, ldc, rows, if last { res } else { std::ptr::null() });
    }
    for c0 in (0..cols).step_by(SUB_COLS) {
        let sub_cols = SUB_COLS.min(cols - c0);
        let m = masks(sub_cols);
        for r0 in (0..rows).step_by(SUB_ROWS) {
            // SAFETY (whole block): `b` holds `kc` rows of NR floats and `c0 + 24 ≤ NR`; `a`
            // holds `kc` rows of MR floats and `r0 + 4 ≤ MR`; the stores touch rows
            // `r0..rows` and the valid lanes of `m` only (as documented by the caller).
            unsafe {
                let acc = sub_tile(kc, a.add(r0), b.add(c0));
                for (r, acc_r) in acc.iter().enumerate().take(rows - r0) {
                    let row = r0 + r;
                    let res_r = if res.is_null() {
                        res
                    } else {
                        res.add(row * ldc + c0)
                    };
                    let full = sub_cols == SUB_COLS;
                    store_row(
                        *acc_r,
                        c.add(row * ldc + c0),
                        (!full).then_some(&m),
                        [first, last],
                        *bias.add(row),
                        res_r,
                        relu,
                    );
                }
            }
        }
    }
}

/// The assembly of one depth step of [`sub_tile`] whose weights lie `$a` bytes and whose input
/// row lies `$b` bytes past the loop's pointers: 3 input vectors, then for each of the 4 rows
/// its broadcast weight and 3 FMAs (one template string, lines joined by newlines).
#[rustfmt::skip]
macro_rules! depth_step {
    ($a:literal, $b:literal) => {
        concat!(
            "vmovups {b0}, ymmword ptr [{b} + ", $b, "]\n",
            "vmovups {b1}, ymmword ptr [{b} + ", $b, " + 32]\n",
            "vmovups {b2}, ymmword ptr [{b} + ", $b, " + 64]\n",
            "vbroadcastss {w}, dword ptr [{a} + ", $a, "]\n",
            "vfmadd231ps {c0}, {w}, {b0}\n",
            "vfmadd231ps {c1}, {w}, {b1}\n",
            "vfmadd231ps {c2}, {w}, {b2}\n",
            "vbroadcastss {w}, dword ptr [{a} + ", $a, " + 4]\n",
            "vfmadd231ps {c3}, {w}, {b0}\n",
            "vfmadd231ps {c4}, {w}, {b1}\n",
            "vfmadd231ps {c5}, {w}, {b2}\n",
            "vbroadcastss {w}, dword ptr [{a} + ", $a, " + 8]\n",
            "vfmadd231ps {c6}, {w}, {b0}\n",
            "vfmadd231ps {c7}, {w}, {b1}\n",
            "vfmadd231ps {c8}, {w}, {b2}\n",
            "vbroadcastss {w}, dword ptr [{a} + ", $a, " + 12]\n",
            "vfmadd231ps {c9}, {w}, {b0}\n",
            "vfmadd231ps {c10}, {w}, {b1}\n",
            "vfmadd231ps {c11}, {w}, {b2}",
        )
    };
}

/// The depth loop of one `4 × 24` sub-tile: `acc[r][v] = Σ_kk a[kk·MR + r] · b[kk·NR + 8v..]`,
/// one FMA per depth step from zero (an odd first step alone, then two steps per loop round).
/// Written in assembly so that the 12 accumulators, the 3 input vectors and the broadcast
/// weight are exactly the 16 ymm registers: from intrinsics LLVM kept a second broadcast
/// register and spilled an accumulator to the stack on every depth step (a store-to-load
/// round trip on that sum's dependency chain; the trunk's convs ran 1.3-2x slower, measured
/// in `bench_conv`). Measured alone on L1-resident panels: about 75% of the FMA peak of
/// [`crate::peak`] on this Zen 3 machine (two steps per round: about 5% more than one).
///
/// # Safety
/// AVX2 and FMA must be available; `a` addresses `kc` rows of [`MR`] floats (4 read from
/// each), `b` `kc` rows of [`NR`] floats (24 read from each).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn sub_tile(kc: usize, a: *const f32, b: *const f32) -> [[__m256; 3]; SUB_ROWS] {
    let z = _mm256_setzero_ps();
    let mut acc = [[z; 3]; SUB_ROWS];
    if kc == 0 {
        return acc;
    }
    let [[c0, c1, c2], [c3, c4, c5], [c6, c7, c8], [c9, c10, c11]] = &mut acc;
    // SAFETY: reads `kc` steps of `a` (stride MR floats) and `b` (stride NR floats) as the
    // caller guarantees; writes only registers.
    unsafe {
        std::arch::asm!(
            "test {k}, 1",
            "jz 3f",
            depth_step!(0, 0),
            "add {a}, {astep}",
            "add {b}, {bstep}",
            "dec {k}",
            "jz 4f",
            "3:",
            depth_step!(0, 0),
            depth_step!(32, 192),
            "add {a}, {astep2}",
            "add {b}, {bstep2}",
            "sub {k}, 2",
            "jnz 3b",
            "4:",
            a = inout(reg) a => _,
            b = inout(reg) b => _,
            k = inout(reg) kc => _,
            astep = const MR * 4,
            bstep = const NR * 4,
            astep2 = const 2 * MR * 4,
            bstep2 = const 2 * NR * 4,
            b0 = out(ymm_reg) _,
            b1 = out(ymm_reg) _,
            b2 = out(ymm_reg) _,
            w = out(ymm_reg) _,
            c0 = inout(ymm_reg) *c0,
            c1 = inout(ymm_reg) *c1,
            c2 = inout(ymm_reg) *c2,
            c3 = inout(ymm_reg) *c3,
            c4 = inout(ymm_reg) *c4,
            c5 = inout(ymm_reg) *c5,
            c6 = inout(ymm_reg) *c6,
            c7 = inout(ymm_reg) *c7,
            c8 = inout(ymm_reg) *c8,
            c9 = inout(ymm_reg) *c9,
            c10 = inout(ymm_reg) *c10,
            c11 = inout(ymm_reg) *c11,
            options(nostack, readonly),
        );
    }
    acc
}

/// One sub-tile row's epilogue: the depth-block sum `acc` plus the earlier blocks already in
/// `row` (unless `first`), then on the `last` block `+ bias`, `+ res_row` (unless null) and
/// ReLU; stored whole (`masks` None) or under the lane masks.
///
/// # Safety
/// AVX2 must be available; `row` (and `res_row` unless null) address 24 floats, or the valid
/// lanes of `masks`.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn store_row(
    acc: [__m256; 3],
    row: *mut f32,
    masks: Option<&[__m256i; 3]>,
    [first, last]: [bool; 2],
    bias: f32,
    res_row: *const f32,
    relu: bool,
) {
    // SAFETY: extents as documented by the caller; masked loads and stores touch only the
    // valid lanes.
    unsafe {
        let load = |p: *const f32, v: usize| match masks {
            None => _mm256_loadu_ps(p),
            Some(m) => _mm256_maskload_ps(p, m[v]),
        };
        for (v, &a) in acc.iter().enumerate() {
            if masks.is_some_and(|m| _mm256_testz_si256(m[v], m[v]) == 1) {
                break;
            }
            let mut y = a;
            if !first {
                y = _mm256_add_ps(load(row.add(8 * v), v), y);
            }
            if last {
                y = _mm256_add_ps(y, _mm256_set1_ps(bias));
                if !res_row.is_null() {
                    y = _mm256_add_ps(y, load(res_row.add(8 * v), v));
                }
                if relu {
                    // (zero first: MAXPS returns its second operand on NaN, so NaN propagates
                    // as in torch)
                    y = _mm256_max_ps(_mm256_setzero_ps(), y);
                }
            }
            match masks {
                None => _mm256_storeu_ps(row.add(8 * v), y),
                Some(m) => _mm256_maskstore_ps(row.add(8 * v), m[v], y),
            }
        }
    }
}

/// The stride-2 gather `dst[t] = src[2t]` on AVX2: two 8-float loads, the even lanes of each
/// 128-bit half picked by one shuffle and the halves put in order by one lane permute.
/// Returns how many outputs it wrote (a multiple of 8; the caller does the rest).
///
/// # Safety
/// AVX2 must be available.
#[target_feature(enable = "avx2")]
pub(crate) unsafe fn stride2(src: &[f32], dst: &mut [f32]) -> usize {
    let mut t = 0;
    while t + 8 <= dst.len() && 2 * t + 16 <= src.len() {
        // SAFETY: `src[2t..2t+16]` and `dst[t..t+8]` are in bounds (loop condition).
        unsafe {
            let a = _mm256_loadu_ps(src.as_ptr().add(2 * t));
            let b = _mm256_loadu_ps(src.as_ptr().add(2 * t + 8));
            // [a0 a2 b0 b2 | a4 a6 b4 b6] → [a0 a2 a4 a6 b0 b2 b4 b6]
            let even = _mm256_shuffle_ps::<0b10_00_10_00>(a, b);
            let ordered = _mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(even));
            _mm256_storeu_ps(dst.as_mut_ptr().add(t), _mm256_castpd_ps(ordered));
        }
        t += 8;
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    fn avx2_fma() -> bool {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }

    /// The tile `micro` must produce, summed in its order (f32 FMA per depth step from zero).
    #[allow(clippy::too_many_arguments)]
    fn expected(
        kc: usize,
        a: &[f32],
        b: &[f32],
        before: &[f32],
        ldc: usize,
        [rows, cols]: [usize; 2],
        [first, last]: [bool; 2],
        bias: &[f32],
        res: Option<&[f32]>,
        relu: bool,
    ) -> Vec<f32> {
        let mut out = before.to_vec();
        for r in 0..rows {
            for q in 0..cols {
                let mut s = 0.0f32;
                for kk in 0..kc {
                    s = a[kk * MR + r].mul_add(b[kk * NR + q], s);
                }
                let mut y = if first { s } else { before[r * ldc + q] + s };
                if last {
                    y += bias[r];
                    if let Some(res) = res {
                        y += res[r * ldc + q];
                    }
                    if relu {
                        y = if y.is_nan() { y } else { y.max(0.0) };
                    }
                }
                out[r * ldc + q] = y;
            }
        }
        out
    }

    #[test]
    fn micro_tiles_match_the_scalar_sum_in_kernel_order() {
        if !avx2_fma() {
            eprintln!("SKIPPED: this CPU has no AVX2 + FMA, the kernel cannot run here");
            return;
        }
        let mut seed = 7u32;
        let mut rnd = move || {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let ldc = 53;
        for &(kc, rows, cols) in &[
            (1, 8, 48),
            (37, 8, 48),
            (128, 5, 48),
            (9, 3, 30),
            (16, 8, 7),
        ] {
            let a: Vec<f32> = (0..kc * MR).map(|_| rnd()).collect();
            let b: Vec<f32> = (0..kc * NR).map(|_| rnd()).collect();
            let bias: Vec<f32> = (0..MR).map(|_| rnd()).collect();
            let mut res: Vec<f32> = (0..MR * ldc).map(|_| rnd()).collect();
            res[2] = f32::NAN;
            for (first, last, with_res, relu) in [
                (true, true, false, false),
                (true, true, true, true),
                (false, true, true, true),
                (false, false, false, true),
                (true, false, true, false),
            ] {
                let before: Vec<f32> = (0..MR * ldc).map(|_| rnd()).collect();
                let r = with_res.then_some(&res[..]);
                let want = expected(
                    kc,
                    &a,
                    &b,
                    &before,
                    ldc,
                    [rows, cols],
                    [first, last],
                    &bias,
                    r,
                    relu,
                );
                let mut got = before.clone();
                // SAFETY: AVX2 + FMA detected; the buffers hold the documented extents.
                unsafe {
                    micro(
                        kc,
                        a.as_ptr(),
                        b.as_ptr(),
                        got.as_mut_ptr(),
                        ldc,
                        rows,
                        cols,
                        first,
                        last,
                        bias.as_ptr(),
                        r.map_or(std::ptr::null(), <[f32]>::as_ptr),
                        relu,
                        kc % 2 == 1,
                    );
                }
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        g.to_bits() == w.to_bits() || (g.is_nan() && w.is_nan()),
                        "kc {kc} {rows}x{cols} first {first} last {last}: [{i}] {g} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn stride2_gathers_the_even_values() {
        if !avx2_fma() {
            eprintln!("SKIPPED: this CPU has no AVX2, the gather cannot run here");
            return;
        }
        let src: Vec<f32> = (0..70).map(|v| v as f32).collect();
        for n in [0, 7, 8, 9, 17, 34] {
            let mut dst = vec![-1.0; n];
            // SAFETY: AVX2 detected.
            let done = unsafe { stride2(&src[..(2 * n).min(src.len())], &mut dst) };
            assert_eq!(done % 8, 0);
            assert!(done <= n);
            for (t, &v) in dst[..done].iter().enumerate() {
                assert_eq!(v, (2 * t) as f32, "{n}: [{t}]");
            }
            assert!(dst[done..].iter().all(|&v| v == -1.0));
        }
    }
}
