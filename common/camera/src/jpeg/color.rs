//! libjpeg-turbo's colour conversion and chroma resampling, in its fixed point: RGB to YCbCr
//! (`jccolor.c`, `rgb_ycc_convert`), 2x2 box downsampling with its alternating rounding bias
//! (`jcsample.c`, `h2v2_downsample`), the triangle ("fancy") 2x2 upsampling (`jdsample.c`,
//! `h2v2_fancy_upsample`, or plain replication for a chroma plane two samples wide or less,
//! `h2v2_upsample`) and YCbCr to RGB (`jdcolor.c`, `ycc_rgb_convert`). 16 fractional bits.

/// Fractional bits of the colour constants (`SCALEBITS`).
const SCALE_BITS: u32 = 16;
/// `ONE_HALF`.
const HALF: i32 = 1 << (SCALE_BITS - 1);
/// `CBCR_OFFSET`: the chroma centre, 128, in fixed point.
const CBCR_OFFSET: i32 = 128 << SCALE_BITS;

/// `FIX(x)` of libjpeg's colour code: `x * 2^16`, rounded half up.
const fn fix(x: f64) -> i32 {
    (x * (1u32 << SCALE_BITS) as f64 + 0.5) as i32
}

const Y_R: i32 = fix(0.29900);
const Y_G: i32 = fix(0.58700);
const Y_B: i32 = fix(0.11400);
const CB_R: i32 = fix(0.16874);
const CB_G: i32 = fix(0.33126);
const C_HALF: i32 = fix(0.50000);
const CR_G: i32 = fix(0.41869);
const CR_B: i32 = fix(0.08131);
const R_CR: i32 = fix(1.40200);
const B_CB: i32 = fix(1.77200);
const G_CR: i32 = fix(0.71414);
const G_CB: i32 = fix(0.34414);

/// One BGR pixel to (Y, Cb, Cr). The chroma rounding is 0.5 - 2^-16, as libjpeg's (its maximum
/// stays 255 without a clamp).
#[inline(always)]
pub(crate) fn bgr_to_ycc(b: u8, g: u8, r: u8) -> (u8, u8, u8) {
    let (b, g, r) = (i32::from(b), i32::from(g), i32::from(r));
    let y = (Y_R * r + Y_G * g + Y_B * b + HALF) >> SCALE_BITS;
    let cb = (-CB_R * r - CB_G * g + C_HALF * b + CBCR_OFFSET + HALF - 1) >> SCALE_BITS;
    let cr = (C_HALF * r - CR_G * g - CR_B * b + CBCR_OFFSET + HALF - 1) >> SCALE_BITS;
    (y as u8, cb as u8, cr as u8)
}

/// One (Y, Cb, Cr) sample to BGR, clamped to 0..=255.
#[inline(always)]
pub(crate) fn ycc_to_bgr(y: u8, cb: u8, cr: u8) -> [u8; 3] {
    let (y, cb, cr) = (i32::from(y), i32::from(cb) - 128, i32::from(cr) - 128);
    let r = y + ((R_CR * cr + HALF) >> SCALE_BITS);
    let g = y + ((-G_CB * cb + HALF - G_CR * cr) >> SCALE_BITS);
    let b = y + ((B_CB * cb + HALF) >> SCALE_BITS);
    [
        b.clamp(0, 255) as u8,
        g.clamp(0, 255) as u8,
        r.clamp(0, 255) as u8,
    ]
}

/// `h2v2_downsample`: each output sample is the mean of a 2x2 input square, rounded with a bias
/// of 1 and 2 alternately along the row. `top` and `bottom` hold `2 * out.len()` samples.
#[inline(always)]
pub(crate) fn downsample_row(top: &[u8], bottom: &[u8], out: &mut [u8]) {
    for (k, ((o, t), b)) in out
        .iter_mut()
        .zip(top.chunks_exact(2))
        .zip(bottom.chunks_exact(2))
        .enumerate()
    {
        let bias = 1 + (k as u16 & 1);
        let sum = u16::from(t[0]) + u16::from(t[1]) + u16::from(b[0]) + u16::from(b[1]);
        *o = ((sum + bias) >> 2) as u8;
    }
}

