//! Pillow's antialiased bicubic resize (`Image.resize(size)`, Pillow 10.4 default
//! `Resampling.BICUBIC` for RGB images), as the official `ResizeCropFlipImage` applies it.
//!
//! Pillow (`libImaging/Resample.c`) convolves with the cubic kernel of `a = −0.5` (support
//! 2), widened by the scale factor when it shrinks (antialiasing: support 2 x 2.5 = 5 input
//! pixels each side for 1600 -> 640), normalises each output pixel's weights over the taps
//! inside the image, rounds to u8 after the horizontal pass, then runs the vertical pass on
//! that u8 image. The `resize` crate's `Type::Catrom` is the same kernel (Catmull-Rom, B = 0,
//! C = 0.5) with the same centre `(o + 0.5)·scale − 0.5`, widened support and per-pixel
//! normalisation over the clamped taps; it computes its coefficients once, when the resizer is
//! made, and keeps its row buffer, so a resize allocates nothing (fast_image_resize, used
//! before, recomputes its coefficient tables on every call: 71 allocations per pass at tiny).
//! Two differences to Pillow remain, and this module removes the first:
//! * order of the passes and the intermediate rounding: the crate runs both axes in one call
//!   on f32 accumulators; this resizer makes two single-axis resizers, horizontal then
//!   vertical, with the u8 intermediate in its own buffer, exactly Pillow's order and rounding
//!   (round half up, clamp, as Pillow's `clip8`). The unchanged axis of each resizer has the
//!   weights `[0, 0, 1, 0, 0]` (the kernel is exactly 0 at ±1 and ±2), an exact identity;
//! * precision: the crate's coefficients and sums are f32, Pillow's coefficients 22-bit fixed
//!   point, so a sum that lands within ~1e-3 of a rounding boundary can round the other way:
//!   at most 1 (u8) apart (tests/pillow_resize.rs measures it on a Pillow 10.4 fixture).

use resize::formats::Rgb;
use resize::{Pixel, Resizer, Type};
use rgb::FromSlice;

/// Why a resize failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ResizeError {
    /// A buffer does not hold one BGR image of its size.
    #[error(
        "bicubic resize {src_w}x{src_h} -> {dst_w}x{dst_h}: {what} holds {got} bytes, needs {want}"
    )]
    Buffer {
        /// Which buffer.
        what: &'static str,
        /// Bytes given.
        got: usize,
        /// Bytes needed.
        want: usize,
        /// Source width.
        src_w: usize,
        /// Source height.
        src_h: usize,
        /// Destination width.
        dst_w: usize,
        /// Destination height.
        dst_h: usize,
    },
    /// A zero or too large size.
    #[error("bicubic resize {src_w}x{src_h} -> {dst_w}x{dst_h}: sizes must be 1..=65535")]
    Size {
        /// Source width.
        src_w: usize,
        /// Source height.
        src_h: usize,
        /// Destination width.
        dst_w: usize,
        /// Destination height.
        dst_h: usize,
    },
    /// The resizer refused the images.
    #[error("bicubic resize failed: {0}")]
    Resizer(String),
}

/// One single-axis pass of [`PillowBicubic`] (`None` where that axis keeps its size: Pillow
/// skips the pass then).
type Pass = Option<Resizer<Rgb<u8, u8>>>;

/// Resizes 3-channel u8 images of one size to another, as Pillow's BICUBIC does.
pub struct PillowBicubic {
    horizontal: Pass,
    vertical: Pass,
    src: (usize, usize),
    dst: (usize, usize),
    /// The horizontal pass's output `[src_h, dst_w, 3]`, allocated once.
    mid: Vec<u8>,
}

impl std::fmt::Debug for PillowBicubic {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PillowBicubic")
            .field("src", &self.src)
            .field("dst", &self.dst)
            .finish()
    }
}

impl PillowBicubic {
    /// A resizer from `src_w` x `src_h` to `dst_w` x `dst_h` (its coefficient tables and
    /// buffers are made here, once).
    pub fn new(
        src_w: usize,
        src_h: usize,
        dst_w: usize,
        dst_h: usize,
    ) -> Result<Self, ResizeError> {
        let ok = |v: usize| (1..=65535).contains(&v);
        if !(ok(src_w) && ok(src_h) && ok(dst_w) && ok(dst_h)) {
            return Err(ResizeError::Size {
                src_w,
                src_h,
                dst_w,
                dst_h,
            });
        }
        let pass = |w1, h1, w2, h2, needed: bool| -> Result<Pass, ResizeError> {
            if !needed {
                return Ok(None);
            }
            resize::new(w1, h1, w2, h2, Pixel::RGB8, Type::Catrom)
                .map(Some)
                .map_err(|e| ResizeError::Resizer(format!("{e:?}")))
        };
        Ok(Self {
            horizontal: pass(src_w, src_h, dst_w, src_h, src_w != dst_w)?,
            vertical: pass(dst_w, src_h, dst_w, dst_h, src_h != dst_h)?,
            src: (src_w, src_h),
            dst: (dst_w, dst_h),
            mid: vec![0; dst_w * src_h * 3],
        })
    }

