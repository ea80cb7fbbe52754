//! Traffic lights of the synthetic scene: where they stand, their colour in sim time, how they
//! appear in the camera images and the ground truth the frame carries.
//!
//! The official AlignDrive has no measured light input: its agent
//! (`leaderboard/team_code/aligndrive_b2d_agent.py`, `run_step`) reads `traffic_light_state`
//! from the model's output, and the longitudinal head finds it among the *perceived* agents
//! (`drive_path_predictor.py`, `find_traffic_lights`: the nearest detection of a light class
//! ahead). So the scene shows the lights to the cameras, and the state it knows is ground truth
//! for the record (`scene.light`), never a model input. docs/runtime.md, "Traffic lights".
//!
//! Lights stand beside the road (world `y = -`[`SIDE_OFFSET_M`], right of a vehicle heading
//! +x) at route distances `first_m + k · spacing_m`; all share one cycle green → yellow → red
//! that starts at `offset_s` of sim time, the frame's `frame_id / frame_hz` (the official
//! agent's `timestamp = step / frame_rate`), so a run's lights do not depend on how fast the
//! pipeline runs.

use aligndrive_config::runtime::TrafficLightConfig;
use aligndrive_contracts::messages::VehicleState;
use aligndrive_model::selection::geometry::EgoFrame;
use nalgebra::Point2;

/// Lateral offset of the lights from the road's centre line (m, to the right).
pub const SIDE_OFFSET_M: f32 = 4.5;
/// Height of the light head's centre above the road (m).
pub const HEAD_HEIGHT_M: f32 = 5.0;
/// Width and height of the light head (m).
pub const HEAD_SIZE_M: [f32; 2] = [0.5, 1.5];
/// Width of the pole (m).
const POLE_WIDTH_M: f32 = 0.15;
/// Lights farther than this from the ego are neither drawn nor reported (m).
pub const RANGE_M: f32 = 100.0;
/// Nearest camera depth at which a light is drawn (m).
const MIN_DEPTH_M: f32 = 1.0;
/// Height of the lidar origin above the road (m; the official `LIDAR_TOP` mount).
const LIDAR_HEIGHT_M: f32 = 1.84;

/// The colour of a light, coded as the longitudinal head's `light_state` (the official
/// `traffic_light_0/1/2` classes give 1/2/3; the agent reads 1 and 2 as red and yellow, 3 as
/// green).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum LightState {
    /// No light in range.
    None = 0,
    /// Red (`traffic_light_0`).
    Red = 1,
    /// Yellow (`traffic_light_1`).
    Yellow = 2,
    /// Green (`traffic_light_2`).
    Green = 3,
}

impl LightState {
    /// The state of a code 0..=3 (`None` for anything else).
    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(Self::None),
            1 => Some(Self::Red),
            2 => Some(Self::Yellow),
            3 => Some(Self::Green),
            _ => None,
        }
    }

    /// A short name.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Red => "red",
            Self::Yellow => "yellow",
            Self::Green => "green",
        }
    }

    /// The lit lamp's BGR colour and its row in the head (0 top).
    fn lamp(self) -> Option<([u8; 3], usize)> {
        match self {
            Self::None => None,
            Self::Red => Some(([20, 20, 250], 0)),
            Self::Yellow => Some(([20, 200, 250], 1)),
            Self::Green => Some(([60, 230, 40], 2)),
        }
    }
}

/// The nearest light ahead of the ego: what `scene.light` carries.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LightTruth {
    /// Its colour ([`LightState::None`] when no light is ahead within [`RANGE_M`]).
    pub state: LightState,
    /// Its distance ahead along the road (m; 0 when none).
    pub distance_m: f32,
}

impl LightTruth {
    /// The `scene.light` tensor `[state, distance_m]`.
    pub fn to_tensor(self) -> [f32; 2] {
        [f32::from(self.state as u8), self.distance_m]
    }
}

/// The scene's traffic lights.
#[derive(Debug, Clone)]
pub struct TrafficLights {
    cfg: TrafficLightConfig,
    frame_hz: f32,
    route_length_m: f32,
}

