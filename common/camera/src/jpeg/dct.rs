//! One 8x8 block through libjpeg-turbo's lossy core: the accurate integer forward DCT
//! (`jfdctint.c`, `jpeg_fdct_islow`), quantization by reciprocal multiplication as
//! `jcdctmgr.c` does it (`compute_reciprocal`, `quantize`), dequantization and the accurate
//! integer inverse DCT with its range limit (`jidctint.c`, `jpeg_idct_islow`;
//! `jdmaster.c`, `prepare_range_limit_table`). libjpeg-turbo's SIMD builds of these are
//! bit-exact with its C code, so this is what OpenCV's `imencode`/`imdecode` compute.
//!
//! Fixed point: 13 fractional bits for the constants (`CONST_BITS`), 2 extra bits kept between
//! the two passes (`PASS1_BITS`); the forward DCT's output is 8x the orthonormal DCT, which the
//! quantizer's divisors (the table value times 8) take back out.

/// Fractional bits of the DCT constants.
const CONST_BITS: u32 = 13;
/// Extra precision between the two passes.
const PASS1_BITS: u32 = 2;

/// `FIX(x)` of libjpeg: `x * 2^13`, rounded.
const F0_298: i32 = 2446;
const F0_390: i32 = 3196;
const F0_541: i32 = 4433;
const F0_765: i32 = 6270;
const F0_899: i32 = 7373;
const F1_175: i32 = 9633;
const F1_501: i32 = 12299;
const F1_847: i32 = 15137;
const F1_961: i32 = 16069;
const F2_053: i32 = 16819;
const F2_562: i32 = 20995;
const F3_072: i32 = 25172;

/// `DESCALE(x, n)`: divides by `2^n`, rounding half up (an arithmetic shift).
#[inline(always)]
fn descale(x: i32, n: u32) -> i32 {
    (x + (1 << (n - 1))) >> n
}

/// An 8x8 block as eight rows of eight lanes: each 1-D pass below runs eight independent
/// transforms at once, one per lane, over the eight rows (which the compiler turns into vector
/// arithmetic).
pub(crate) type Lanes = [[i32; 8]; 8];

/// The block with rows and lanes swapped.
#[inline(always)]
fn transpose(m: &Lanes) -> Lanes {
    std::array::from_fn(|r| std::array::from_fn(|c| m[c][r]))
}

/// The odd part shared by both DCT directions: from the four odd inputs (in the order the
/// forward transform pairs them), the four rotated sums.
#[inline(always)]
fn odd_part(t4: i32, t5: i32, t6: i32, t7: i32) -> (i32, i32, i32, i32) {
    let z1 = t4 + t7;
    let z2 = t5 + t6;
    let z3 = t4 + t6;
    let z4 = t5 + t7;
    let z5 = (z3 + z4) * F1_175;
    let z1 = z1 * -F0_899;
    let z2 = z2 * -F2_562;
    let z3 = z3 * -F1_961 + z5;
    let z4 = z4 * -F0_390 + z5;
    (
        t4 * F0_298 + z1 + z3,
        t5 * F2_053 + z2 + z4,
        t6 * F3_072 + z2 + z3,
        t7 * F1_501 + z1 + z4,
    )
}

/// One pass of `jpeg_fdct_islow` over the rows of `v`, per lane: the first (on samples, output
/// scaled up by 2^PASS1_BITS) or the second (the pass-1 bits taken back out).
#[inline(always)]
fn forward_pass<const FIRST: bool>(v: &Lanes) -> Lanes {
    let mut out = [[0i32; 8]; 8];
    // The descale of outputs 1-3 and 5-7 (0 and 4 are exact sums).
    let shift = if FIRST {
        CONST_BITS - PASS1_BITS
    } else {
        CONST_BITS + PASS1_BITS
    };
    for l in 0..8 {
        let t0 = v[0][l] + v[7][l];
        let t7 = v[0][l] - v[7][l];
        let t1 = v[1][l] + v[6][l];
        let t6 = v[1][l] - v[6][l];
        let t2 = v[2][l] + v[5][l];
        let t5 = v[2][l] - v[5][l];
        let t3 = v[3][l] + v[4][l];
        let t4 = v[3][l] - v[4][l];
        let t10 = t0 + t3;
        let t13 = t0 - t3;
        let t11 = t1 + t2;
        let t12 = t1 - t2;
        if FIRST {
            out[0][l] = (t10 + t11) << PASS1_BITS;
            out[4][l] = (t10 - t11) << PASS1_BITS;
        } else {
            out[0][l] = descale(t10 + t11, PASS1_BITS);
            out[4][l] = descale(t10 - t11, PASS1_BITS);
        }
        let z1 = (t12 + t13) * F0_541;
        out[2][l] = descale(z1 + t13 * F0_765, shift);
        out[6][l] = descale(z1 + t12 * -F1_847, shift);
        let (o7, o5, o3, o1) = odd_part(t4, t5, t6, t7);
        out[7][l] = descale(o7, shift);
        out[5][l] = descale(o5, shift);
        out[3][l] = descale(o3, shift);
        out[1][l] = descale(o1, shift);
    }
    out
}

