//! The official agent's JPEG round trip: every camera frame is encoded at quality 20 and
//! decoded again before the resize (`aligndrive_b2d_agent.py AlignDriveAgent.tick`:
//! `cv2.imencode('.jpg', img, [IMWRITE_JPEG_QUALITY, 20])` then `cv2.imdecode(..,
//! IMREAD_COLOR)`, OpenCV 4.8.1 with libjpeg-turbo). It reproduces the compression artefacts
//! the model was evaluated with.
//!
//! Encoder `jpeg-encoder` with libjpeg's defaults where they change pixels: the standard
//! (Annex K) tables scaled by libjpeg's quality formula, 4:2:0 chroma subsampling by box
//! average (libjpeg's `h2v2_downsample`; the crate's own default is the top-left pixel).
//! Decoder `zune-jpeg` (integer IDCT, libjpeg-turbo's "fancy" triangle upsampling). The DCT
//! rounding of both differs from libjpeg-turbo's in the last bit, so the decoded pixels are
//! close to, not identical with, OpenCV's; `docs/camera-input.md` gives the measured size.

use jpeg_encoder::{ChromaSubsamplingMethod, ColorType, Encoder, SamplingFactor};
use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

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
    /// The encoder failed.
    #[error("JPEG encoding failed: {0}")]
    Encode(String),
    /// The decoder failed or returned another size or colour layout.
    #[error("JPEG decoding failed: {0}")]
    Decode(String),
}

/// Encodes and decodes BGR frames of one size, reusing its byte buffer.
#[derive(Debug)]
pub struct JpegRoundTrip {
    quality: u8,
    width: usize,
    height: usize,
    /// The encoded stream (capacity kept between frames).
    encoded: Vec<u8>,
}

impl JpegRoundTrip {
    /// A round trip at `quality` (1..=100) for `width` x `height` BGR frames.
    pub fn new(quality: u8, width: usize, height: usize) -> Result<Self, JpegError> {
        if width == 0 || height == 0 || width > 65535 || height > 65535 {
            return Err(JpegError::Size { width, height });
        }
        Ok(Self {
            quality: quality.clamp(1, 100),
            width,
            height,
            // A quality-20 stream is a few percent of the raw frame; the buffer grows once
            // if a frame needs more and keeps that capacity.
            encoded: Vec::with_capacity(width * height * 3 / 4 + 4096),
        })
    }

    /// The quality.
    pub fn quality(&self) -> u8 {
        self.quality
    }

    /// Bytes of the last encoded stream.
    pub fn encoded_len(&self) -> usize {
        self.encoded.len()
    }

    /// Encodes `src` (BGR, row-major) and decodes it into `dst` (same layout).
    pub fn run(&mut self, src: &[u8], dst: &mut [u8]) -> Result<(), JpegError> {
        let want = self.width * self.height * 3;
        for (what, got) in [("source", src.len()), ("destination", dst.len())] {
            if got != want {
                return Err(JpegError::Buffer {
                    what,
                    got,
                    want,
                    width: self.width,
                    height: self.height,
                });
            }
        }
        self.encoded.clear();
        let mut enc = Encoder::new(&mut self.encoded, self.quality);
        enc.set_sampling_factor(SamplingFactor::F_2_2);
        enc.set_chroma_subsampling_method(ChromaSubsamplingMethod::Average);
        // Sides were checked at construction.
        enc.encode(src, self.width as u16, self.height as u16, ColorType::Bgr)
            .map_err(|e| JpegError::Encode(e.to_string()))?;
        let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::BGR);
        let mut dec = JpegDecoder::new_with_options(ZCursor::new(&self.encoded[..]), options);
        dec.decode_headers()
            .map_err(|e| JpegError::Decode(format!("{e:?}")))?;
        let dims = dec.dimensions();
        let bytes = dec.output_buffer_size();
        if dims != Some((self.width, self.height)) || bytes != Some(want) {
            return Err(JpegError::Decode(format!(
                "decoded {dims:?} ({bytes:?} bytes), encoded {}x{}",
                self.width, self.height
            )));
        }
        dec.decode_into(dst)
            .map_err(|e| JpegError::Decode(format!("{e:?}")))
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
        assert!(rt.encoded_len() > 0 && rt.encoded_len() < src.len() / 4);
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
