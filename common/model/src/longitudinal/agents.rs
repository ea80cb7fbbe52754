//! Agent preparation of the longitudinal head (official `drive_path/drive_path_predictor.py
//! DrivePathPredictor.obtain_perception_object_features`, `interpolate_traj`,
//! `find_traffic_lights`; corners: `score_module/compute_b2d_score_wyh.py
//! compute_corners_torch`).
//!
//! Per frame: the top-K detections by max σ(cls) (descending, ties to the lower index); their
//! boxes decoded (`exp` sizes, `atan2` yaw); confidence below the threshold zeroes box and
//! trajectory (the agent stays in the attention, all its corners at the origin); the 2 Hz
//! per-step trajectory is interpolated to 5 Hz; box corners per 5 Hz step; the nearest
//! traffic light ahead gives the light state.

use aligndrive_nn::{sigmoid, topk_indices_into};
use nalgebra::Point2;

use crate::selection::geometry::{Pose, Rect, poses_along_steps};

/// Steps shorter than this keep the previous heading (official `compute_corners_torch`, 0.1 m).
const HEADING_HOLD_DISTANCE: f32 = 0.1;

/// Box layout of `det.anchor` (SparseDrive): x, y, z, log w, log l, log h, sin, cos, vx, vy, vz.
pub const BOX_DIM: usize = 11;
/// Frequency of the detection trajectory (official `interpolate_traj(input_frency=2)`).
pub const DET_TRAJ_HZ: f32 = 2.0;
/// Frequency of the longitudinal steps (official `interpolate_traj(output_frequency=5)`).
pub const STEP_HZ: f32 = 5.0;

/// Sizes of one agent preparation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AgentDims {
    /// Detection queries Na.
    pub num_det: usize,
    /// Detection classes.
    pub classes: usize,
    /// Steps of `det.traj` (2 Hz).
    pub traj_steps: usize,
    /// Agents kept K.
    pub top_k: usize,
    /// 5 Hz steps per agent (T+1).
    pub steps: usize,
}

impl AgentDims {
    /// 5 Hz points the official interpolation produces from `traj_steps` 2 Hz steps (the head
    /// keeps the first `steps`).
    pub fn interpolated_points(&self) -> usize {
        (self.traj_steps + 1) * STEP_HZ as usize / DET_TRAJ_HZ as usize
    }
}

/// Light-state rule (official `find_traffic_lights` with its thresholds).
#[derive(Clone, Debug, PartialEq)]
pub struct LightRule {
    /// Classes that are lights; the state is `class − classes[0] + 1`.
    pub classes: Vec<usize>,
    /// Largest |bearing| (degrees) of the chosen light.
    pub max_angle_deg: f32,
    /// Nearest distance (m).
    pub min_dist: f32,
    /// Farthest distance (m).
    pub max_dist: f32,
}

/// The prepared agents of one frame (buffers allocated once).
#[derive(Clone, Debug)]
pub struct Agents {
    /// Selected det indices `[K]`, topk order.
    pub index: Vec<u32>,
    /// Max σ(cls) `[K]` (not zeroed).
    pub confidence: Vec<f32>,
    /// Argmax class `[K]`.
    pub class: Vec<u32>,
    /// Decoded boxes `[K, 7]` (x, y, z, w, l, h, yaw), zeroed below the threshold.
    pub boxes: Vec<f32>,
    /// Corners `[K, steps, 4, 2]`.
    pub corners: Vec<f32>,
    /// Centres `[K, steps, 2]`.
    pub centers: Vec<f32>,
    /// ‖(x, y)‖ of the (zeroed) box `[K]`.
    pub dist: Vec<f32>,
    /// 0 none, else 1-based light state.
    pub light_state: u32,
    dims: AgentDims,
    conf_all: Vec<f32>,
    order: Vec<usize>,
    abs: Vec<f32>,
    steps5: Vec<f32>,
    sig: Vec<f32>,
}

impl Agents {
    /// Buffers for `dims`.
    pub fn new(dims: AgentDims) -> Self {
        let (k, s) = (dims.top_k, dims.steps);
        Self {
            index: vec![0; k],
            confidence: vec![0.0; k],
            class: vec![0; k],
            boxes: vec![0.0; k * 7],
            corners: vec![0.0; k * s * 8],
            centers: vec![0.0; k * s * 2],
            dist: vec![0.0; k],
            light_state: 0,
            dims,
            conf_all: vec![0.0; dims.num_det],
            order: Vec::with_capacity(dims.num_det),
            abs: vec![0.0; 2 * (dims.traj_steps + 1)],
            steps5: vec![0.0; 2 * s],
            sig: vec![0.0; dims.classes],
        }
    }

    /// The sizes.
    pub fn dims(&self) -> AgentDims {
        self.dims
    }