/// `jpeg_fdct_islow` on one block of level-shifted samples (`sample - 128`, `block[row][col]`):
/// the row pass first, then the column pass; returns `coefficient[v][u]`.
#[inline(always)]
pub(crate) fn forward(block: &Lanes) -> Lanes {
    // Rows: lanes are rows, so the samples of a row run down the pass.
    let rows = forward_pass::<true>(&transpose(block));
    forward_pass::<false>(&transpose(&rows))
}

/// One pass of `jpeg_idct_islow` over the rows of `v`, per lane, descaled by `shift`.
#[inline(always)]
fn inverse_pass(v: &Lanes, shift: u32) -> Lanes {
    let mut out = [[0i32; 8]; 8];
    for l in 0..8 {
        let z2 = v[2][l];
        let z3 = v[6][l];
        let z1 = (z2 + z3) * F0_541;
        let t2 = z1 + z3 * -F1_847;
        let t3 = z1 + z2 * F0_765;
        let t0 = (v[0][l] + v[4][l]) << CONST_BITS;
        let t1 = (v[0][l] - v[4][l]) << CONST_BITS;
        let t10 = t0 + t3;
        let t13 = t0 - t3;
        let t11 = t1 + t2;
        let t12 = t1 - t2;
        let (o0, o1, o2, o3) = odd_part(v[7][l], v[5][l], v[3][l], v[1][l]);
        out[0][l] = descale(t10 + o3, shift);
        out[7][l] = descale(t10 - o3, shift);
        out[1][l] = descale(t11 + o2, shift);
        out[6][l] = descale(t11 - o2, shift);
        out[2][l] = descale(t12 + o1, shift);
        out[5][l] = descale(t12 - o1, shift);
        out[3][l] = descale(t13 + o0, shift);
        out[4][l] = descale(t13 - o0, shift);
    }
    out
}

/// `jpeg_idct_islow` on dequantized coefficients (`coefficient[v][u]`): the column pass first,
/// then the row pass; returns the samples, still centred on 0 and not yet range-limited
/// (`sample[row][col]`, see [`range_limit`]).
#[inline(always)]
pub(crate) fn inverse(coefs: &Lanes) -> Lanes {
    // Columns: lanes are columns already.
    let cols = inverse_pass(coefs, CONST_BITS - PASS1_BITS);
    // Rows: the pass-1 bits and the 8x scale taken out.
    transpose(&inverse_pass(
        &transpose(&cols),
        CONST_BITS + PASS1_BITS + 3,
    ))
}

/// A quantizer entry as `compute_reciprocal` builds it for a 16-bit `DCTELEM`: the coefficient
/// magnitude `m` quantizes to `((m + correction) * reciprocal) >> shift`, computed as the SIMD
/// builds do, two 16-bit high multiplies (`((m + correction) * reciprocal) >> 16`, then
/// `(that * scale) >> 16` with `scale = 2^(32 - shift)`), which drop the same bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Reciprocal {
    reciprocal: u32,
    correction: u32,
    scale: u32,
}

impl Reciprocal {
    /// The entry for a divisor (the quantization table value times 8, so 8..=2040).
    pub(crate) fn new(divisor: u32) -> Self {
        debug_assert!((8..=2040).contains(&divisor));
        // floor(log2(divisor)), plus the 16 bits of the DCTELEM.
        let b = 31 - divisor.leading_zeros();
        let mut r = 16 + b;
        let mut fq = (1u64 << r) / u64::from(divisor);
        let fr = (1u64 << r) % u64::from(divisor);
        let mut c = divisor / 2;
        if fr == 0 {
            fq >>= 1;
            r -= 1;
        } else if fr <= u64::from(divisor / 2) {
            c += 1;
        } else {
            fq += 1;
        }
        Self {
            reciprocal: fq as u32,
            correction: c,
            scale: 1 << (32 - r),
        }
    }

