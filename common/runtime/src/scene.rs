//! Frame sources: the embedded synthetic scene and the replay of a recorded sequence.
//!
//! Both write straight into the loaned frame sample (the tensors of
//! [`aligndrive_contracts::TensorLayout::frame`]).

use std::io::{Read, Write};
use std::path::Path;

use aligndrive_config::Config;
use aligndrive_contracts::messages::VehicleState;
use aligndrive_contracts::{LayoutError, TensorLayout};

/// Camera yaw offsets (deg) and horizontal fields of view (deg) in the order FRONT,
/// FRONT_LEFT, FRONT_RIGHT, BACK, BACK_LEFT, BACK_RIGHT (lidar frame: x right, y forward, z up;
/// positive yaw turns left). The same rig as the reference's `inputs.py`.
const CAMERA_YAW_DEG: [f32; 6] = [0.0, 55.0, -55.0, 180.0, 110.0, -110.0];
const CAMERA_FOV_DEG: [f32; 6] = [70.0, 70.0, 70.0, 110.0, 70.0, 70.0];
/// Height of the lidar origin above the ground (m; Bench2Drive).
const LIDAR_HEIGHT: f32 = 1.84;
/// Camera height above the ground (m) and distance out from the roof centre (m).
const CAMERA_HEIGHT: f32 = 1.6;
const CAMERA_OUT: f32 = 0.5;
/// RGB normalisation (HiP-AD preprocessing).
const MEAN: [f32; 3] = [123.675, 116.28, 103.53];
const STD: [f32; 3] = [58.395, 57.12, 57.375];

/// Why a frame source failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SceneError {
    /// The layout could not be built.
    #[error(transparent)]
    Layout(#[from] LayoutError),
    /// The replay file could not be read or written.
    #[error("replay file {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The replay file is not a recording of this configuration.
    #[error("replay file {path}: {detail}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong.
        detail: String,
    },
}

/// The camera rig: one 4×4 lidar-to-image projection `K·[R|t]` per camera (row-major), in
/// pixels of the network input (OpenCV camera axes: x right, y down, z forward).
pub fn camera_rig(cfg: &Config) -> Vec<[f32; 16]> {
    let (w, h) = (cfg.model.image_width as f32, cfg.model.image_height as f32);
    let (cx, cy) = (0.5 * w, 0.5 * h);
    (0..cfg.model.cameras)
        .map(|c| {
            let yaw = CAMERA_YAW_DEG[c % 6].to_radians();
            let f = 0.5 * w / (0.5 * CAMERA_FOV_DEG[c % 6].to_radians()).tan();
            let (s, co) = yaw.sin_cos();
            // Rows of R: the camera's right, down and forward axes in the lidar frame.
            let r = [[co, s, 0.0], [0.0, 0.0, -1.0], [-s, co, 0.0]];
            let centre = [
                -s * CAMERA_OUT,
                co * CAMERA_OUT,
                CAMERA_HEIGHT - LIDAR_HEIGHT,
            ];
            let t: [f32; 3] =
                std::array::from_fn(|i| -(0..3).map(|j| r[i][j] * centre[j]).sum::<f32>());
            let k = [[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]];
            let mut p = [0.0f32; 16];
            for i in 0..3 {
                for j in 0..3 {
                    p[i * 4 + j] = (0..3).map(|m| k[i][m] * r[m][j]).sum();
                }
                p[i * 4 + 3] = (0..3).map(|m| k[i][m] * t[m]).sum();
            }
            p[15] = 1.0;
            p
        })
        .collect()
}

/// `lidar2global` (row-major 4×4) of the ego pose: the lidar's y axis is the vehicle's heading
/// (`yaw`, 0 = world +x), its x axis points right, its origin [`LIDAR_HEIGHT`] above the road.
pub fn lidar2global(ego: &VehicleState) -> [f32; 16] {
    let th = ego.yaw - std::f32::consts::FRAC_PI_2;
    let (s, c) = th.sin_cos();
    [
        c,
        -s,
        0.0,
        ego.x, //
        s,
        c,
        0.0,
        ego.y, //
        0.0,
        0.0,
        1.0,
        LIDAR_HEIGHT, //
        0.0,
        0.0,
        0.0,
        1.0,
    ]
}