    /// Prepares the agents from `det.anchor [Na, 11]`, `det.cls [Na, classes]` and
    /// `det.traj [Na, traj_steps, 2]` (slices validated by the caller).
    pub fn prepare(
        &mut self,
        anchor: &[f32],
        cls: &[f32],
        traj: &[f32],
        threshold: f32,
        light: &LightRule,
    ) {
        let AgentDims {
            num_det,
            classes,
            traj_steps,
            top_k,
            steps,
        } = self.dims;
        for i in 0..num_det {
            let row = &cls[i * classes..(i + 1) * classes];
            self.conf_all[i] = row
                .iter()
                .map(|&v| sigmoid(v))
                .fold(f32::NEG_INFINITY, f32::max);
        }
        topk_indices_into(&self.conf_all, top_k, &mut self.order);
        for j in 0..top_k {
            let i = self.order[j];
            self.index[j] = i as u32;
            let conf = self.conf_all[i];
            self.confidence[j] = conf;
            // argmax of σ(cls), first maximum (torch.argmax)
            for (s, &v) in self
                .sig
                .iter_mut()
                .zip(&cls[i * classes..(i + 1) * classes])
            {
                *s = sigmoid(v);
            }
            let mut best = 0;
            for c in 1..classes {
                if self.sig[c] > self.sig[best] {
                    best = c;
                }
            }
            self.class[j] = best as u32;
            let a = &anchor[i * BOX_DIM..(i + 1) * BOX_DIM];
            let keep = conf >= threshold; // inputs are finite (validated)
            let b = &mut self.boxes[j * 7..(j + 1) * 7];
            if keep {
                b.copy_from_slice(&[
                    a[0],
                    a[1],
                    a[2],
                    a[3].exp(),
                    a[4].exp(),
                    a[5].exp(),
                    a[6].atan2(a[7]),
                ]);
            } else {
                b.fill(0.0);
            }
            self.dist[j] = (b[0] * b[0] + b[1] * b[1]).sqrt();
            // 2 Hz per-step trajectory with a zero first step, summed to positions
            let tr = &traj[i * traj_steps * 2..(i + 1) * traj_steps * 2];
            let (mut ax, mut ay) = (0.0f64, 0.0f64);
            self.abs[0] = 0.0;
            self.abs[1] = 0.0;
            for s in 0..traj_steps {
                if keep {
                    ax += f64::from(tr[2 * s]);
                    ay += f64::from(tr[2 * s + 1]);
                }
                self.abs[2 * (s + 1)] = ax as f32;
                self.abs[2 * (s + 1) + 1] = ay as f32;
            }
            interpolate_to_steps(&self.abs, traj_steps + 1, &mut self.steps5);
            let (hl, hw) = (b[3] / 2.0, b[4] / 2.0);
            let init = [b[0], b[1], b[6]];
            corners(
                &self.steps5,
                hl,
                hw,
                init,
                &mut self.corners[j * steps * 8..(j + 1) * steps * 8],
                &mut self.centers[j * steps * 2..(j + 1) * steps * 2],
            );
        }
        self.light_state = self.find_light(light);
    }

    /// Official `find_traffic_lights`: among the selected agents whose class is a light and
    /// whose (zeroed) box has y > 0, the one with the smallest |atan2(x, y + 1e-4)| (first on
    /// ties) is checked alone against the angle and distance limits.
    fn find_light(&self, rule: &LightRule) -> u32 {
        let mut best: Option<(f32, usize)> = None;
        for j in 0..self.dims.top_k {
            let c = self.class[j] as usize;
            let (x, y) = (self.boxes[j * 7], self.boxes[j * 7 + 1]);
            if !rule.classes.contains(&c) || y <= 0.0 {
                continue;
            }
            let angle = x.atan2(y + 0.0001).to_degrees();
            if best.is_none_or(|(a, _)| angle.abs() < a.abs()) {
                best = Some((angle, j));
            }
        }
        let Some((angle, j)) = best else { return 0 };
        let (x, y) = (self.boxes[j * 7], self.boxes[j * 7 + 1]);
        let d = (x * x + y * y).sqrt();
        if angle.abs() <= rule.max_angle_deg && d <= rule.max_dist && d >= rule.min_dist {
            (self.class[j] + 1).saturating_sub(rule.classes[0] as u32)
        } else {
            0
        }
    }
}

/// Official `interpolate_traj(input_frency=2, output_frequency=5)` on positions `abs
/// [n_in, 2]` (times `i/2`): linear interpolation at `k/5` (clamped to the last point), then
/// back to per-step displacements with a zero first step; writes the first `out.len()/2`.
pub fn interpolate_to_steps(abs: &[f32], n_in: usize, out: &mut [f32]) {
    let n_out = out.len() / 2;
    let (mut px, mut py) = (0.0f32, 0.0f32);
    for k in 0..n_out {
        let t = k as f32 / STEP_HZ;
        // searchsorted(input_time, t, right=True)
        let idx = (0..n_in)
            .take_while(|&i| i as f32 / DET_TRAJ_HZ <= t)
            .count();
        let (x, y) = if idx == 0 {
            (abs[0], abs[1])
        } else if idx == n_in {
            (abs[2 * (n_in - 1)], abs[2 * (n_in - 1) + 1])
        } else {
            let (t0, t1) = ((idx - 1) as f32 / DET_TRAJ_HZ, idx as f32 / DET_TRAJ_HZ);
            let alpha = (t - t0) / (t1 - t0);
            (
                abs[2 * (idx - 1)] * (1.0 - alpha) + abs[2 * idx] * alpha,
                abs[2 * (idx - 1) + 1] * (1.0 - alpha) + abs[2 * idx + 1] * alpha,
            )
        };
        if k == 0 {
            out[0] = 0.0;
            out[1] = 0.0;
        } else {
            out[2 * k] = x - px;
            out[2 * k + 1] = y - py;
        }
        (px, py) = (x, y);
    }
}

