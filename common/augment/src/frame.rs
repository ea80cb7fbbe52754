//! Ground-truth frames as the augmentation sees them, and the per-frame random stream.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::FrameError;
use crate::geometry::{AgentBox, Plane, Vec2, constant_velocity, cumulative};

/// One agent of a frame: box, constant velocity, detection confidence, validity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Agent {
    /// Box at t = 0.
    pub bbox: AgentBox,
    /// Velocity (m/s); the agent moves at it for the whole horizon.
    pub velocity: Vec2,
    /// Detection confidence; the lowest valid one is replaced by an inserted agent.
    pub confidence: f32,
    /// Whether the slot holds an agent (padding slots are `false`).
    pub valid: bool,
}

impl Agent {
    /// The agent as a file row (`agents [F, A, 7]`): x, y, w, l, yaw, vx, vy.
    pub fn to_row(&self) -> [f32; 7] {
        let (b, v) = (self.bbox, self.velocity);
        [b.center.x, b.center.y, b.width, b.length, b.yaw, v.x, v.y]
    }

    /// Centre positions at t = 0..=steps under constant velocity.
    pub fn motion(&self, steps: usize, step_s: f32) -> Vec<Vec2> {
        constant_velocity(self.bbox.center, self.velocity, steps, step_s)
    }
}

/// The ground truth of one training frame (one row of the safetensors file).
#[derive(Debug, Clone, PartialEq)]
pub struct GtFrame {
    /// Stable id; seeds the frame's random stream (the file's `frame_id`, else its row).
    pub frame_id: u64,
    /// Ego positions at t = 0..=T; `ego_traj[0]` is the current position.
    pub ego_traj: Vec<Vec2>,
    /// Longitudinal displacement along the drive path in each of the T steps (m, >= 0).
    pub ego_disp: Vec<f32>,
    /// Ground-truth drive path, a polyline starting at the ego (see [`GtFrame::path`]).
    pub drive_path: Vec<Vec2>,
    /// The agent slots, valid or padding.
    pub agents: Vec<Agent>,
}

impl GtFrame {
    /// Future steps T.
    pub fn steps(&self) -> usize {
        self.ego_disp.len()
    }

    /// Distance travelled over the first `steps` steps: Σ ego_disp (the paper's
    /// "ComputeEgoDisplacement" over 3 s, measured along the path).
    pub fn travel_m(&self, steps: usize) -> f32 {
        self.ego_disp.iter().take(steps).sum()
    }

    /// The polyline along which displacements are measured: `drive_path`, with `ego_traj[0]`
    /// prepended when the path does not already start there (within 1 cm).
    pub fn path(&self) -> Vec<Vec2> {
        let start = self.ego_traj.first().copied().unwrap_or(Vec2::ZERO);
        match self.drive_path.first() {
            Some(p) if p.dist(start) <= 0.01 => self.drive_path.clone(),
            _ => std::iter::once(start)
                .chain(self.drive_path.iter().copied())
                .collect(),
        }
    }

    /// Ego positions reached by walking `disp` along [`GtFrame::path`] (length `disp.len() + 1`).
    pub fn positions_for(&self, disp: &[f32]) -> Vec<Vec2> {
        let path = self.path();
        cumulative(disp)
            .into_iter()
            .map(|s| crate::geometry::point_at(&path, s).0)
            .collect()
    }

    /// Checks lengths and values, so the algorithms never index out of range.
    pub fn validate(&self) -> Result<(), FrameError> {
        if self.ego_disp.is_empty() {
            return Err(FrameError::Length {
                what: "ego_disp",
                expected: 1,
                found: 0,
                fix: "at least one future step",
            });
        }
        if self.ego_traj.len() != self.ego_disp.len() + 1 {
            return Err(FrameError::Length {
                what: "ego_traj",
                expected: self.ego_disp.len() + 1,
                found: self.ego_traj.len(),
                fix: "T future steps need T+1 positions, t = 0 included",
            });
        }
        fn finite(
            what: &'static str,
            mut vals: impl Iterator<Item = f32>,
        ) -> Result<(), FrameError> {
            match vals.position(|v| !v.is_finite()) {
                Some(index) => Err(FrameError::NonFinite { what, index }),
                None => Ok(()),
            }
        }
        finite("ego_traj", self.ego_traj.iter().flat_map(|p| [p.x, p.y]))?;
        finite("ego_disp", self.ego_disp.iter().copied())?;
        finite(
            "drive_path",
            self.drive_path.iter().flat_map(|p| [p.x, p.y]),
        )?;
        finite(
            "agents",
            self.agents
                .iter()
                .flat_map(|a| a.to_row().into_iter().chain([a.confidence])),
        )?;
        if let Some((step, &value)) = self.ego_disp.iter().enumerate().find(|(_, d)| **d < -0.05) {
            return Err(FrameError::NegativeDisplacement { step, value });
        }
        Ok(())
    }
}

/// The frame's random stream: ChaCha8 seeded with `seed`, on stream `frame_id`. Each frame's
/// draws depend only on (seed, frame id), never on which frames came before it.
pub fn frame_rng(seed: u64, frame_id: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(frame_id);
    rng
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngExt;

    fn frame() -> GtFrame {
        GtFrame {
            frame_id: 3,
            ego_traj: (0..=3).map(|t| Vec2::new(0.0, t as f32)).collect(),
            ego_disp: vec![1.0; 3],
            drive_path: vec![Vec2::new(0.0, 1.0), Vec2::new(0.0, 10.0)],
            agents: vec![],
        }
    }

    #[test]
    fn path_prepends_the_ego_and_positions_walk_it() {
        let f = frame();
        assert_eq!(f.path()[0], Vec2::ZERO);
        assert_eq!(f.path().len(), 3);
        let p = f.positions_for(&[0.5, 0.5, 2.0]);
        assert_eq!(
            p,
            vec![
                Vec2::ZERO,
                Vec2::new(0.0, 0.5),
                Vec2::new(0.0, 1.0),
                Vec2::new(0.0, 3.0)
            ]
        );
        assert_eq!(f.travel_m(15), 3.0);
        assert_eq!(f.travel_m(2), 2.0);
    }

    #[test]
    fn validation_names_the_problem() {
        let mut f = frame();
        f.ego_traj.pop();
        assert!(matches!(
            f.validate(),
            Err(FrameError::Length {
                what: "ego_traj",
                ..
            })
        ));
        let mut f = frame();
        f.ego_disp[1] = f32::NAN;
        assert_eq!(
            f.validate(),
            Err(FrameError::NonFinite {
                what: "ego_disp",
                index: 1
            })
        );
        let mut f = frame();
        f.ego_disp[2] = -1.0;
        assert!(matches!(
            f.validate(),
            Err(FrameError::NegativeDisplacement { step: 2, .. })
        ));
    }

    #[test]
    fn frame_streams_are_independent_of_order() {
        let a: u64 = frame_rng(9, 5).random();
        let _ = frame_rng(9, 4).random::<u64>();
        assert_eq!(a, frame_rng(9, 5).random::<u64>());
        assert_ne!(a, frame_rng(9, 6).random::<u64>());
        assert_ne!(a, frame_rng(10, 5).random::<u64>());
    }
}