/// The embedded synthetic scene: a straight road along world +x with lane markings, a
/// horizon and seeded texture, seen by every camera of the rig; the target point lies
/// ahead on the road.
#[derive(Debug, Clone)]
pub struct SyntheticScene {
    layout: TensorLayout,
    rig: Vec<[f32; 16]>,
    cameras: usize,
    width: usize,
    height: usize,
    seed: u64,
    command: u32,
    target_distance: f32,
}

impl SyntheticScene {
    /// A scene for the configuration.
    pub fn new(cfg: &Config) -> Result<Self, SceneError> {
        Ok(Self {
            layout: TensorLayout::frame(cfg)?,
            rig: camera_rig(cfg),
            cameras: cfg.model.cameras,
            width: cfg.model.image_width,
            height: cfg.model.image_height,
            seed: cfg.runtime.sensor.seed,
            command: cfg.runtime.sensor.command,
            target_distance: cfg.runtime.sensor.target_distance,
        })
    }

    /// Writes frame `frame_id` seen from `ego` into `out` (a frame payload).
    pub fn render(
        &self,
        frame_id: u64,
        ego: &VehicleState,
        out: &mut [f32],
    ) -> Result<(), SceneError> {
        let [images, projection, l2g, status, command, target] = self.layout.split_mut::<6>(out)?;
        let (w, h) = (self.width, self.height);
        let plane = w * h;
        let shift = (ego.odometer as f32 * 8.0) as usize; // markings flow with distance
        for c in 0..self.cameras {
            let cam = &mut images[c * 3 * plane..(c + 1) * 3 * plane];
            let facing_road = c == 0 || c == 3;
            for yy in 0..h {
                let ground = yy > h / 2;
                for xx in 0..w {
                    let noise = hash(
                        self.seed
                            ^ (c as u64) << 40
                            ^ (yy * w + xx) as u64
                            ^ frame_id.rotate_left(17),
                    );
                    let n = (noise & 0xff) as f32 / 255.0 * 12.0;
                    let rgb = if !ground {
                        [135.0, 170.0, 215.0] // sky
                    } else {
                        let dx = xx as f32 - w as f32 * 0.5;
                        let depth = (yy - h / 2) as f32 / (h / 2) as f32;
                        let lane = (dx / (depth * w as f32 * 0.5 + 1.0)).abs();
                        let stripe = ((yy + shift) / 4).is_multiple_of(2);
                        if facing_road && (lane - 0.5).abs() < 0.03 && stripe {
                            [230.0, 230.0, 230.0]
                        } else if facing_road && lane < 0.9 {
                            [90.0, 90.0, 95.0]
                        } else {
                            [70.0, 120.0, 60.0]
                        }
                    };
                    for ch in 0..3 {
                        cam[ch * plane + yy * w + xx] = (rgb[ch] + n - MEAN[ch]) / STD[ch];
                    }
                }
            }
        }
        for (c, p) in self.rig.iter().enumerate() {
            projection[c * 16..(c + 1) * 16].copy_from_slice(p);
        }
        l2g.copy_from_slice(&lidar2global(ego));
        status.copy_from_slice(&[
            ego.x,
            ego.y,
            ego.yaw,
            ego.speed,
            ego.accel,
            ego.steer_angle,
            ego.yaw_rate,
            0.0,
        ]);
        command.fill(0.0);
        command[self.command as usize % 6] = 1.0;
        // Target on the road centre line (world y = 0) ahead, in the ego (lidar) frame.
        let (tx, ty) = (ego.x + self.target_distance - ego.x, -ego.y);
        let (s, co) = ego.yaw.sin_cos();
        target[0] = tx * s - ty * co; // right component
        target[1] = tx * co + ty * s; // forward component
        Ok(())
    }
}

fn hash(mut x: u64) -> u64 {
    x ^= x >> 33;
    x = x.wrapping_mul(0xff51_afd7_ed55_8ccd);
    x ^= x >> 33;
    x = x.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
    x ^ (x >> 33)
}

const MAGIC: &[u8; 8] = b"ADREPLAY";

/// A recorded sequence: a header (magic, layout id, floats per frame, frame count) followed
/// by the raw little-endian frame payloads.
#[derive(Debug)]
pub struct Replay {
    floats: usize,
    frames: Vec<f32>,
    count: usize,
}