impl TrafficLights {
    /// Lights on a route of `route_length_m` along world +x, for frames at `frame_hz`.
    pub fn new(cfg: &TrafficLightConfig, frame_hz: f32, route_length_m: f32) -> Self {
        Self {
            cfg: cfg.clone(),
            frame_hz,
            route_length_m,
        }
    }

    /// Sim time of frame `frame_id` (s).
    pub fn sim_time_s(&self, frame_id: u64) -> f64 {
        frame_id as f64 / f64::from(self.frame_hz)
    }

    /// The colour every light shows at sim time `t_s`.
    pub fn state_at(&self, t_s: f64) -> LightState {
        let c = &self.cfg;
        let (g, y, r) = (
            f64::from(c.green_s),
            f64::from(c.yellow_s),
            f64::from(c.red_s),
        );
        let cycle = g + y + r;
        if !c.enabled || cycle.is_nan() || cycle <= 0.0 {
            return LightState::None;
        }
        let phase = (t_s - f64::from(c.offset_s)).rem_euclid(cycle);
        if phase < g {
            LightState::Green
        } else if phase < g + y {
            LightState::Yellow
        } else {
            LightState::Red
        }
    }

    /// World x of the lights within [`RANGE_M`] of world x `x` (at most a few).
    fn near(&self, x: f32) -> impl Iterator<Item = f32> + '_ {
        let c = &self.cfg;
        let (lo, hi) = (x - RANGE_M, x + RANGE_M);
        let first = ((lo - c.first_m) / c.spacing_m).ceil().max(0.0) as u64;
        let enabled = c.enabled && c.spacing_m > 0.0;
        (first..)
            .map(move |k| c.first_m + k as f32 * c.spacing_m)
            .take_while(move |&lx| enabled && lx <= hi && lx <= self.route_length_m)
    }

    /// The nearest light ahead of `ego` (its lidar y > 0) within [`RANGE_M`] at frame
    /// `frame_id`.
    pub fn truth(&self, frame_id: u64, ego: &VehicleState) -> LightTruth {
        let ahead = self
            .near(ego.x)
            .map(|lx| to_lidar(ego, lx, -SIDE_OFFSET_M))
            .filter(|p| p[1] > 0.0 && p[0].hypot(p[1]) <= RANGE_M)
            .map(|p| p[1])
            .fold(None, |best: Option<f32>, d| {
                Some(best.map_or(d, |b| b.min(d)))
            });
        match ahead {
            Some(d) => LightTruth {
                state: self.state_at(self.sim_time_s(frame_id)),
                distance_m: d,
            },
            None => LightTruth {
                state: LightState::None,
                distance_m: 0.0,
            },
        }
    }

    /// Draws every light within range into the native BGR `images` `[cameras, h, w, 3]`
    /// through the rig's `projections` `[cameras, 4, 4]` (lidar to native pixels): the pole,
    /// the dark head facing the road and the lit lamp of the frame's state.
    pub fn render(
        &self,
        frame_id: u64,
        ego: &VehicleState,
        projections: &[f32],
        images: &mut [u8],
        w: usize,
        h: usize,
    ) {
        let state = self.state_at(self.sim_time_s(frame_id));
        let [hw, hh] = HEAD_SIZE_M;
        let zc = HEAD_HEIGHT_M - LIDAR_HEIGHT_M;
        for lx in self.near(ego.x) {
            let p = to_lidar(ego, lx, -SIDE_OFFSET_M);
            // The head faces the ego (its face spans the lidar x axis): lidar point at a
            // lateral offset `dx` from the pole and a height `z` above the lidar.
            let at = |dx: f32, z: f32| [p[0] + dx, p[1], z];
            for (cam, img) in images.chunks_exact_mut(w * h * 3).enumerate() {
                let Some(m) = projections.get(cam * 16..cam * 16 + 16) else {
                    break;
                };
                let mut canvas = Canvas { img, w, h };
                // Pole: from the ground to the head's bottom.
                let pole = project_rect(
                    m,
                    at(-POLE_WIDTH_M / 2.0, -LIDAR_HEIGHT_M),
                    at(POLE_WIDTH_M / 2.0, zc - hh / 2.0),
                );
                if let Some(r) = pole {
                    canvas.fill(r, [70, 70, 70]);
                }
                let Some(head) =
                    project_rect(m, at(-hw / 2.0, zc - hh / 2.0), at(hw / 2.0, zc + hh / 2.0))
                else {
                    continue;
                };
                canvas.fill(head, [25, 25, 25]);
                // Three lamps, top to bottom: red, yellow, green; only the lit one glows.
                for row in 0..3 {
                    let top = zc + hh / 2.0 - hh * (row as f32 + 0.15) / 3.0;
                    let bottom = top - hh * 0.7 / 3.0;
                    let lamp = project_rect(m, at(-hw * 0.35, bottom), at(hw * 0.35, top));
                    let colour = match state.lamp() {
                        Some((c, lit)) if lit == row => c,
                        _ => [45, 45, 45],
                    };
                    if let Some(r) = lamp {
                        canvas.fill(r, colour);
                    }
                }
            }
        }
    }
}

