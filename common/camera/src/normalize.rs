//! Crop, colour order and normalisation: the resized BGR image to one camera's slice of the
//! network input `[3, H, W]` (RGB planes).
//!
//! Official: `ResizeCropFlipImage` crops with Pillow (`img.crop((0, 8, 640, 360))`) and turns
//! the result into float32; `NormalizeMultiviewImage` (`to_rgb=True`) calls
//! `mmcv.imnormalize`, which converts BGR to RGB, subtracts the mean and multiplies by
//! `1 / std` (computed in float64, applied to the float32 image: the multiplier is rounded
//! to f32 once, and so is it here); `NuScenesSparse4DAdaptor` transposes HWC to CHW.

use aligndrive_config::InputConfig;

/// Why a normalisation failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum NormalizeError {
    /// A buffer does not match the sizes.
    #[error("normalise: {what} holds {got} values, needs {want}")]
    Buffer {
        /// Which buffer.
        what: &'static str,
        /// Values given.
        got: usize,
        /// Values needed.
        want: usize,
    },
    /// The crop does not lie inside the resized image.
    #[error(
        "crop {width}x{height} at ({left}, {top}) does not fit the {src_w}x{src_h} resized image"
    )]
    Crop {
        /// Crop width.
        width: usize,
        /// Crop height.
        height: usize,
        /// First column.
        left: usize,
        /// First row.
        top: usize,
        /// Resized width.
        src_w: usize,
        /// Resized height.
        src_h: usize,
    },
}

/// The crop and the per-channel affine map of the network input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalize {
    /// Resized image size `(w, h)`.
    src: (usize, usize),
    /// Crop corner `(left, top)`.
    corner: (usize, usize),
    /// Network input size `(w, h)`.
    out: (usize, usize),
    /// Source channel (in BGR order) of each output plane.
    channel: [usize; 3],
    /// Mean per output plane.
    mean: [f32; 3],
    /// `1 / std` per output plane (f64 reciprocal rounded to f32).
    inv_std: [f32; 3],
}

impl Normalize {
    /// The map of `input` for a network input of `width` x `height`.
    pub fn new(input: &InputConfig, width: usize, height: usize) -> Result<Self, NormalizeError> {
        let (src_w, src_h) = (input.resize_width, input.resize_height);
        let (left, top) = (input.crop_left, input.crop_top);
        if width == 0 || height == 0 || left + width > src_w || top + height > src_h {
            return Err(NormalizeError::Crop {
                width,
                height,
                left,
                top,
                src_w,
                src_h,
            });
        }
        Ok(Self {
            src: (src_w, src_h),
            corner: (left, top),
            out: (width, height),
            channel: if input.bgr_to_rgb {
                [2, 1, 0]
            } else {
                [0, 1, 2]
            },
            mean: input.mean,
            inv_std: input.std.map(|s| (1.0 / f64::from(s)) as f32),
        })
    }

    /// Values of one camera's network input (`3 · H · W`).
    pub fn out_len(&self) -> usize {
        3 * self.out.0 * self.out.1
    }

    /// Writes the crop of `resized` (`[src_h, src_w, 3]` BGR) into `out` (`[3, H, W]`).
    pub fn run(&self, resized: &[u8], out: &mut [f32]) -> Result<(), NormalizeError> {
        let ((sw, sh), (w, h)) = (self.src, self.out);
        if resized.len() != sw * sh * 3 {
            return Err(NormalizeError::Buffer {
                what: "resized image",
                got: resized.len(),
                want: sw * sh * 3,
            });
        }
        if out.len() != self.out_len() {
            return Err(NormalizeError::Buffer {
                what: "network input",
                got: out.len(),
                want: self.out_len(),
            });
        }
        let (left, top) = self.corner;
        for (plane, dst) in out.chunks_exact_mut(w * h).enumerate() {
            let (ch, mean, inv) = (self.channel[plane], self.mean[plane], self.inv_std[plane]);
            for (y, row) in dst.chunks_exact_mut(w).enumerate() {
                let start = ((top + y) * sw + left) * 3;
                let src = &resized[start..start + w * 3];
                for (o, px) in row.iter_mut().zip(src.chunks_exact(3)) {
                    *o = (f32::from(px[ch]) - mean) * inv;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crop_rgb_order_and_normalisation_by_hand() {
        // A 4x3 resized image, crop 2x2 at (1, 1); pixel (x, y) = BGR (10x + y, 100 + y, 200).
        let input = InputConfig {
            resize_width: 4,
            resize_height: 3,
            crop_left: 1,
            crop_top: 1,
            ..InputConfig::default()
        };
        let mut img = vec![0u8; 4 * 3 * 3];
        for y in 0..3 {
            for x in 0..4 {
                img[(y * 4 + x) * 3..(y * 4 + x) * 3 + 3].copy_from_slice(&[
                    (10 * x + y) as u8,
                    (100 + y) as u8,
                    200,
                ]);
            }
        }
        let n = Normalize::new(&input, 2, 2).unwrap();
        let mut out = vec![0.0f32; n.out_len()];
        n.run(&img, &mut out).unwrap();
        // Plane 0 is R = the BGR pixel's third byte (200) for every pixel.
        let r = (200.0f32 - 123.675) * (1.0 / 58.395f64) as f32;
        assert!(out[..4].iter().all(|v| *v == r), "{:?}", &out[..4]);
        // Plane 1 is G = 100 + y of the source row 1 + oy.
        let g = |y: usize| ((100 + y) as f32 - 116.28) * (1.0 / 57.12f64) as f32;
        assert_eq!(&out[4..8], &[g(1), g(1), g(2), g(2)]);
        // Plane 2 is B = 10x + y at source (1 + ox, 1 + oy).
        let b = |x: usize, y: usize| ((10 * x + y) as f32 - 103.53) * (1.0 / 57.375f64) as f32;
        assert_eq!(&out[8..12], &[b(1, 1), b(2, 1), b(1, 2), b(2, 2)]);
        // Hand-computed value of one entry: (21 − 103.53) / 57.375 = −1.438431...
        assert!((out[9] - (-1.438_431)).abs() < 1e-5, "{}", out[9]);
    }

    #[test]
    fn keeping_bgr_keeps_the_byte_order() {
        let input = InputConfig {
            resize_width: 1,
            resize_height: 1,
            crop_top: 0,
            bgr_to_rgb: false,
            mean: [0.0; 3],
            std: [1.0; 3],
            ..InputConfig::default()
        };
        let n = Normalize::new(&input, 1, 1).unwrap();
        let mut out = [0.0f32; 3];
        n.run(&[1, 2, 3], &mut out).unwrap();
        assert_eq!(out, [1.0, 2.0, 3.0]);
    }

    #[test]
    fn bad_crop_and_buffers_are_refused() {
        let input = InputConfig::default();
        assert!(Normalize::new(&input, 640, 353).is_err());
        let n = Normalize::new(&input, 640, 352).unwrap();
        let mut out = vec![0.0; n.out_len()];
        assert!(matches!(
            n.run(&[0u8; 3], &mut out),
            Err(NormalizeError::Buffer { .. })
        ));
    }
}
