//! `[input]`: the camera frames the sensor publishes and the preprocessing perception applies
//! to them before the network.
//!
//! The defaults are the official CARLA agent's (`leaderboard/team_code/aligndrive_b2d_agent.py`
//! `AlignDriveAgent.tick` / `get_augmentation` and the test pipeline of
//! `projects_sp/configs/inference/aligndrive_sota.py`): native BGR frames of 1600x900, a JPEG
//! encode/decode round trip at quality 20, Pillow's antialiased bicubic resize to 640x360, the
//! crop `(0, 8, 640, 360)` to the network's 640x352, BGR to RGB and the ImageNet mean/std.
//! The network size itself is `[model] image_width/image_height` (the crop's size).

use serde::Deserialize;

use crate::model::ModelConfig;

/// Largest native camera side the runtime accepts (pixels).
pub const MAX_NATIVE_SIDE: usize = 8192;

/// The native camera frames and the preprocessing to the network input.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct InputConfig {
    /// Width of one native camera frame (pixels; official 1600).
    pub native_width: usize,
    /// Height of one native camera frame (pixels; official 900).
    pub native_height: usize,
    /// Width after the resize (official 640 = 1600 x 0.4).
    pub resize_width: usize,
    /// Height after the resize (official 360 = 900 x 0.4).
    pub resize_height: usize,
    /// First column of the crop in the resized image (official 0); the crop's size is the
    /// network input `[model] image_width x image_height`.
    pub crop_left: usize,
    /// First row of the crop in the resized image (official 8).
    pub crop_top: usize,
    /// Per-channel mean, in RGB order, subtracted after the colour conversion.
    pub mean: [f32; 3],
    /// Per-channel standard deviation, in RGB order (each > 0).
    pub std: [f32; 3],
    /// Convert the camera's BGR to the network's RGB (official `to_rgb=True`).
    pub bgr_to_rgb: bool,
    /// Apply the official agent's JPEG encode/decode round trip before the resize.
    pub jpeg_round_trip: bool,
    /// JPEG quality of the round trip, 1..=100 (official 20).
    pub jpeg_quality: u8,
}

impl Default for InputConfig {
    fn default() -> Self {
        Self {
            native_width: 1600,
            native_height: 900,
            resize_width: 640,
            resize_height: 360,
            crop_left: 0,
            crop_top: 8,
            mean: [123.675, 116.28, 103.53],
            std: [58.395, 57.12, 57.375],
            bgr_to_rgb: true,
            jpeg_round_trip: true,
            jpeg_quality: 20,
        }
    }
}

impl InputConfig {
    /// The resize factor native -> resized (the same on both axes; validated).
    pub fn scale(&self) -> f64 {
        self.resize_width as f64 / self.native_width.max(1) as f64
    }

    /// Bytes of one native BGR camera frame.
    pub fn native_camera_bytes(&self) -> usize {
        self.native_width * self.native_height * 3
    }

    pub(crate) fn validate(&self, model: &ModelConfig, p: &mut Vec<(String, String)>) {
        let mut bad = |k: &str, m: String| p.push((format!("input.{k}"), m));
        for (k, v) in [
            ("native_width", self.native_width),
            ("native_height", self.native_height),
        ] {
            if v == 0 || v > MAX_NATIVE_SIDE {
                bad(k, format!("must lie in 1..={MAX_NATIVE_SIDE}, got {v}"));
            }
        }
        for (k, v, n) in [
            ("resize_width", self.resize_width, self.native_width),
            ("resize_height", self.resize_height, self.native_height),
        ] {
            if v == 0 || v > n {
                bad(
                    k,
                    format!("must lie in 1..={n} (the native size; only downscaling), got {v}"),
                );
            }
        }
        // One scale for both axes: the projection update multiplies u and v by the same factor
        // (official `get_augmentation`: `resize = max(fH / H, fW / W)` for both).
        if self.resize_width * self.native_height != self.resize_height * self.native_width {
            bad(
                "resize_height",
                format!(
                    "must keep the native aspect ratio: {}x{} -> {}x{} scales x by {:.6} and y by {:.6}; \
                     set resize_height = {}",
                    self.native_width,
                    self.native_height,
                    self.resize_width,
                    self.resize_height,
                    self.resize_width as f64 / self.native_width.max(1) as f64,
                    self.resize_height as f64 / self.native_height.max(1) as f64,
                    self.resize_width * self.native_height / self.native_width.max(1)
                ),
            );
        }
        if self.crop_left + model.image_width > self.resize_width {
            bad(
                "crop_left",
                format!(
                    "crop_left {} + model.image_width {} exceeds resize_width {}",
                    self.crop_left, model.image_width, self.resize_width
                ),
            );
        }
        if self.crop_top + model.image_height > self.resize_height {
            bad(
                "crop_top",
                format!(
                    "crop_top {} + model.image_height {} exceeds resize_height {}",
                    self.crop_top, model.image_height, self.resize_height
                ),
            );
        }
        for (i, m) in self.mean.iter().enumerate() {
            if !m.is_finite() {
                bad("mean", format!("entry {i} must be finite, got {m}"));
            }
        }
        for (i, s) in self.std.iter().enumerate() {
            if !(s.is_finite() && *s > 0.0) {
                bad(
                    "std",
                    format!("entry {i} must be finite and positive, got {s}"),
                );
            }
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            bad(
                "jpeg_quality",
                format!(
                    "must lie in 1..=100 (official 20; switch the round trip off with \
                     jpeg_round_trip = false), got {}",
                    self.jpeg_quality
                ),
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::Config;

    fn with(text_from: &str, to: &str) -> String {
        let t = crate::TINY_TOML;
        assert!(t.contains(text_from), "tiny.toml has no `{text_from}`");
        t.replacen(text_from, to, 1)
    }

    #[test]
    fn default_is_the_official_agent() {
        let d = Config::embedded_default();
        let i = &d.input;
        assert_eq!((i.native_width, i.native_height), (1600, 900));
        assert_eq!((i.resize_width, i.resize_height), (640, 360));
        assert_eq!((i.crop_left, i.crop_top), (0, 8));
        assert!(i.jpeg_round_trip && i.jpeg_quality == 20 && i.bgr_to_rgb);
        assert_eq!(i.scale(), 0.4);
        assert_eq!(*i, super::InputConfig::default());
    }

    #[test]
    fn aspect_ratio_change_is_refused_with_the_fix() {
        let text = with("resize_height = 72", "resize_height = 70");
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("input.resize_height"), "{e}");
        assert!(e.contains("set resize_height = 72"), "{e}");
    }

    #[test]
    fn crop_outside_the_resized_image_is_refused() {
        let text = with("crop_top = 8", "crop_top = 9");
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("input.crop_top"), "{e}");
        assert!(e.contains("exceeds resize_height 72"), "{e}");
    }

    #[test]
    fn bad_quality_and_std_are_refused() {
        let text = with("jpeg_quality = 20", "jpeg_quality = 0");
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("input.jpeg_quality"), "{e}");
        let text = with(
            "std = [58.395, 57.12, 57.375]",
            "std = [58.395, 0.0, 57.375]",
        );
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("input.std") && e.contains("entry 1"), "{e}");
    }

    #[test]
    fn upscaling_is_refused() {
        let text = with("resize_width = 64", "resize_width = 400");
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("input.resize_width"), "{e}");
    }
}
