//! Elementwise activations, row softmax, and selection helpers (top-k, argmax).

use crate::simd::wide_twin;

/// `x = max(x, 0)` in place (torch ReLU; NaN stays NaN, `-0.0` stays `-0.0`). A select, not
/// a branch: LLVM vectorizes it (a conditional store compiled to a mispredicted branch per
/// element and cost ~0.4 ms per 480 x 256 block).
pub fn relu_inplace(x: &mut [f32]) {
    for v in x {
        *v = if *v < 0.0 { 0.0 } else { *v };
    }
}

/// An elementwise activation, applied by a product's epilogue ([`crate::Linear::forward_act`])
/// to each task's block of the output while it is in cache.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// None: the product as it is.
    Identity,
    /// [`relu_inplace`].
    Relu,
    /// [`gelu_inplace`].
    Gelu,
}

impl Activation {
    /// Applies the activation to `x` in place.
    pub fn apply(self, x: &mut [f32]) {
        match self {
            Self::Identity => {}
            Self::Relu => relu_inplace(x),
            Self::Gelu => gelu_inplace(x),
        }
    }

    /// The f64 reference twin of one value (the tests' expectation).
    pub fn reference(self, x: f32) -> f32 {
        match self {
            Self::Identity => x,
            Self::Relu => {
                if x < 0.0 {
                    0.0
                } else {
                    x
                }
            }
            Self::Gelu => gelu_reference(x),
        }
    }
}

/// `p` of Abramowitz & Stegun 7.1.26: `erfc(a) ≈ t·(a1 + t·(a2 + …)) · e^(−a²)`, `t = 1/(1 + p·a)`
/// for `a ≥ 0`, absolute error at most 1.5e-7.
const ERF_P: f32 = 0.327_591_1;
/// `a1..a5` of Abramowitz & Stegun 7.1.26, as published (nine digits), rounded to f32.
const ERF_A: [f32; 5] = [
    0.254_829_592_f64 as f32,
    -0.284_496_736_f64 as f32,
    1.421_413_741_f64 as f32,
    -1.453_152_027_f64 as f32,
    1.061_405_429_f64 as f32,
];

/// `e^x` for `x ≤ 0`, branch-free so that loops around it vectorize: Cody–Waite reduction
/// `x = k·ln 2 + r` (`|r| ≤ ln 2 / 2`), a degree-7 Taylor polynomial of `e^r` (truncation
/// below 6e-9 relative) and `2^k` built in the exponent bits. Inputs below −87 are taken as
/// −87 (`e^−87` ≈ 1.6e-38; the caller multiplies it by a factor ≤ 1 that makes it vanish).
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    /// 1.5 · 2^23: adding and subtracting it rounds an |f32| < 2^22 to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    /// ln 2 split so that `k · LN2_HI` is exact for |k| < 2^9.
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    /// The bits of [`ROUND`]: `ROUND + k` has the bits `ROUND_BITS + k` for |k| < 2^22.
    const ROUND_BITS: u32 = 0x4B40_0000;
    let x = if x < -87.0 { -87.0 } else { x };
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let k = shifted - ROUND;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r / 5040.0))))));
    // k ∈ [−126, 0]: the biased exponent k + 127 is that of a normal float. It is read from
    // the bits of `shifted` (integer ops that vectorize; a float-to-int cast would not).
    f32::from_bits(shifted.to_bits().wrapping_sub(ROUND_BITS - 127) << 23) * p
}

/// The loop of [`gelu_inplace`]: `1 + erf(z)` is `erfc(|z|)` for `z < 0` (no cancellation on
/// the negative tail) and `2 − erfc(z)` otherwise.
#[inline(always)]
fn gelu_body(x: &mut [f32]) {
    for v in x {
        let z = *v * std::f32::consts::FRAC_1_SQRT_2;
        let a = z.abs();
        let t = 1.0 / (1.0 + ERF_P * a);
        let poly = t * (ERF_A[0] + t * (ERF_A[1] + t * (ERF_A[2] + t * (ERF_A[3] + t * ERF_A[4]))));
        let erfc = poly * exp_nonpositive(-(a * a));
        let one_plus_erf = if z < 0.0 { erfc } else { 2.0 - erfc };
        *v = *v * 0.5 * one_plus_erf;
    }
}

