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

/// `e^d` for a max-subtracted logit `d ≤ 0` ([`exp_nonpositive`]), exactly 0 below −87 (where
/// `e^d` < 1.7e-38: a blocked key's `−∞` weighs nothing, as with libm's `exp`).
#[inline(always)]
fn softmax_exp(d: f32) -> f32 {
    let e = exp_nonpositive(d);
    if d < -87.0 { 0.0 } else { e }
}

/// The loop of [`softmax_rows_inplace`]: per row the max, the exponentials in one
/// branch-free pass (vectorized), the sum in index order, the scaling.
#[inline(always)]
fn softmax_rows_body(x: &mut [f32], cols: usize) {
    for row in x.chunks_mut(cols) {
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        if max == f32::NEG_INFINITY {
            row.fill(0.0);
            continue;
        }
        for v in row.iter_mut() {
            *v = softmax_exp(*v - max);
        }
        let sum: f32 = row.iter().fold(0.0, |s, v| s + v);
        let inv = 1.0 / sum;
        for v in row.iter_mut() {
            *v *= inv;
        }
    }
}

wide_twin! {
    /// The softmax loop on `cols`-value rows (see [`softmax_rows_inplace`]), compiled wide.
    fn softmax_rows_wide(x: &mut [f32], cols: usize) = softmax_rows_body;
}

/// Numerically stable softmax over each row of `x` (rows of `cols` values; a shorter last row
/// is a row too), in place; a row of only `−∞` becomes zeros. The exponential is the
/// crate's branch-free one (relative error a few ulp, vectorized: sixteen lanes on AVX-512,
/// eight on AVX2), not libm's per-value call, which took 5-6 % of the planning heads' time.
///
/// # Panics
/// If `cols == 0` while `x` is non-empty.
pub fn softmax_rows_inplace(x: &mut [f32], cols: usize) {
    if x.is_empty() {
        return;
    }
    assert!(cols > 0, "softmax: cols must be > 0");
    softmax_rows_wide(x, cols);
}

/// Numerically stable softmax of one slice, in place (all `-inf` → zeros); as
/// [`softmax_rows_inplace`] with one row.
pub fn softmax_inplace(row: &mut [f32]) {
    if !row.is_empty() {
        softmax_rows_wide(row, row.len());
    }
}

/// Groups that [`softmax_interleaved_inplace`] handles in one pass (more are done in passes
/// of this many).
const GROUP_PASS: usize = 32;

/// The loop of [`softmax_interleaved_inplace`] for groups `g0..g0 + w` (`w ≤ GROUP_PASS`).
#[inline(always)]
fn softmax_groups_body(x: &mut [f32], groups: usize, g0: usize, w: usize) {
    let mut max = [f32::NEG_INFINITY; GROUP_PASS];
    let mut sum = [0.0f32; GROUP_PASS];
    for chunk in x.chunks_mut(groups) {
        let part = &chunk[g0.min(chunk.len())..(g0 + w).min(chunk.len())];
        for (m, v) in max.iter_mut().zip(part) {
            *m = m.max(*v);
        }
    }
    for chunk in x.chunks_mut(groups) {
        let end = (g0 + w).min(chunk.len());
        let part = &mut chunk[g0.min(end)..end];
        for ((v, m), s) in part.iter_mut().zip(&max).zip(&mut sum) {
            *v = softmax_exp(*v - m);
            *s += *v;
        }
    }
    let inv: [f32; GROUP_PASS] = std::array::from_fn(|i| 1.0 / sum[i]);
    for chunk in x.chunks_mut(groups) {
        let end = (g0 + w).min(chunk.len());
        let part = &mut chunk[g0.min(end)..end];
        for (v, i) in part.iter_mut().zip(&inv) {
            *v *= i;
        }
    }
}

wide_twin! {
    /// [`softmax_groups_body`] compiled wide.
    fn softmax_groups_wide(x: &mut [f32], groups: usize, g0: usize, w: usize) = softmax_groups_body;
}

/// Softmax over each of `groups` interleaved sequences of `x` in place: value `j` belongs to
/// group `j % groups` (a deformable sampler's weights `[points, groups]` normalised over the
/// points of each group). Each group's max and sum run in index order; the exponential is
/// [`softmax_rows_inplace`]'s. A group of only `−∞` (impossible for finite logits) gives NaN,
/// as a plain `exp` loop does.
///
/// # Panics
/// If `groups == 0` while `x` is non-empty.
pub fn softmax_interleaved_inplace(x: &mut [f32], groups: usize) {
    if x.is_empty() {
        return;
    }
    assert!(groups > 0, "softmax: groups must be > 0");
    for g0 in (0..groups).step_by(GROUP_PASS) {
        softmax_groups_wide(x, groups, g0, GROUP_PASS.min(groups - g0));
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

    /// The f64 softmax of one sequence.
    fn softmax_f64(v: &[f32]) -> Vec<f32> {
        let m = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f64> = v.iter().map(|x| f64::from(x - m).exp()).collect();
        let s: f64 = e.iter().sum();
        e.iter().map(|x| (x / s) as f32).collect()
    }

    #[test]
    fn softmax_matches_f64_and_the_interleaved_one_each_group() {
        // rows shorter and longer than a vector, a ragged last row, wide logits
        for (n, cols) in [(7, 3), (64, 16), (1000, 30), (901, 100)] {
            let mut x: Vec<f32> = randn(n, 11).iter().map(|v| v * 20.0).collect();
            let want: Vec<f32> = x.chunks(cols).flat_map(softmax_f64).collect();
            softmax_rows_inplace(&mut x, cols);
            for (a, b) in x.iter().zip(&want) {
                assert!((a - b).abs() <= 2e-6 * b.max(1e-30) + 1e-37, "{a} vs {b}");
            }
        }
        // 8 and 40 groups (a second pass past 32), 13 points each
        for groups in [8, 40] {
            let x0: Vec<f32> = randn(13 * groups, 12).iter().map(|v| v * 10.0).collect();
            let mut x = x0.clone();
            softmax_interleaved_inplace(&mut x, groups);
            for g in 0..groups {
                let col: Vec<f32> = x0.iter().skip(g).step_by(groups).copied().collect();
                let got: Vec<f32> = x.iter().skip(g).step_by(groups).copied().collect();
                for (a, b) in got.iter().zip(softmax_f64(&col)) {
                    assert!((a - b).abs() <= 2e-6 * b.max(1e-30) + 1e-37, "{a} vs {b}");
                }
            }
        }
        let mut nan = [1.0, f32::NAN, 0.0];
        softmax_inplace(&mut nan);
        assert!(nan.iter().all(|v| v.is_nan()));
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
