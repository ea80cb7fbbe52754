//! The official agent's JPEG round trip: every camera frame is encoded at quality 20 and
//! decoded again before the resize (`aligndrive_b2d_agent.py AlignDriveAgent.tick`:
//! `cv2.imencode('.jpg', img, [IMWRITE_JPEG_QUALITY, 20])` then `cv2.imdecode(..,
//! IMREAD_COLOR)`, OpenCV 4.8.1 on libjpeg-turbo). It reproduces the compression artefacts the
//! model was evaluated with.
//!
//! A JPEG stream's entropy coding is lossless: what a round trip does to the pixels is its
//! lossy core alone. This module runs that core as libjpeg-turbo does with OpenCV's settings
//! (libjpeg's defaults: the Annex K tables scaled by `jpeg_quality_scaling` and limited to
//! baseline, 4:2:0, the accurate integer DCTs, fancy upsampling) and skips the Huffman coding
//! and the parsing that would only undo each other:
//!
//! 1. BGR to YCbCr ([`color::bgr_to_ycc`]); the image's right and bottom edges replicated out
//!    to whole blocks as `jcsample.c` and `jcprepct.c` pad them;
//! 2. Cb and Cr downsampled 2x2 ([`color::downsample_row`]);
//! 3. per 8x8 block of each plane: forward DCT, quantization, dequantization, inverse DCT
//!    ([`dct`]);
//! 4. Cb and Cr upsampled 2x2 with the triangle filter, rows beyond the plane replicated as
//!    `jdmainct.c` does ([`color::upsample_row`]), then YCbCr to BGR ([`color::ycc_to_bgr`]).
//!
//! Every buffer is made by [`JpegRoundTrip::new`]: a frame allocates nothing. Blocks that only
//! pad a minimum coded unit out (libjpeg's "dummy blocks") never reach a decoded pixel and are
//! not computed. `common/camera/tests/pillow_resize.rs` compares the result with libjpeg-turbo
//! 3.0.3's own round trip (through Pillow 10.4.0) on a 400x225 test image.

mod color;
mod dct;

use dct::Reciprocal;

/// Why a round trip failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum JpegError {
    /// A buffer does not hold one BGR frame of the configured size.
    #[error(
        "JPEG round trip of {width}x{height} BGR frames: {what} holds {got} bytes, needs {want}"
    )]
    Buffer {
        /// Which buffer.
        what: &'static str,
        /// Bytes given.
        got: usize,
        /// Bytes needed.
        want: usize,
        /// Frame width.
        width: usize,
        /// Frame height.
        height: usize,
    },
    /// The size does not fit a JPEG (sides up to 65535).
    #[error("a {width}x{height} frame cannot be JPEG-encoded (sides 1..=65535)")]
    Size {
        /// Frame width.
        width: usize,
        /// Frame height.
        height: usize,
    },
}

/// The Annex K luminance table (natural order), as `jcparam.c` holds it.
const LUMA_TABLE: [u16; 64] = [
    16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24, 40, 57, 69, 56,
    14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113,
    92, 49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99,
];

/// The Annex K chrominance table (natural order).
const CHROMA_TABLE: [u16; 64] = [
    17, 18, 24, 47, 99, 99, 99, 99, 18, 21, 26, 66, 99, 99, 99, 99, 24, 26, 56, 99, 99, 99, 99, 99,
    47, 66, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99,
    99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99,
];

/// `jpeg_set_quality(.., quality, force_baseline = TRUE)`: the table scaled by
/// `jpeg_quality_scaling` (5000 / q below 50, 200 - 2q from 50), rounded, kept within 1..=255.
fn scaled_table(basic: &[u16; 64], quality: u8) -> [u16; 64] {
    let q = u32::from(quality.clamp(1, 100));
    let scale = if q < 50 { 5000 / q } else { 200 - 2 * q };
    basic.map(|v| ((u32::from(v) * scale + 50) / 100).clamp(1, 255) as u16)
}