wide_twin! {
    /// torch `nn.GELU()` (exact form, `approximate='none'`): `x·½·(1 + erf(x/√2))` in place,
    /// with `erf` from Abramowitz & Stegun 7.1.26 (absolute error ≤ 1.5e-7, the formula of
    /// ATen's vectorized CPU `erf`) and a branch-free `exp`: vectorized, sixteen lanes on
    /// AVX-512, eight on AVX2. NaN stays NaN, `+∞` stays `+∞`.
    pub fn gelu_inplace(x: &mut [f32]) = gelu_body;
}

/// Reference twin of [`gelu_inplace`]: the same formula in f64 (`libm::erf`).
pub fn gelu_reference(x: f32) -> f32 {
    let v = f64::from(x);
    (v * 0.5 * (1.0 + libm::erf(v / std::f64::consts::SQRT_2))) as f32
}

/// Logistic sigmoid `1/(1+e^-x)`, computed without overflow for large |x|.
pub fn sigmoid(x: f32) -> f32 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// [`sigmoid`] in place.
pub fn sigmoid_inplace(x: &mut [f32]) {
    for v in x {
        *v = sigmoid(*v);
    }
}

/// Numerically stable softmax over each row of `x` (rows of `cols` values), in place.
///
/// Rows that are entirely `-inf` become all zeros (torch would give NaN).
///
/// # Panics
/// If `cols == 0` while `x` is non-empty.
pub fn softmax_rows_inplace(x: &mut [f32], cols: usize) {
    if x.is_empty() {
        return;
    }
    assert!(cols > 0, "softmax: cols must be > 0");
    for row in x.chunks_mut(cols) {
        softmax_inplace(row);
    }
}

/// Numerically stable softmax of one slice, in place (all `-inf` → zeros).
pub fn softmax_inplace(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if max == f32::NEG_INFINITY {
        row.fill(0.0);
        return;
    }
    let mut sum = 0.0f32;
    for v in row.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    let inv = 1.0 / sum;
    for v in row.iter_mut() {
        *v *= inv;
    }
}

/// Orders (value desc, index asc); NaN counts as the lowest value.
fn desc_then_index(values: &[f32], a: usize, b: usize) -> std::cmp::Ordering {
    let key = |i: usize| {
        if values[i].is_nan() {
            f32::NEG_INFINITY
        } else {
            values[i]
        }
    };
    key(b).total_cmp(&key(a)).then(a.cmp(&b))
}

/// Indices of the `k` largest values, sorted by value descending. Ties go to the lower index first
/// (like a stable descending sort); NaN ranks lowest. `k` is clamped to `values.len()`.
pub fn topk_indices(values: &[f32], k: usize) -> Vec<usize> {
    let mut out = Vec::with_capacity(values.len());
    topk_indices_into(values, k, &mut out);
    out
}

/// [`topk_indices`] writing into `out` (cleared first). `out` is used as scratch for all
/// `values.len()` indices, so once its capacity reaches that, calls allocate nothing.
pub fn topk_indices_into(values: &[f32], k: usize, out: &mut Vec<usize>) {
    out.clear();
    out.extend(0..values.len());
    let k = k.min(values.len());
    if k == 0 {
        out.clear();
        return;
    }
    if k < values.len() {
        out.select_nth_unstable_by(k - 1, |&a, &b| desc_then_index(values, a, b));
        out.truncate(k);
    }
    // The order is total (index breaks ties), so an unstable sort is deterministic.
    out.sort_unstable_by(|&a, &b| desc_then_index(values, a, b));
}