/// A world point `(x, y)` in the ego's lidar frame (x right, y forward).
fn to_lidar(ego: &VehicleState, x: f32, y: f32) -> [f32; 2] {
    let p = EgoFrame::at(ego.x, ego.y, ego.yaw).to_ego(Point2::new(x, y));
    [p.x, p.y]
}

/// Pixel bounds `[u0, v0, u1, v1]` of the box spanned by two lidar points, or `None` when a
/// corner is closer than [`MIN_DEPTH_M`] to the camera.
fn project_rect(m: &[f32], a: [f32; 3], b: [f32; 3]) -> Option<[f32; 4]> {
    let mut r = [
        f32::INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NEG_INFINITY,
    ];
    for (x, z) in [(a[0], a[2]), (b[0], a[2]), (a[0], b[2]), (b[0], b[2])] {
        let q = [x, a[1], z, 1.0];
        let row = |i: usize| (0..4).map(|j| m[i * 4 + j] * q[j]).sum::<f32>();
        let depth = row(2);
        if depth.is_nan() || depth <= MIN_DEPTH_M {
            return None;
        }
        let (u, v) = (row(0) / depth, row(1) / depth);
        r = [r[0].min(u), r[1].min(v), r[2].max(u), r[3].max(v)];
    }
    Some(r)
}

/// One camera's BGR image.
struct Canvas<'a> {
    img: &'a mut [u8],
    w: usize,
    h: usize,
}