/// One component's plane through the lossy core: its samples padded to whole blocks, the
/// decoded samples, and its tables.
#[derive(Debug)]
struct Plane {
    /// Samples per row, a multiple of 8 (the component's blocks times 8).
    stride: usize,
    /// Rows, a multiple of 8.
    rows: usize,
    /// Samples holding image data per row (the decoder reads no further).
    width: usize,
    /// Rows holding image data.
    height: usize,
    /// The samples to encode, `stride * rows`.
    input: Vec<u8>,
    /// The decoded samples, `stride * rows`.
    output: Vec<u8>,
    /// Quantizer per coefficient (natural order).
    quantizer: [Reciprocal; 64],
    /// Dequantization multiplier per coefficient (the table, `[v][u]`).
    dequantize: dct::Lanes,
}

impl Plane {
    fn new(width: usize, height: usize, table: [u16; 64]) -> Self {
        let stride = width.div_ceil(8) * 8;
        let rows = height.div_ceil(8) * 8;
        Self {
            stride,
            rows,
            width,
            height,
            input: vec![0; stride * rows],
            output: vec![0; stride * rows],
            // The accurate DCT's output is 8x the orthonormal one: divisors are 8x the table.
            quantizer: table.map(|q| Reciprocal::new(u32::from(q) * 8)),
            dequantize: std::array::from_fn(|r| {
                std::array::from_fn(|c| i32::from(table[r * 8 + c]))
            }),
        }
    }

    /// Replicates the last data row down to the bottom of the plane (`expand_bottom_edge`; the
    /// rows' right edges were padded when they were written).
    #[inline(always)]
    fn pad_bottom(&mut self) {
        let s = self.stride;
        let (data, below) = self.input.split_at_mut(self.height * s);
        let last = &data[(self.height - 1) * s..];
        for row in below.chunks_exact_mut(s) {
            row.copy_from_slice(last);
        }
    }

    /// Every block encoded and decoded: `input` to `output`.
    #[inline(always)]
    fn code_blocks(&mut self) {
        let s = self.stride;
        for by in (0..self.rows).step_by(8) {
            for bx in (0..s).step_by(8) {
                let at = by * s + bx;
                let block: dct::Lanes = std::array::from_fn(|r| {
                    let src: &[u8; 8] =
                        self.input[at + r * s..][..8].try_into().expect("8 samples");
                    src.map(|x| i32::from(x) - 128)
                });
                let mut coefs = dct::forward(&block);
                for ((row, q), d) in coefs
                    .iter_mut()
                    .zip(self.quantizer.chunks_exact(8))
                    .zip(&self.dequantize)
                {
                    for ((v, q), d) in row.iter_mut().zip(q).zip(d) {
                        *v = q.quantize(*v) * d;
                    }
                }
                let samples = dct::inverse(&coefs);
                for (r, row) in samples.iter().enumerate() {
                    let dst = &mut self.output[at + r * s..][..8];
                    for (o, v) in dst.iter_mut().zip(row) {
                        *o = dct::range_limit(*v);
                    }
                }
            }
        }
    }

    /// Decoded data row `r`, clamped into the data rows (the decoder's context rows above the
    /// first and below the last row repeat them).
    #[inline(always)]
    fn decoded_row(&self, r: isize) -> &[u8] {
        let r = r.clamp(0, self.height as isize - 1) as usize;
        &self.output[r * self.stride..][..self.width]
    }
}

/// Whether this CPU can run the AVX2 build.
fn avx2_detected() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Runs BGR frames of one size through libjpeg-turbo's lossy round trip (see the module doc),
/// with every buffer made once.
#[derive(Debug)]
pub struct JpegRoundTrip {
    quality: u8,
    /// The frame's size is the luma plane's data size.
    luma: Plane,
    cb: Plane,
    cr: Plane,
    /// Two full-resolution rows of Cb and of Cr (padded to twice the chroma stride) for the
    /// downsampling.
    cb_rows: [Vec<u8>; 2],
    cr_rows: [Vec<u8>; 2],
    /// One upsampled row of Cb and of Cr (twice the chroma width).
    cb_up: Vec<u8>,
    cr_up: Vec<u8>,
    /// Run the AVX2 build (x86-64 CPUs that have it; see [`Self::with_avx2`]).
    avx2: bool,
}