    /// Resizes `src` (`[src_h, src_w, 3]`) into `dst` (`[dst_h, dst_w, 3]`). Allocates
    /// nothing.
    pub fn run(&mut self, src: &[u8], dst: &mut [u8]) -> Result<(), ResizeError> {
        let ((sw, sh), (dw, dh)) = (self.src, self.dst);
        let err = |what, got, want| ResizeError::Buffer {
            what,
            got,
            want,
            src_w: sw,
            src_h: sh,
            dst_w: dw,
            dst_h: dh,
        };
        if src.len() != sw * sh * 3 {
            return Err(err("source", src.len(), sw * sh * 3));
        }
        if dst.len() != dw * dh * 3 {
            return Err(err("destination", dst.len(), dw * dh * 3));
        }
        let fail = |e: resize::Error| ResizeError::Resizer(format!("{e:?}"));
        match (&mut self.horizontal, &mut self.vertical) {
            (Some(h), Some(v)) => {
                h.resize(src.as_rgb(), self.mid.as_rgb_mut())
                    .map_err(fail)?;
                v.resize(self.mid.as_rgb(), dst.as_rgb_mut()).map_err(fail)
            }
            (Some(p), None) | (None, Some(p)) => {
                p.resize(src.as_rgb(), dst.as_rgb_mut()).map_err(fail)
            }
            (None, None) => {
                dst.copy_from_slice(src);
                Ok(())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pillow's algorithm in f64 (no fixed point): the reference twin of the crate's
    /// convolution for the unit test (horizontal pass, u8 rounding, vertical pass).
    fn reference(src: &[u8], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<u8> {
        fn cubic(x: f64) -> f64 {
            let (a, x) = (-0.5, x.abs());
            if x < 1.0 {
                ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
            } else if x < 2.0 {
                (((x - 5.0) * x + 8.0) * x - 4.0) * a
            } else {
                0.0
            }
        }
        fn weights(insize: usize, outsize: usize) -> Vec<(usize, Vec<f64>)> {
            let scale = insize as f64 / outsize as f64;
            let fs = scale.max(1.0);
            let support = 2.0 * fs;
            (0..outsize)
                .map(|o| {
                    let c = (o as f64 + 0.5) * scale;
                    let lo = ((c - support + 0.5).floor().max(0.0)) as usize;
                    let hi = ((c + support + 0.5).floor() as usize).min(insize);
                    let w: Vec<f64> = (lo..hi).map(|x| cubic((x as f64 - c + 0.5) / fs)).collect();
                    let s: f64 = w.iter().sum();
                    (lo, w.into_iter().map(|v| v / s).collect())
                })
                .collect()
        }
        let clip = |v: f64| v.round().clamp(0.0, 255.0) as u8;
        let wx = weights(sw, dw);
        let mut mid = vec![0u8; sh * dw * 3];
        for y in 0..sh {
            for (x, (lo, w)) in wx.iter().enumerate() {
                for ch in 0..3 {
                    let s: f64 = w
                        .iter()
                        .enumerate()
                        .map(|(k, wk)| wk * f64::from(src[(y * sw + lo + k) * 3 + ch]))
                        .sum();
                    mid[(y * dw + x) * 3 + ch] = clip(s);
                }
            }
        }
        let wy = weights(sh, dh);
        let mut out = vec![0u8; dh * dw * 3];
        for (y, (lo, w)) in wy.iter().enumerate() {
            for x in 0..dw {
                for ch in 0..3 {
                    let s: f64 = w
                        .iter()
                        .enumerate()
                        .map(|(k, wk)| wk * f64::from(mid[((lo + k) * dw + x) * 3 + ch]))
                        .sum();
                    out[(y * dw + x) * 3 + ch] = clip(s);
                }
            }
        }
        out
    }

    #[test]
    fn matches_the_float_reference_within_one() {
        let (sw, sh, dw, dh) = (100, 50, 40, 20);
        let mut s = 12345u32;
        let src: Vec<u8> = (0..sw * sh * 3)
            .map(|i| {
                s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                // Edges and noise: a checkerboard of 7-px cells plus noise.
                let p = i / 3;
                let cell = ((p % sw) / 7 + (p / sw) / 7) % 2;
                (cell as u32 * 180 + (s >> 27)) as u8
            })
            .collect();
        let mut dst = vec![0u8; dw * dh * 3];
        let mut r = PillowBicubic::new(sw, sh, dw, dh).unwrap();
        r.run(&src, &mut dst).unwrap();
        let want = reference(&src, sw, sh, dw, dh);
        let max = dst
            .iter()
            .zip(&want)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap_or(0);
        assert!(max <= 1, "max difference {max}");
        // Twice on the same buffers: same result (no state carried over).
        let first = dst.clone();
        r.run(&src, &mut dst).unwrap();
        assert_eq!(first, dst);
    }

    #[test]
    fn single_axis_and_identity_resizes_match_the_reference() {
        let (sw, sh) = (30, 20);
        let src: Vec<u8> = (0..sw * sh * 3).map(|i| ((i * 37) % 251) as u8).collect();
        for (dw, dh) in [(12, 20), (30, 8), (30, 20)] {
            let mut dst = vec![0u8; dw * dh * 3];
            PillowBicubic::new(sw, sh, dw, dh)
                .unwrap()
                .run(&src, &mut dst)
                .unwrap();
            let want = reference(&src, sw, sh, dw, dh);
            let max = dst.iter().zip(&want).map(|(a, b)| a.abs_diff(*b)).max();
            assert!(max <= Some(1), "{dw}x{dh}: max difference {max:?}");
        }
    }

    #[test]
    fn constant_image_stays_constant() {
        let src = vec![77u8; 50 * 30 * 3];
        let mut dst = vec![0u8; 20 * 12 * 3];
        PillowBicubic::new(50, 30, 20, 12)
            .unwrap()
            .run(&src, &mut dst)
            .unwrap();
        assert!(dst.iter().all(|v| *v == 77));
    }

    #[test]
    fn wrong_buffers_are_refused() {
        let mut r = PillowBicubic::new(10, 10, 4, 4).unwrap();
        let mut dst = vec![0u8; 4 * 4 * 3];
        assert!(matches!(
            r.run(&[0u8; 5], &mut dst),
            Err(ResizeError::Buffer { what: "source", .. })
        ));
        assert!(PillowBicubic::new(0, 10, 4, 4).is_err());
    }
}
