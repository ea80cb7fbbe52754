//! A seeded generator of synthetic ground-truth frames, for tests, examples and figures.
//!
//! The ego starts at the origin heading +y, with a random speed, acceleration and constant
//! curvature; the drive path is that arc sampled every metre; agents are random boxes with
//! random constant velocities around the ego.

use rand::RngExt;

use crate::frame::{Agent, GtFrame, frame_rng};
use crate::geometry::{AgentBox, Plane, Vec2, cumulative, point_at};

/// Parameters of the generator.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Seed; frame `i` is a pure function of `(seed, i)`.
    pub seed: u64,
    /// Future steps T.
    pub steps: usize,
    /// Step length (s).
    pub step_s: f32,
    /// Agent slots per frame.
    pub agents: usize,
    /// Share of frames in which the ego (nearly) stands still.
    pub stationary_fraction: f32,
    /// Largest initial ego speed (m/s).
    pub max_speed_mps: f32,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            steps: 15,
            step_s: 0.2,
            agents: 8,
            stationary_fraction: 0.15,
            max_speed_mps: 15.0,
        }
    }
}

/// The drive-path arc of curvature `kappa` from the origin, heading +y, sampled every metre.
pub fn arc_path(kappa: f32, length_m: f32) -> Vec<Vec2> {
    let n = length_m.ceil().max(1.0) as usize;
    (0..=n)
        .map(|i| {
            let s = i as f32;
            if kappa.abs() < 1e-6 {
                Vec2::new(0.0, s)
            } else {
                // Heading θ(s) = π/2 + κ s; κ > 0 turns left (towards -x).
                let th = std::f32::consts::FRAC_PI_2 + kappa * s;
                Vec2::new((th.sin() - 1.0) / kappa, -th.cos() / kappa)
            }
        })
        .collect()
}

/// Frame `frame_id` of the synthetic set.
pub fn synth_frame(cfg: &SynthConfig, frame_id: u64) -> GtFrame {
    // A stream of its own, so that the generator never correlates with the augmentation.
    let mut rng = frame_rng(cfg.seed ^ 0x5EED_F00D_D00D_F00D, frame_id);
    let stationary = rng.random::<f32>() < cfg.stationary_fraction;
    let (v0, accel) = if stationary {
        (rng.random_range(0.0..=0.1f32), 0.0)
    } else {
        (
            rng.random_range(0.5..=cfg.max_speed_mps.max(0.5)),
            rng.random_range(-2.0..=1.5f32),
        )
    };
    let kappa = rng.random_range(-0.04..=0.04f32);
    let ego_disp: Vec<f32> = (0..cfg.steps)
        .map(|t| {
            let v = (v0 + accel * (t as f32 + 0.5) * cfg.step_s).max(0.0);
            v * cfg.step_s
        })
        .collect();
    let total = cumulative(&ego_disp)[cfg.steps];
    let drive_path = arc_path(kappa, (total + 15.0).max(30.0));
    let ego_traj = cumulative(&ego_disp)
        .into_iter()
        .map(|s| point_at(&drive_path, s).0)
        .collect();
    let agents = (0..cfg.agents)
        .map(|_| {
            let yaw = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
            let speed = rng.random_range(0.0..=10.0f32);
            Agent {
                bbox: AgentBox {
                    center: Vec2::new(
                        rng.random_range(-25.0..=25.0),
                        rng.random_range(-15.0..=50.0),
                    ),
                    width: rng.random_range(1.7..=2.2),
                    length: rng.random_range(4.0..=5.2),
                    yaw,
                },
                velocity: Vec2::from_angle(yaw) * speed,
                confidence: rng.random_range(0.05..=1.0),
                valid: rng.random::<f32>() < 0.9,
            }
        })
        .collect();
    GtFrame {
        frame_id,
        ego_traj,
        ego_disp,
        drive_path,
        agents,
    }
}

/// Frames `0..n` of the synthetic set.
pub fn synth_frames(cfg: &SynthConfig, n: usize) -> Vec<GtFrame> {
    (0..n as u64).map(|i| synth_frame(cfg, i)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arc_path_has_unit_spacing_and_turns_left_for_positive_curvature() {
        let p = arc_path(0.05, 20.0);
        for w in p.windows(2) {
            assert!((w[0].dist(w[1]) - 1.0).abs() < 1e-3);
        }
        assert!(p[20].x < 0.0 && p[20].y > 0.0);
        assert_eq!(arc_path(0.0, 3.0)[3], Vec2::new(0.0, 3.0));
    }

    #[test]
    fn frames_are_valid_and_reproducible() {
        let cfg = SynthConfig::default();
        let a = synth_frames(&cfg, 50);
        assert_eq!(a, synth_frames(&cfg, 50));
        assert_eq!(a[7], synth_frame(&cfg, 7));
        for f in &a {
            f.validate().unwrap();
            assert_eq!(f.ego_traj.len(), 16);
            assert_eq!(f.agents.len(), 8);
            // The trajectory lies on the path at the cumulative displacements.
            let back = f.positions_for(&f.ego_disp);
            for (p, q) in back.iter().zip(&f.ego_traj) {
                assert!(p.dist(*q) < 1e-4);
            }
        }
    }
}