impl JpegRoundTrip {
    /// A round trip at `quality` (1..=100) for `width` x `height` BGR frames.
    pub fn new(quality: u8, width: usize, height: usize) -> Result<Self, JpegError> {
        if width == 0 || height == 0 || width > 65535 || height > 65535 {
            return Err(JpegError::Size { width, height });
        }
        let quality = quality.clamp(1, 100);
        let luma_table = scaled_table(&LUMA_TABLE, quality);
        let chroma_table = scaled_table(&CHROMA_TABLE, quality);
        let (cw, ch) = (width.div_ceil(2), height.div_ceil(2));
        let cb = Plane::new(cw, ch, chroma_table);
        let full = 2 * cb.stride;
        Ok(Self {
            quality,
            luma: Plane::new(width, height, luma_table),
            cr: Plane::new(cw, ch, chroma_table),
            cb,
            cb_rows: [vec![0; full], vec![0; full]],
            cr_rows: [vec![0; full], vec![0; full]],
            cb_up: vec![0; 2 * cw],
            cr_up: vec![0; 2 * cw],
            avx2: avx2_detected(),
        })
    }

    /// The same round trip with the AVX2 build off (`false`) or on where the CPU has it
    /// (`true`): both give the same bytes; the tests run both.
    pub fn with_avx2(mut self, on: bool) -> Self {
        self.avx2 = on && avx2_detected();
        self
    }

    /// The quality.
    pub fn quality(&self) -> u8 {
        self.quality
    }