/// Index of the largest value (first one on ties); NaN is ignored. `None` if empty or all NaN.
pub fn argmax(values: &[f32]) -> Option<usize> {
    let mut best: Option<usize> = None;
    for (i, &v) in values.iter().enumerate() {
        if v.is_nan() {
            continue;
        }
        if best.is_none_or(|b| v > values[b]) {
            best = Some(i);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::randn;

    #[test]
    fn gelu_matches_f64_twin_and_known_values() {
        // A dense sweep over [-12, 12] and random values: within 1e-6 of the f64 libm twin
        // (relative above 1 in magnitude, absolute below).
        let sweep = (0..48_001).map(|i| -12.0 + i as f32 * 5e-4);
        let x: Vec<f32> = sweep
            .chain(randn(1000, 9).iter().map(|v| v * 4.0))
            .collect();
        let mut y = x.clone();
        gelu_inplace(&mut y);
        for (a, b) in y.iter().zip(&x) {
            let r = gelu_reference(*b);
            assert!(
                (a - r).abs() <= 1e-6 * r.abs().max(1.0),
                "gelu({b}) = {a} vs {r}"
            );
        }
        // The dispatched (AVX-512 or AVX2 where present) and baseline builds agree bit for bit.
        let mut base = x.clone();
        gelu_body(&mut base);
        assert!(y.iter().zip(&base).all(|(a, b)| a.to_bits() == b.to_bits()));
        // torch.nn.GELU()(torch.tensor([-1., 0., 1., 3.]))
        let mut k = [-1.0f32, 0.0, 1.0, 3.0];
        gelu_inplace(&mut k);
        for (a, b) in k
            .iter()
            .zip([-0.158_655_25f32, 0.0, 0.841_344_7, 2.995_950_4])
        {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        let mut special = [f32::NAN, f32::INFINITY, 1e30, -1e30];
        gelu_inplace(&mut special);
        assert!(special[0].is_nan());
        assert_eq!(&special[1..], &[f32::INFINITY, 1e30, -0.0]);
    }

    #[test]
    fn softmax_hand_checked() {
        let mut x = [0.0, 2f32.ln()];
        softmax_rows_inplace(&mut x, 2);
        assert!((x[0] - 1.0 / 3.0).abs() < 1e-6 && (x[1] - 2.0 / 3.0).abs() < 1e-6);
        let mut big = [1000.0, 1000.0, f32::NEG_INFINITY, f32::NEG_INFINITY];
        softmax_rows_inplace(&mut big, 2);
        assert_eq!(big, [0.5, 0.5, 0.0, 0.0]);
    }

    #[test]
    fn sigmoid_relu() {
        assert_eq!(sigmoid(0.0), 0.5);
        assert!(sigmoid(-200.0) >= 0.0 && sigmoid(200.0) <= 1.0);
        let mut x = [-1.0, 0.0, 2.0, -0.0, f32::NAN, f32::NEG_INFINITY];
        relu_inplace(&mut x);
        assert_eq!(&x[..3], &[0.0, 0.0, 2.0]);
        assert!(x[3] == 0.0 && x[3].is_sign_negative() && x[4].is_nan() && x[5] == 0.0);
    }

    #[test]
    fn topk_matches_stable_sort() {
        let mut v = randn(500, 5);
        v[10] = v[20]; // a tie
        v[30] = f32::NAN;
        let mut reference: Vec<usize> = (0..v.len()).collect();
        reference.sort_by(|&a, &b| desc_then_index(&v, a, b));
        for k in [0, 1, 7, 300, 500, 900] {
            assert_eq!(topk_indices(&v, k), reference[..k.min(500)].to_vec());
        }
        assert_eq!(topk_indices(&[1.0, 3.0, 3.0, 2.0], 3), vec![1, 2, 3]);
    }

    #[test]
    fn argmax_first_on_ties() {
        assert_eq!(argmax(&[1.0, 3.0, 3.0, f32::NAN]), Some(1));
        assert_eq!(argmax(&[]), None);
    }
}