/// One output row of the 2x2 upsampling of a chroma plane: `near` is the chroma row the output
/// row lies in, `far` the next one above (for the upper output row) or below (the lower);
/// `out` gets `2 * near.len()` samples. Triangle weights 3/4 and 1/4 in both directions
/// (`h2v2_fancy_upsample`: rounding +8 and +7 alternately), or plain replication when the plane
/// is at most two samples wide (`h2v2_upsample`, as libjpeg-turbo picks it).
#[inline(always)]
pub(crate) fn upsample_row(near: &[u8], far: &[u8], out: &mut [u8]) {
    let n = near.len();
    if n <= 2 {
        for (pair, s) in out.chunks_exact_mut(2).zip(near) {
            pair.fill(*s);
        }
        return;
    }
    let col = |i: usize| 3 * i32::from(near[i]) + i32::from(far[i]);
    let mut this = col(0);
    let mut next = col(1);
    out[0] = ((this * 4 + 8) >> 4) as u8;
    out[1] = ((this * 3 + next + 7) >> 4) as u8;
    let mut last = this;
    this = next;
    for i in 1..n - 1 {
        next = col(i + 1);
        out[2 * i] = ((this * 3 + last + 8) >> 4) as u8;
        out[2 * i + 1] = ((this * 3 + next + 7) >> 4) as u8;
        last = this;
        this = next;
    }
    out[2 * n - 2] = ((this * 3 + last + 8) >> 4) as u8;
    out[2 * n - 1] = ((this * 4 + 7) >> 4) as u8;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn libjpegs_fixed_point_constants() {
        assert_eq!((Y_R, Y_G, Y_B), (19595, 38470, 7471));
        assert_eq!(
            (CB_R, CB_G, C_HALF, CR_G, CR_B),
            (11059, 21709, 32768, 27439, 5329)
        );
        assert_eq!((R_CR, B_CB, G_CR, G_CB), (91881, 116130, 46802, 22554));
    }

    #[test]
    fn colour_conversion_round_trips_to_within_its_rounding() {
        for b in (0..=255u8).step_by(5) {
            for g in (0..=255u8).step_by(7) {
                for r in (0..=255u8).step_by(3) {
                    let (y, cb, cr) = bgr_to_ycc(b, g, r);
                    let back = ycc_to_bgr(y, cb, cr);
                    for (x, want) in back.iter().zip([b, g, r]) {
                        assert!(
                            (i32::from(*x) - i32::from(want)).abs() <= 2,
                            "{b} {g} {r} -> {back:?}"
                        );
                    }
                }
            }
        }
        // Greys stay grey; the extremes stay in range without a clamp.
        assert_eq!(bgr_to_ycc(128, 128, 128), (128, 128, 128));
        assert_eq!(bgr_to_ycc(255, 255, 255), (255, 128, 128));
        assert_eq!(bgr_to_ycc(255, 0, 0).1, 255);
        assert_eq!(bgr_to_ycc(0, 0, 255).2, 255);
    }

    #[test]
    fn downsampling_alternates_its_rounding_bias() {
        // Sums of 5: (5 + 1) >> 2 = 1, then (5 + 2) >> 2 = 1; sums of 6: 1, then 2.
        let mut out = [0u8; 4];
        downsample_row(
            &[1, 1, 1, 1, 2, 1, 2, 1],
            &[2, 1, 2, 1, 2, 1, 2, 1],
            &mut out,
        );
        assert_eq!(out, [1, 1, 1, 2]);
    }

    #[test]
    fn upsampling_weighs_the_nearer_sample_three_times() {
        let mut out = [0u8; 8];
        upsample_row(&[0, 64, 128, 255], &[0, 64, 128, 255], &mut out);
        // Interior samples: (3 * this + neighbour) / 4 along the row.
        assert_eq!(out, [0, 16, 48, 80, 112, 160, 223, 255]);
        let mut two = [0u8; 4];
        upsample_row(&[10, 20], &[0, 0], &mut two);
        assert_eq!(two, [10, 10, 20, 20], "a two-sample plane is replicated");
    }
}