impl Replay {
    /// Loads a recording made with this configuration's frame layout.
    pub fn open(path: &Path, cfg: &Config) -> Result<Self, SceneError> {
        let p = path.display().to_string();
        let io = |source| SceneError::Io {
            path: p.clone(),
            source,
        };
        let layout = TensorLayout::frame(cfg)?;
        let mut f = std::fs::File::open(path).map_err(io)?;
        let mut head = [0u8; 32];
        f.read_exact(&mut head).map_err(io)?;
        let word = |i: usize| u64::from_le_bytes(head[i..i + 8].try_into().unwrap_or([0; 8]));
        if &head[..8] != MAGIC || word(8) != layout.id() || word(16) as usize != layout.len() {
            return Err(SceneError::Format {
                path: p,
                detail: "not a recording of this configuration's frame layout".into(),
            });
        }
        let count = word(24) as usize;
        let mut bytes = Vec::new();
        f.read_to_end(&mut bytes).map_err(io)?;
        if bytes.len() != count * layout.len() * 4 {
            return Err(SceneError::Format {
                path: p,
                detail: format!("truncated: {} bytes for {count} frames", bytes.len()),
            });
        }
        let frames = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        Ok(Self {
            floats: layout.len(),
            frames,
            count,
        })
    }

    /// Frames in the recording.
    pub fn len(&self) -> usize {
        self.count
    }

    /// True when the recording is empty.
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Copies frame `i` (modulo the length) into `out`.
    pub fn frame_into(&self, i: usize, out: &mut [f32]) {
        if self.count == 0 {
            return;
        }
        let k = i % self.count;
        out.copy_from_slice(&self.frames[k * self.floats..(k + 1) * self.floats]);
    }

    /// Writes a recording of `frames` (each one frame payload).
    pub fn write(path: &Path, cfg: &Config, frames: &[Vec<f32>]) -> Result<(), SceneError> {
        let p = path.display().to_string();
        let layout = TensorLayout::frame(cfg)?;
        let mut f = std::fs::File::create(path).map_err(|source| SceneError::Io {
            path: p.clone(),
            source,
        })?;
        let mut buf = Vec::with_capacity(32 + frames.len() * layout.len() * 4);
        buf.extend_from_slice(MAGIC);
        buf.extend_from_slice(&layout.id().to_le_bytes());
        buf.extend_from_slice(&(layout.len() as u64).to_le_bytes());
        buf.extend_from_slice(&(frames.len() as u64).to_le_bytes());
        for fr in frames {
            for x in fr {
                buf.extend_from_slice(&x.to_le_bytes());
            }
        }
        f.write_all(&buf)
            .map_err(|source| SceneError::Io { path: p, source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Config {
        Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap()
    }

    #[test]
    fn synthetic_frame_is_finite_and_projects_the_road_ahead() {
        let cfg = tiny();
        let s = SyntheticScene::new(&cfg).unwrap();
        let l = TensorLayout::frame(&cfg).unwrap();
        let mut out = vec![f32::NAN; l.len()];
        s.render(3, &VehicleState::default(), &mut out).unwrap();
        assert!(out.iter().all(|x| x.is_finite()));
        let tp = l.tensor(&out, "target_point").unwrap();
        assert!(tp[0].abs() < 1e-4 && (tp[1] - 20.0).abs() < 1e-4);
        // A point 10 m ahead projects into the front camera's image centre column.
        let p = &camera_rig(&cfg)[0];
        let pt = [0.0, 10.0, 0.0, 1.0];
        let uvw: Vec<f32> = (0..3)
            .map(|i| (0..4).map(|j| p[i * 4 + j] * pt[j]).sum())
            .collect();
        let u = uvw[0] / uvw[2];
        assert!((u - cfg.model.image_width as f32 / 2.0).abs() < 1e-3 && uvw[2] > 0.0);
    }

    #[test]
    fn replay_round_trips() {
        let cfg = tiny();
        let l = TensorLayout::frame(&cfg).unwrap();
        let frames: Vec<Vec<f32>> = (0..3).map(|k| vec![k as f32; l.len()]).collect();
        let path =
            std::env::temp_dir().join(format!("aligndrive-replay-{}.bin", std::process::id()));
        Replay::write(&path, &cfg, &frames).unwrap();
        let r = Replay::open(&path, &cfg).unwrap();
        let mut out = vec![0.0; l.len()];
        r.frame_into(4, &mut out);
        assert_eq!((r.len(), out[0]), (3, 1.0));
        let _ = std::fs::remove_file(path);
    }
}
