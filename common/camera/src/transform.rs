//! The projection update that goes with the resize and the crop.
//!
//! Official `ResizeCropFlipImage._img_transform` (`projects_sp/mmdet3d_plugin/datasets/
//! pipelines/augment.py`): a 3x3 image transform `[[s, 0, −left], [0, s, −top], [0, 0, 1]]`
//! (no flip, no rotation at inference), extended to 4x4 and applied on the left of each
//! camera's `lidar2img`; `s` is the one resize factor of `get_augmentation` (0.4), `(left,
//! top)` the crop's corner (0, 8). The products are formed in f64 and stored as f32, as the
//! official `NuScenesSparse4DAdaptor` does (`np.float32(np.stack(lidar2img))`).

use nalgebra::Matrix4;

use aligndrive_config::InputConfig;

/// Why a projection could not be updated.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum TransformError {
    /// Input and output are not both `[cameras, 4, 4]`.
    #[error(
        "projection buffers hold {native} and {network} floats, both must be cameras x 16 = {want}"
    )]
    Buffer {
        /// Floats of the native projections.
        native: usize,
        /// Floats of the output.
        network: usize,
        /// Floats wanted.
        want: usize,
    },
}

/// Native image pixels to network-input pixels: scale, then shift by the crop corner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageTransform {
    /// Resize factor (the same on both axes).
    pub scale: f64,
    /// First column of the crop in the resized image.
    pub crop_left: f64,
    /// First row of the crop in the resized image.
    pub crop_top: f64,
}

impl ImageTransform {
    /// The transform of an `[input]` configuration.
    pub fn from_config(input: &InputConfig) -> Self {
        Self {
            scale: input.scale(),
            crop_left: input.crop_left as f64,
            crop_top: input.crop_top as f64,
        }
    }

    /// The 4x4 matrix applied on the left of a native `lidar2img`.
    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m[(0, 0)] = self.scale;
        m[(1, 1)] = self.scale;
        m[(0, 2)] = -self.crop_left;
        m[(1, 2)] = -self.crop_top;
        m
    }

    /// Writes `matrix() · native[c]` for every camera `c` into `network` (both row-major
    /// `[cameras, 4, 4]`).
    pub fn apply(&self, native: &[f32], network: &mut [f32]) -> Result<(), TransformError> {
        let cameras = native.len() / 16;
        if native.len() != network.len() || !native.len().is_multiple_of(16) || cameras == 0 {
            return Err(TransformError::Buffer {
                native: native.len(),
                network: network.len(),
                want: cameras.max(1) * 16,
            });
        }
        let t = self.matrix();
        for (src, dst) in native.chunks_exact(16).zip(network.chunks_exact_mut(16)) {
            let p = Matrix4::from_row_iterator(src.iter().map(|x| f64::from(*x)));
            let q = t * p;
            for (k, v) in dst.iter_mut().enumerate() {
                *v = q[(k / 4, k % 4)] as f32;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn official_transform_scales_by_0_4_and_shifts_v_by_8() {
        let t = ImageTransform::from_config(&InputConfig::default());
        assert_eq!((t.scale, t.crop_left, t.crop_top), (0.4, 0.0, 8.0));
        // Hand-computed: a native projection P with rows p0..p3 becomes
        // rows 0.4·p0, 0.4·p1 − 8·p2, p2, p3.
        let native: Vec<f32> = (0..32).map(|i| i as f32 * 0.5 - 3.0).collect();
        let mut net = vec![0.0; 32];
        t.apply(&native, &mut net).unwrap();
        for c in 0..2 {
            let p = |r: usize, k: usize| native[c * 16 + r * 4 + k] as f64;
            for k in 0..4 {
                let q = |r: usize| net[c * 16 + r * 4 + k] as f64;
                // f32 storage: within one rounding of the f64 product.
                let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * b.abs().max(1.0);
                assert!(close(q(0), 0.4 * p(0, k)), "{} vs {}", q(0), 0.4 * p(0, k));
                let v = 0.4 * p(1, k) - 8.0 * p(2, k);
                assert!(close(q(1), v), "{} vs {v}", q(1));
                assert_eq!(q(2), p(2, k));
                assert_eq!(q(3), p(3, k));
            }
        }
    }

    #[test]
    fn a_projected_point_moves_like_its_pixel() {
        // u' = 0.4 u − 0, v' = 0.4 v − 8 for the same 3-D point.
        let rig = crate::CameraRig::official(1, 1600, 900).unwrap();
        let native = rig.projections();
        let mut net = vec![0.0; 16];
        ImageTransform::from_config(&InputConfig::default())
            .apply(&native, &mut net)
            .unwrap();
        let uv = |m: &[f32], p: [f32; 3]| {
            let r = |i: usize| {
                m[i * 4] * p[0] + m[i * 4 + 1] * p[1] + m[i * 4 + 2] * p[2] + m[i * 4 + 3]
            };
            (r(0) / r(2), r(1) / r(2))
        };
        let p = [3.0, 20.0, -1.0];
        let (u, v) = uv(&native, p);
        let (u2, v2) = uv(&net, p);
        assert!((u2 - 0.4 * u).abs() < 1e-3 && (v2 - (0.4 * v - 8.0)).abs() < 1e-3);
    }

    #[test]
    fn wrong_buffers_are_refused() {
        let t = ImageTransform::from_config(&InputConfig::default());
        assert!(t.apply(&[0.0; 16], &mut [0.0; 32]).is_err());
        assert!(t.apply(&[0.0; 15], &mut [0.0; 15]).is_err());
        assert!(t.apply(&[], &mut []).is_err());
    }
}
