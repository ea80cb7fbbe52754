//! Frame sources: the embedded synthetic scene and the replay of a recorded sequence.
//!
//! Both write straight into the loaned frame sample (the tensors of
//! [`aligndrive_contracts::TensorLayout::frame`]): native `u8` BGR camera frames of the
//! `[input]` size, as CARLA delivers them, and the projections of the official rig
//! ([`aligndrive_camera::CameraRig`]). Perception preprocesses them itself.

use std::io::{Read, Write};
use std::path::Path;

use aligndrive_camera::{CameraRig, RigError};
use aligndrive_config::Config;
use aligndrive_contracts::layout::frame;
use aligndrive_contracts::messages::VehicleState;
use aligndrive_contracts::{LayoutError, TensorLayout};
use aligndrive_model::selection::geometry::EgoFrame;

use crate::traffic_light::TrafficLights;

/// Height of the lidar origin above the ground (m; the official `LIDAR_TOP` mount).
const LIDAR_HEIGHT: f32 = 1.84;

/// Why a frame source failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SceneError {
    /// The layout could not be built.
    #[error(transparent)]
    Layout(#[from] LayoutError),
    /// The camera rig could not be built.
    #[error(transparent)]
    Rig(#[from] RigError),
    /// The replay file could not be read or written.
    #[error("replay file {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The route's navigation could not be computed (non-finite pose, bad route).
    #[error("navigation: {0}")]
    Navigation(#[from] aligndrive_model::control::navigation::NavigationError),
    /// The replay file is not a recording of this configuration.
    #[error("replay file {path}: {detail}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong.
        detail: String,
    },
}

/// `lidar2global` (row-major 4×4) of the ego pose: the lidar's y axis is the vehicle's heading
/// (`yaw`, 0 = world +x), its x axis points right, its origin [`LIDAR_HEIGHT`] above the road.
pub fn lidar2global(ego: &VehicleState) -> [f32; 16] {
    let (c, s) = EgoFrame::at(ego.x, ego.y, ego.yaw).cos_sin();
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

/// Length of the synthetic route (m) and the spacing of its nodes.
const ROUTE_LENGTH_M: f64 = 5000.0;
const ROUTE_SPACING_M: f64 = 2.0;

/// The embedded synthetic scene: a straight road along world +x with lane markings, a
/// horizon and seeded texture, seen by every camera of the rig at the native frame size
/// (BGR bytes), and a route along the road centre line whose near and far target points and
/// command come from the official agent's route planners (`aligndrive_model::control::
/// navigation::Navigator`: the two planners, `force_two_tp`, `extend_cmd`, `refine_cmd`), and
/// traffic lights beside the road on a cycle in sim time ([`TrafficLights`]), drawn into the
/// images and reported as ground truth (`scene.light`).
#[derive(Debug)]
pub struct SyntheticScene {
    layout: TensorLayout,
    /// The rig's native projections `[cameras, 4, 4]`.
    projections: Vec<f32>,
    width: usize,
    height: usize,
    seed: u64,
    navigator: aligndrive_model::control::navigation::Navigator,
    lights: TrafficLights,
}

/// The route of the synthetic scene: nodes every 2 m on the road centre line (world y = 0),
/// each with the CARLA RoadOption of `[runtime.sensor] command` (official command + 1).
fn route(command: u32) -> Vec<aligndrive_model::control::navigation::RouteNode> {
    let n = (ROUTE_LENGTH_M / ROUTE_SPACING_M) as usize;
    (1..=n)
        .map(|i| aligndrive_model::control::navigation::RouteNode {
            // The planner frame of our world: (x, −y) (see `SyntheticScene::render`).
            position: [i as f64 * ROUTE_SPACING_M, 0.0],
            road_option: command as i32 + 1,
        })
        .collect()
}

impl SyntheticScene {
    /// A scene for the configuration.
    pub fn new(cfg: &Config) -> Result<Self, SceneError> {
        Ok(Self {
            layout: TensorLayout::frame(cfg)?,
            projections: CameraRig::from_config(cfg)?.projections(),
            width: cfg.input.native_width,
            height: cfg.input.native_height,
            seed: cfg.runtime.sensor.seed,
            navigator: aligndrive_model::control::navigation::Navigator::new(
                &route(cfg.runtime.sensor.command),
                &cfg.control,
            )?,
            lights: TrafficLights::new(
                &cfg.runtime.sensor.lights,
                cfg.runtime.frame_hz,
                ROUTE_LENGTH_M as f32,
            ),
        })
    }

    /// The scene's traffic lights.
    pub fn lights(&self) -> &TrafficLights {
        &self.lights
    }

    /// Writes frame `frame_id` seen from `ego` into `out` (a frame payload) and advances the
    /// route planners (once per frame, as the official agent's `tick`).
    pub fn render(
        &mut self,
        frame_id: u64,
        ego: &VehicleState,
        out: &mut [f32],
    ) -> Result<(), SceneError> {
        let [
            images,
            projection,
            l2g,
            status,
            command,
            tp_near,
            tp_far,
            light,
        ] = self.layout.split_mut::<8>(out)?;
        let images = self.layout.get(frame::IMAGES)?.bytes_mut(images)?;
        let (w, h) = (self.width, self.height);
        // Lane markings flow with distance, 4 rows per metre of a 900-row frame.
        let shift = (ego.odometer as f32 * 8.0 * h as f32 / 900.0) as usize;
        let stripe_rows = (4 * h / 900).max(1);
        for (c, cam) in images.chunks_exact_mut(w * h * 3).enumerate() {
            let facing_road = c == 0 || c == 3; // FRONT and BACK
            for (yy, row) in cam.chunks_exact_mut(w * 3).enumerate() {
                let ground = yy > h / 2;
                let depth = yy.saturating_sub(h / 2) as f32 / (h / 2).max(1) as f32;
                let stripe = ((yy + shift) / stripe_rows).is_multiple_of(2);
                let line_seed = self.seed ^ (c as u64) << 40 ^ frame_id.rotate_left(17);
                for (xx, px) in row.chunks_exact_mut(3).enumerate() {
                    let noise = hash(line_seed ^ (yy * w + xx) as u64);
                    let n = (noise & 0xff) as f32 / 255.0 * 12.0;
                    // BGR, as the camera delivers it.
                    let bgr = if !ground {
                        [215.0, 170.0, 135.0] // sky
                    } else {
                        let dx = xx as f32 - w as f32 * 0.5;
                        let lane = (dx / (depth * w as f32 * 0.5 + 1.0)).abs();
                        if facing_road && (lane - 0.5).abs() < 0.03 && stripe {
                            [230.0, 230.0, 230.0]
                        } else if facing_road && lane < 0.9 {
                            [95.0, 90.0, 90.0]
                        } else {
                            [60.0, 120.0, 70.0]
                        }
                    };
                    for (o, v) in px.iter_mut().zip(bgr) {
                        *o = (v + n).min(255.0) as u8;
                    }
                }
            }
        }
        self.lights
            .render(frame_id, ego, &self.projections, images, w, h);
        light.copy_from_slice(&self.lights.truth(frame_id, ego).to_tensor());
        projection.copy_from_slice(&self.projections);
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
        // Our world (x along the road, yaw counter-clockwise from +x) in the official planner
        // frame: position (x, −y), compass π/2 − yaw, so that the official ego-frame rule
        // `R(compass)·(dx, −dy)` gives lidar axes (x right, y forward).
        let nav = self.navigator.step(
            [f64::from(ego.x), -f64::from(ego.y)],
            std::f64::consts::FRAC_PI_2 - f64::from(ego.yaw),
        )?;
        command[0] = f32::from(nav.command);
        tp_near.copy_from_slice(&[nav.tp_near[0] as f32, nav.tp_near[1] as f32]);
        tp_far.copy_from_slice(&[nav.tp_far[0] as f32, nav.tp_far[1] as f32]);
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
    fn synthetic_frame_is_native_bgr_and_projects_the_road_ahead() {
        let cfg = tiny();
        let mut s = SyntheticScene::new(&cfg).unwrap();
        let l = TensorLayout::frame(&cfg).unwrap();
        let mut out = vec![f32::NAN; l.len()];
        s.render(3, &VehicleState::default(), &mut out).unwrap();
        for spec in l.specs().iter().skip(1) {
            assert!(
                l.tensor(&out, spec.name)
                    .unwrap()
                    .iter()
                    .all(|x| x.is_finite())
            );
        }
        // The route runs straight ahead: both target points on the centre line, in front, the
        // far one beyond the near one; the command is the configured one.
        let near = l.tensor(&out, frame::NAV_TP_NEAR).unwrap();
        let far = l.tensor(&out, frame::NAV_TP_FAR).unwrap();
        assert!(near[0].abs() < 1e-4 && near[1] > 0.0, "{near:?}");
        assert!(far[0].abs() < 1e-4 && far[1] > near[1], "{near:?} {far:?}");
        let cmd = l.tensor(&out, frame::NAV_COMMAND).unwrap();
        assert_eq!(cmd[0], cfg.runtime.sensor.command as f32);
        // The first light stands 40 m down the road, green at the start.
        assert_eq!(l.tensor(&out, frame::SCENE_LIGHT).unwrap(), &[3.0, 40.0]);
        // Native frames: sky at the top (BGR: blue brightest), road lower in the front camera.
        let img = l.tensor_u8(&out, frame::IMAGES).unwrap();
        let (w, h) = (cfg.input.native_width, cfg.input.native_height);
        assert_eq!(img.len(), cfg.model.cameras * h * w * 3);
        let px = |c: usize, x: usize, y: usize| &img[((c * h + y) * w + x) * 3..][..3];
        let sky = px(0, w / 2, 2);
        assert!(sky[0] > sky[2] && sky[0] >= 215, "{sky:?}");
        let road = px(0, w / 2, h - 2);
        assert!(road[0] < 120 && road[2] < 120, "{road:?}");
        // A point 10 m ahead projects into the front camera's native centre column.
        let p = l.tensor(&out, frame::PROJECTION).unwrap();
        let pt = [0.0, 10.0, 0.0, 1.0];
        let uvw: Vec<f32> = (0..3)
            .map(|i| (0..4).map(|j| p[i * 4 + j] * pt[j]).sum())
            .collect();
        let u = uvw[0] / uvw[2];
        assert!((u - w as f32 / 2.0).abs() < 1e-3 && uvw[2] > 0.0);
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
