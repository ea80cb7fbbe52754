//! The official agent's preprocessing of the six native frames into the network input, with
//! every buffer allocated at construction.
//!
//! Per camera, in the official order (`aligndrive_b2d_agent.py tick` and `run_step`, the
//! inference config's `test_pipeline`): optional JPEG round trip ([`crate::jpeg`]) ->
//! Pillow bicubic resize ([`crate::resize`]) -> crop, BGR->RGB, normalise
//! ([`crate::normalize`]); and the projections: [`crate::ImageTransform`].
//!
//! Allocation: the frame-sized buffers (decoded JPEG, horizontal pass, resized image) and the
//! encoded stream are allocated here, once. The crates themselves still allocate small
//! temporaries on every call (fast_image_resize's coefficient tables, a few kB; the JPEG
//! encoder's and decoder's block and table state); `docs/camera-input.md` lists them.

use aligndrive_config::Config;
use aligndrive_config::InputConfig;

use crate::jpeg::{JpegError, JpegRoundTrip};
use crate::normalize::{Normalize, NormalizeError};
use crate::resize::{PillowBicubic, ResizeError};
use crate::transform::{ImageTransform, TransformError};

/// Why preprocessing failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum PreprocessError {
    /// The frames slice does not hold `cameras` native frames.
    #[error(
        "native frames hold {got} bytes, {cameras} cameras of {width}x{height}x3 need {want} \
         (check [input] native_width/native_height against the sensor)"
    )]
    Frames {
        /// Bytes given.
        got: usize,
        /// Bytes needed.
        want: usize,
        /// Cameras.
        cameras: usize,
        /// Native width.
        width: usize,
        /// Native height.
        height: usize,
    },
    /// The network input slice has the wrong length.
    #[error("network input holds {got} floats, {cameras} cameras need {want}")]
    Input {
        /// Floats given.
        got: usize,
        /// Floats needed.
        want: usize,
        /// Cameras.
        cameras: usize,
    },
    /// The JPEG round trip failed.
    #[error(transparent)]
    Jpeg(#[from] JpegError),
    /// The resize failed.
    #[error(transparent)]
    Resize(#[from] ResizeError),
    /// The crop or the normalisation failed.
    #[error(transparent)]
    Normalize(#[from] NormalizeError),
    /// The projection update failed.
    #[error(transparent)]
    Transform(#[from] TransformError),
}

/// Native frames in, network input and network projections out.
#[derive(Debug)]
pub struct Preprocessor {
    cameras: usize,
    native: (usize, usize),
    jpeg: Option<JpegRoundTrip>,
    resize: PillowBicubic,
    normalize: Normalize,
    transform: ImageTransform,
    /// One decoded JPEG frame (empty without the round trip).
    decoded: Vec<u8>,
    /// One resized frame `[resize_h, resize_w, 3]`.
    resized: Vec<u8>,
}

impl Preprocessor {
    /// The preprocessing of `input` for `cameras` cameras and a `width` x `height` network
    /// input.
    pub fn new(
        input: &InputConfig,
        cameras: usize,
        width: usize,
        height: usize,
    ) -> Result<Self, PreprocessError> {
        let (nw, nh) = (input.native_width, input.native_height);
        let jpeg = input
            .jpeg_round_trip
            .then(|| JpegRoundTrip::new(input.jpeg_quality, nw, nh))
            .transpose()?;
        Ok(Self {
            cameras,
            native: (nw, nh),
            decoded: if jpeg.is_some() {
                vec![0; nw * nh * 3]
            } else {
                Vec::new()
            },
            jpeg,
            resize: PillowBicubic::new(nw, nh, input.resize_width, input.resize_height)?,
            normalize: Normalize::new(input, width, height)?,
            transform: ImageTransform::from_config(input),
            resized: vec![0; input.resize_width * input.resize_height * 3],
        })
    }

    /// The preprocessing of a configuration (`[input]`, `[model]` cameras and image size).
    pub fn from_config(cfg: &Config) -> Result<Self, PreprocessError> {
        Self::new(
            &cfg.input,
            cfg.model.cameras,
            cfg.model.image_width,
            cfg.model.image_height,
        )
    }

    /// Floats of the network input `[cameras, 3, H, W]`.
    pub fn input_len(&self) -> usize {
        self.cameras * self.normalize.out_len()
    }

    /// Whether the JPEG round trip runs.
    pub fn jpeg_round_trip(&self) -> bool {
        self.jpeg.is_some()
    }

    /// The projection update.
    pub fn transform(&self) -> ImageTransform {
        self.transform
    }

    /// Preprocesses `frames` (`[cameras, native_h, native_w, 3]` BGR) into `images`
    /// (`[cameras, 3, H, W]`, RGB, normalised).
    pub fn images(&mut self, frames: &[u8], images: &mut [f32]) -> Result<(), PreprocessError> {
        let (w, h) = self.native;
        let per_cam = w * h * 3;
        if frames.len() != per_cam * self.cameras {
            return Err(PreprocessError::Frames {
                got: frames.len(),
                want: per_cam * self.cameras,
                cameras: self.cameras,
                width: w,
                height: h,
            });
        }
        if images.len() != self.input_len() {
            return Err(PreprocessError::Input {
                got: images.len(),
                want: self.input_len(),
                cameras: self.cameras,
            });
        }
        let out_len = self.normalize.out_len();
        for (frame, out) in frames
            .chunks_exact(per_cam)
            .zip(images.chunks_exact_mut(out_len))
        {
            let src = match &mut self.jpeg {
                Some(j) => {
                    j.run(frame, &mut self.decoded)?;
                    &self.decoded[..]
                }
                None => frame,
            };
            self.resize.run(src, &mut self.resized)?;
            self.normalize.run(&self.resized, out)?;
        }
        Ok(())
    }

    /// Writes the network-input projections (`[cameras, 4, 4]`) of the native ones.
    pub fn projections(&self, native: &[f32], network: &mut [f32]) -> Result<(), PreprocessError> {
        if native.len() != self.cameras * 16 {
            return Err(TransformError::Buffer {
                native: native.len(),
                network: network.len(),
                want: self.cameras * 16,
            }
            .into());
        }
        Ok(self.transform.apply(native, network)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Config {
        Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap()
    }

    fn frames(cfg: &Config) -> Vec<u8> {
        let i = &cfg.input;
        let n = cfg.model.cameras * i.native_camera_bytes();
        (0..n).map(|k| ((k * 7 + k / 977) % 251) as u8).collect()
    }

    #[test]
    fn tiny_frames_become_the_network_input() {
        let cfg = tiny();
        let mut p = Preprocessor::from_config(&cfg).unwrap();
        assert!(p.jpeg_round_trip());
        let f = frames(&cfg);
        let mut img = vec![f32::NAN; p.input_len()];
        p.images(&f, &mut img).unwrap();
        assert!(img.iter().all(|x| x.is_finite() && x.abs() < 3.0));
        assert_eq!(
            img.len(),
            cfg.model.cameras * 3 * cfg.model.image_height * cfg.model.image_width
        );
        // Without the round trip the same frames give a (slightly) different input.
        let mut raw = cfg.input.clone();
        raw.jpeg_round_trip = false;
        let (w, h) = (cfg.model.image_width, cfg.model.image_height);
        let mut q = Preprocessor::new(&raw, cfg.model.cameras, w, h).unwrap();
        let mut img2 = vec![0.0; q.input_len()];
        q.images(&f, &mut img2).unwrap();
        assert_ne!(img, img2);
    }

    #[test]
    fn wrong_frames_are_refused_with_the_sizes() {
        let cfg = tiny();
        let mut p = Preprocessor::from_config(&cfg).unwrap();
        let mut img = vec![0.0; p.input_len()];
        let e = p.images(&[0u8; 12], &mut img).unwrap_err().to_string();
        let want = format!("{}x{}x3", cfg.input.native_width, cfg.input.native_height);
        assert!(e.contains(&want) && e.contains("[input]"), "{e}");
        let f = frames(&cfg);
        assert!(matches!(
            p.images(&f, &mut img[1..]),
            Err(PreprocessError::Input { .. })
        ));
        assert!(p.projections(&[0.0; 16], &mut [0.0; 16]).is_err());
    }
}