    /// `quantize` of one coefficient: round to the nearest multiple of the divisor, the
    /// magnitude rounded and the sign put back. Magnitudes stay below 2^15 (8-bit samples),
    /// reciprocals and scales at or below 2^16: every product fits 32 bits.
    #[inline(always)]
    pub(crate) fn quantize(self, coef: i32) -> i32 {
        let m = coef.unsigned_abs();
        let high = ((m + self.correction) * self.reciprocal) >> 16;
        let q = ((high * self.scale) >> 16) as i32;
        // The sign back without a branch: (q ^ -1) + 1 = -q.
        let sign = coef >> 31;
        (q ^ sign) - sign
    }
}

/// `range_limit[x & 1023]` of the inverse DCT (`x` centred on 0): `x + 128` clamped to 0..=255
/// for -384 < x < 512 and libjpeg's wrap-around beyond (a table of 1024 entries indexed by the
/// low ten bits: 512..=895 give 0, 896..=1023 give 0..=127).
#[inline(always)]
pub(crate) fn range_limit(x: i32) -> u8 {
    let i = x & 1023;
    // Branch-free: 0..=127 -> i + 128, 128..=511 -> 255, 512..=895 -> 0, 896..=1023 -> i - 896.
    let v = if i < 512 {
        (i + 128).min(255)
    } else {
        (i - 896).max(0)
    };
    v as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The orthonormal 2-D DCT-II of a block, in f64.
    fn dct_f64(x: &[i32; 64]) -> [f64; 64] {
        let mut out = [0.0; 64];
        let c = |k: usize| if k == 0 { (0.125f64).sqrt() } else { 0.5 };
        for u in 0..8 {
            for v in 0..8 {
                let mut s = 0.0;
                for y in 0..8 {
                    for xx in 0..8 {
                        s += f64::from(x[y * 8 + xx])
                            * ((2 * y + 1) as f64 * u as f64 * std::f64::consts::PI / 16.0).cos()
                            * ((2 * xx + 1) as f64 * v as f64 * std::f64::consts::PI / 16.0).cos();
                    }
                }
                out[u * 8 + v] = c(u) * c(v) * s;
            }
        }
        out
    }

    fn lanes(x: &[i32; 64]) -> Lanes {
        std::array::from_fn(|r| std::array::from_fn(|c| x[r * 8 + c]))
    }

    fn block(seed: u32) -> [i32; 64] {
        let mut b = [0i32; 64];
        let mut s = seed;
        for (i, v) in b.iter_mut().enumerate() {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            *v = ((s >> 24) as i32 % 256) - 128 + (i as i32 % 8) * 3 - 12;
            *v = (*v).clamp(-128, 127);
        }
        b
    }

    #[test]
    fn the_forward_dct_is_eight_times_the_orthonormal_one() {
        for seed in 0..50 {
            let x = block(seed);
            let want = dct_f64(&x);
            let got = forward(&lanes(&x));
            for k in 0..64 {
                let g = f64::from(got[k / 8][k % 8]) / 8.0;
                assert!(
                    (g - want[k]).abs() < 0.6,
                    "seed {seed} coef {k}: {g} vs {}",
                    want[k]
                );
            }
        }
    }

    #[test]
    fn reciprocal_quantization_rounds_half_away_from_zero_like_a_division() {
        for q in 1..=255u32 {
            let div = q * 8;
            let r = Reciprocal::new(div);
            for coef in -16_400i32..=16_400 {
                let m = coef.unsigned_abs();
                let want = ((m + div / 2) / div) as i32 * coef.signum();
                assert_eq!(r.quantize(coef), want, "divisor {div}, coefficient {coef}");
            }
        }
    }

    #[test]
    fn the_inverse_dct_undoes_the_forward_one_at_unit_quantization() {
        for seed in 0..50 {
            let x = block(seed);
            let c = forward(&lanes(&x));
            let q = Reciprocal::new(8);
            let coefs: Lanes = c.map(|row| row.map(|v| q.quantize(v)));
            let out = inverse(&coefs);
            for k in 0..64 {
                let o = range_limit(out[k / 8][k % 8]);
                let d = (i32::from(o) - 128 - x[k]).abs();
                assert!(d <= 1, "seed {seed} sample {k}: {o} vs {}", x[k] + 128);
            }
        }
    }

    #[test]
    fn the_range_limit_clamps_and_wraps_as_libjpegs_table() {
        assert_eq!(range_limit(-128), 0);
        assert_eq!(range_limit(-1), 127);
        assert_eq!(range_limit(0), 128);
        assert_eq!(range_limit(127), 255);
        assert_eq!(range_limit(300), 255);
        assert_eq!(range_limit(-300), 0);
        // Past the table's reach libjpeg wraps: 512 reads the zero segment.
        assert_eq!(range_limit(512), 0);
    }
}