    /// Runs `src` (BGR, row-major) through the round trip into `dst` (same layout).
    pub fn run(&mut self, src: &[u8], dst: &mut [u8]) -> Result<(), JpegError> {
        let want = self.luma.width * self.luma.height * 3;
        for (what, got) in [("source", src.len()), ("destination", dst.len())] {
            if got != want {
                return Err(JpegError::Buffer {
                    what,
                    got,
                    want,
                    width: self.luma.width,
                    height: self.luma.height,
                });
            }
        }
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: the CPU has AVX2 (detected in `new`).
            unsafe { self.frame_avx2(src, dst) };
            return Ok(());
        }
        self.frame(src, dst);
        Ok(())
    }

    /// The whole round trip of a checked frame.
    #[inline(always)]
    fn frame(&mut self, src: &[u8], dst: &mut [u8]) {
        self.convert_and_downsample(src);
        for plane in [&mut self.luma, &mut self.cb, &mut self.cr] {
            plane.pad_bottom();
            plane.code_blocks();
        }
        self.upsample_and_convert(dst);
    }

    /// [`Self::frame`] compiled for AVX2 (eight 32-bit lanes with their multiplies, where the
    /// baseline x86-64 target has four and emulates them). Integer arithmetic only: the same
    /// bytes as the baseline build (`tests/pillow_resize.rs` runs both on libjpeg-turbo's fixtures).
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn frame_avx2(&mut self, src: &[u8], dst: &mut [u8]) {
        self.frame(src, dst);
    }

    /// Steps 1 and 2: luma straight into its plane, chroma two rows at a time (the last row
    /// repeated for an odd height) downsampled into its planes.
    #[inline(always)]
    fn convert_and_downsample(&mut self, src: &[u8]) {
        let (w, h) = (self.luma.width, self.luma.height);
        let ls = self.luma.stride;
        for cy in 0..self.cb.height {
            for k in 0..2 {
                let y = (2 * cy + k).min(h - 1);
                let pixels = &src[y * w * 3..(y + 1) * w * 3];
                let luma = &mut self.luma.input[y * ls..(y + 1) * ls];
                let (cb, cr) = (&mut self.cb_rows[k], &mut self.cr_rows[k]);
                for (x, px) in pixels.chunks_exact(3).enumerate() {
                    let (l, b, r) = color::bgr_to_ycc(px[0], px[1], px[2]);
                    luma[x] = l;
                    cb[x] = b;
                    cr[x] = r;
                }
                // `expand_right_edge`: luma to its plane's stride, chroma to twice the chroma
                // stride (so the downsampled row is whole, its padding made from these).
                let (ll, lb, lr) = (luma[w - 1], cb[w - 1], cr[w - 1]);
                luma[w..].fill(ll);
                cb[w..].fill(lb);
                cr[w..].fill(lr);
            }
            let s = self.cb.stride;
            color::downsample_row(
                &self.cb_rows[0],
                &self.cb_rows[1],
                &mut self.cb.input[cy * s..(cy + 1) * s],
            );
            color::downsample_row(
                &self.cr_rows[0],
                &self.cr_rows[1],
                &mut self.cr.input[cy * s..(cy + 1) * s],
            );
        }
    }

    /// Step 4: each chroma row gives two output rows (its upper one blends the row above, its
    /// lower one the row below), converted with the decoded luma into `dst`.
    #[inline(always)]
    fn upsample_and_convert(&mut self, dst: &mut [u8]) {
        let (w, h) = (self.luma.width, self.luma.height);
        let ls = self.luma.stride;
        for y in 0..h {
            let cy = (y / 2) as isize;
            let far = if y % 2 == 0 { cy - 1 } else { cy + 1 };
            color::upsample_row(
                self.cb.decoded_row(cy),
                self.cb.decoded_row(far),
                &mut self.cb_up,
            );
            color::upsample_row(
                self.cr.decoded_row(cy),
                self.cr.decoded_row(far),
                &mut self.cr_up,
            );
            let luma = &self.luma.output[y * ls..y * ls + w];
            let out = &mut dst[y * w * 3..(y + 1) * w * 3];
            for (x, px) in out.chunks_exact_mut(3).enumerate() {
                px.copy_from_slice(&color::ycc_to_bgr(luma[x], self.cb_up[x], self.cr_up[x]));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(w: usize, h: usize) -> Vec<u8> {
        (0..w * h * 3)
            .map(|i| {
                let (p, ch) = (i / 3, i % 3);
                let (x, y) = (p % w, p / w);
                ((x * 3 + y * 2 + ch * 60) % 256) as u8
            })
            .collect()
    }

    #[test]
    fn round_trip_is_lossy_but_close_and_keeps_channel_order() {
        let (w, h) = (64, 48);
        let mut src = scene(w, h);
        // A saturated red (BGR) square: its channels must stay in place.
        for y in 8..24 {
            for x in 8..24 {
                src[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&[0, 0, 255]);
            }
        }
        let mut dst = vec![0u8; src.len()];
        let mut rt = JpegRoundTrip::new(20, w, h).unwrap();
        rt.run(&src, &mut dst).unwrap();
        let mean = src
            .iter()
            .zip(&dst)
            .map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs())
            .sum::<f64>()
            / src.len() as f64;
        assert!(mean > 0.1 && mean < 20.0, "mean abs error {mean}");
        let centre = &dst[(16 * w + 16) * 3..(16 * w + 16) * 3 + 3];
        assert!(
            centre[2] > 200 && centre[0] < 60 && centre[1] < 60,
            "{centre:?}"
        );
        // Higher quality, smaller error.
        let mut hq = vec![0u8; src.len()];
        JpegRoundTrip::new(95, w, h)
            .unwrap()
            .run(&src, &mut hq)
            .unwrap();
        let mean_hq = src
            .iter()
            .zip(&hq)
            .map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs())
            .sum::<f64>()
            / src.len() as f64;
        assert!(mean_hq < mean);
    }

    #[test]
    fn wrong_sizes_are_refused() {
        let mut rt = JpegRoundTrip::new(20, 8, 8).unwrap();
        let mut dst = vec![0u8; 8 * 8 * 3];
        assert!(matches!(
            rt.run(&[0u8; 10], &mut dst),
            Err(JpegError::Buffer { what: "source", .. })
        ));
        assert!(JpegRoundTrip::new(20, 0, 8).is_err());
        assert!(JpegRoundTrip::new(20, 70_000, 8).is_err());
    }
}