/// Official `compute_corners_torch(steps, hl, hw, init_state=(x, y, yaw))` with its 0.1 m
/// heading hold (the one implementation: [`poses_along_steps`]): `steps [S, 2]` →
/// `corners [S, 4, 2]` (order (+l,+w), (+l,−w), (−l,−w), (−l,+w), local x along the heading),
/// `centers [S, 2]`.
pub fn corners(
    steps: &[f32],
    hl: f32,
    hw: f32,
    init: [f32; 3],
    corners: &mut [f32],
    centers: &mut [f32],
) {
    let init = Pose {
        position: Point2::new(init[0], init[1]),
        yaw: init[2],
    };
    poses_along_steps(steps, init, HEADING_HOLD_DISTANCE, |t, p| {
        centers[2 * t] = p.position.x;
        centers[2 * t + 1] = p.position.y;
        let rect = Rect::from_pose(p.position, p.yaw, hl, hw);
        for (m, c) in rect.corners.iter().enumerate() {
            corners[t * 8 + 2 * m] = c.x;
            corners[t * 8 + 2 * m + 1] = c.y;
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_is_linear_in_time_and_holds_the_end() {
        // positions at 0, 0.5, 1.0 s: (0,0), (0,1), (0,3)
        let abs = [0.0, 0.0, 0.0, 1.0, 0.0, 3.0];
        let mut out = vec![0.0; 2 * 7]; // t = 0 .. 1.2 s
        interpolate_to_steps(&abs, 3, &mut out);
        let ys: Vec<f32> = out.chunks(2).map(|s| s[1]).collect();
        let want = [0.0, 0.4, 0.4, 0.6, 0.8, 0.8, 0.0];
        for (a, b) in ys.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{ys:?}");
        }
    }

    #[test]
    fn corners_of_a_box_moving_forward() {
        // a 4 x 2 box at (1, 5) heading +y (yaw π/2), moving 1 m per step along +y
        let steps = [0.0, 0.0, 0.0, 1.0, 0.0, 1.0];
        let (mut c, mut p) = (vec![0.0; 24], vec![0.0; 6]);
        corners(
            &steps,
            2.0,
            1.0,
            [1.0, 5.0, std::f32::consts::FRAC_PI_2],
            &mut c,
            &mut p,
        );
        assert_eq!(&p, &[1.0, 5.0, 1.0, 6.0, 1.0, 7.0]);
        // first corner (+l, +w) with heading +y: (x − w, y + l)
        for t in 0..3 {
            assert!(
                (c[t * 8] - 0.0).abs() < 1e-5 && (c[t * 8 + 1] - (7.0 + t as f32)).abs() < 1e-5
            );
        }
    }

    #[test]
    fn low_confidence_agents_are_zeroed_and_the_light_is_found() {
        let dims = AgentDims {
            num_det: 3,
            classes: 9,
            traj_steps: 6,
            top_k: 2,
            steps: 16,
        };
        assert_eq!(dims.interpolated_points(), 17);
        let mut anchor = vec![0.0; 3 * BOX_DIM];
        anchor[..8].copy_from_slice(&[0.5, 20.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]); // light ahead
        anchor[BOX_DIM..BOX_DIM + 8].copy_from_slice(&[3.0, 4.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0]);
        let mut cls = vec![-9.0; 27];
        cls[7] = 3.0; // agent 0: class 7 (traffic_light_1), confident
        cls[9] = -2.0; // agent 1: class 0, σ = 0.12 < 0.3
        cls[18 + 1] = -5.0;
        let traj = vec![1.0; 3 * 12];
        let rule = LightRule {
            classes: vec![6, 7, 8],
            max_angle_deg: 15.0,
            min_dist: 1.0,
            max_dist: 40.0,
        };
        let mut a = Agents::new(dims);
        a.prepare(&anchor, &cls, &traj, 0.3, &rule);
        assert_eq!(a.index, [0, 1]);
        assert_eq!(a.class, [7, 0]);
        assert_eq!(a.light_state, 2);
        assert_eq!(&a.boxes[7..14], &[0.0; 7]);
        assert!(a.corners[16 * 8..].iter().all(|&v| v == 0.0));
        assert_eq!(a.dist[1], 0.0);
        assert!((a.dist[0] - (0.25f32 + 400.0).sqrt()).abs() < 1e-4);
    }
}