impl Canvas<'_> {
    /// Fills the pixels whose centres lie in `[u0, v0, u1, v1]` (at least one pixel when the
    /// box is inside the image), clipped to the image.
    fn fill(&mut self, r: [f32; 4], bgr: [u8; 3]) {
        let clip = |v: f32, n: usize| v.clamp(0.0, n as f32) as usize;
        let (u0, u1) = (
            clip(r[0].floor(), self.w),
            clip(r[2].ceil().max(r[0].floor() + 1.0), self.w),
        );
        let (v0, v1) = (
            clip(r[1].floor(), self.h),
            clip(r[3].ceil().max(r[1].floor() + 1.0), self.h),
        );
        for y in v0..v1 {
            for px in self.img[(y * self.w + u0) * 3..(y * self.w + u1) * 3].chunks_exact_mut(3) {
                px.copy_from_slice(&bgr);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lights() -> TrafficLights {
        TrafficLights::new(&TrafficLightConfig::default(), 10.0, 5000.0)
    }

    #[test]
    fn the_cycle_runs_green_yellow_red_in_sim_time() {
        let l = lights(); // 8 s green, 2 s yellow, 8 s red
        assert_eq!(l.state_at(0.0), LightState::Green);
        assert_eq!(l.state_at(7.99), LightState::Green);
        assert_eq!(l.state_at(8.5), LightState::Yellow);
        assert_eq!(l.state_at(10.0), LightState::Red);
        assert_eq!(l.state_at(17.9), LightState::Red);
        assert_eq!(l.state_at(18.0), LightState::Green);
        assert_eq!(l.state_at(-1.0), LightState::Red);
        // Frame 100 at 10 Hz is 10 s.
        assert_eq!(l.state_at(l.sim_time_s(100)), LightState::Red);
        // Green from -10 s, yellow from -2 s, red from 0.
        let mut off = TrafficLightConfig {
            offset_s: -10.0,
            ..Default::default()
        };
        let l = TrafficLights::new(&off, 10.0, 5000.0);
        assert_eq!(l.state_at(0.0), LightState::Red);
        off.enabled = false;
        let l = TrafficLights::new(&off, 10.0, 5000.0);
        assert_eq!(l.state_at(0.0), LightState::None);
        assert_eq!(l.truth(0, &VehicleState::default()).state, LightState::None);
    }

    #[test]
    fn the_truth_is_the_nearest_light_ahead() {
        let l = lights(); // lights at x = 40, 160, 280, ...
        let at = |x: f32| VehicleState {
            x,
            ..VehicleState::default()
        };
        let t = l.truth(0, &at(0.0));
        assert_eq!((t.state, t.distance_m), (LightState::Green, 40.0));
        // Just past the first light the next one is 119 m ahead: out of range.
        let t = l.truth(100, &at(41.0));
        assert_eq!((t.state, t.distance_m), (LightState::None, 0.0));
        // At 10 s (frame 100 at 10 Hz) it shows red, 90 m ahead.
        let t = l.truth(100, &at(70.0));
        assert_eq!((t.state, t.distance_m), (LightState::Red, 90.0));
        // Facing backwards (yaw π): the light behind is ahead now.
        let back = VehicleState {
            x: 100.0,
            yaw: std::f32::consts::PI,
            ..VehicleState::default()
        };
        let t = l.truth(0, &back);
        assert!((t.distance_m - 60.0).abs() < 1e-3, "{t:?}");
        assert_eq!(t.to_tensor(), [3.0, t.distance_m]);
    }

    #[test]
    fn a_light_ahead_is_drawn_where_the_front_camera_sees_it() {
        // A pinhole looking forward along lidar y: u = 100 + 100·x/y, v = 50 − 100·z/y.
        let m: [f32; 16] = [
            100.0, 100.0, 0.0, 0.0, //
            0.0, 50.0, -100.0, 0.0, //
            0.0, 1.0, 0.0, 0.0, //
            0.0, 0.0, 0.0, 1.0,
        ];
        let (w, h) = (200usize, 100usize);
        let mut img = vec![128u8; w * h * 3];
        let l = lights();
        let ego = VehicleState {
            x: 20.0,
            ..VehicleState::default()
        }; // the light is 20 m ahead, 4.5 m right, head 3.16 m above the lidar
        l.render(100, &ego, &m, &mut img, w, h); // red at 10 s
        let px = |u: usize, v: usize| &img[(v * w + u) * 3..][..3];
        let u = (100.0 + 100.0 * SIDE_OFFSET_M / 20.0) as usize;
        let zc = HEAD_HEIGHT_M - LIDAR_HEIGHT_M;
        let top_lamp = zc + HEAD_SIZE_M[1] / 2.0 - HEAD_SIZE_M[1] * 0.5 / 3.0;
        let v = (50.0 - 100.0 * top_lamp / 20.0) as usize;
        assert_eq!(px(u, v), &[20, 20, 250], "the red lamp is lit");
        let green_row = zc + HEAD_SIZE_M[1] / 2.0 - HEAD_SIZE_M[1] * 2.5 / 3.0;
        let v = (50.0 - 100.0 * green_row / 20.0) as usize;
        assert_eq!(px(u, v), &[45, 45, 45], "the green lamp is dark");
        assert_eq!(
            px(10, 10),
            &[128, 128, 128],
            "the sky elsewhere is untouched"
        );
        // A light behind the camera (and the next one out of range) draws nothing.
        let mut img2 = vec![128u8; w * h * 3];
        l.render(100, &VehicleState { x: 45.0, ..ego }, &m, &mut img2, w, h);
        assert!(img2.iter().all(|&b| b == 128));
    }
}
