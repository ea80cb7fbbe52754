//! Planning: drive path, agent re-encode, longitudinal displacements, selection and PID control
//! (AlignDrive §3.2–3.4 and the appendix "Selection and Control"; the graph and every [U]
//! choice are in `docs/planning-graph.md`).
//!
//! [`Planner`] chains the stages for one frame; each stage is also usable alone
//! ([`DrivePath`], [`AgentEncoder`], [`Longitudinal`], [`Selection`]). The runtime's control
//! process runs [`PidController`] on the selected displacements and path.
//!
//! All buffers are preallocated at load; `forward` allocates nothing in steady state and writes
//! into caller slices ([`PlanningOutputs`]) whose sizes [`PlanningDims`] gives.

pub mod agents;
pub mod anchors;
mod attn;
pub mod control;
pub mod drive_path;
pub mod geometry;
pub mod longitudinal;
pub mod selection;

use aligndrive_config::model::FPN_LEVELS;
use aligndrive_config::{Config, ModelConfig, PlanningConfig};
use aligndrive_nn::{FeatureMaps, Vb};

pub use agents::{AgentEncoder, AgentInputs};
pub use control::{ControlCommand, PidController};
pub use drive_path::{DrivePath, DrivePathInputs, DrivePathOutputs, NUM_COMMANDS, PlanOps};
pub use longitudinal::{Longitudinal, LongitudinalInputs, LongitudinalOutputs};
pub use selection::{Selection, SelectionInputs, SelectionOutputs, SelectionResult};

/// The weight prefix of the unified decoder head that owns every planning tensor.
pub const HEAD_PREFIX: &str = "head.onedecoder_head";

/// Errors of the planning stages.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlanningError {
    /// An input or output slice has the wrong length.
    #[error("planning: `{name}` has {got} values, expected {expected} (check the model config)")]
    Shape {
        /// Which slice.
        name: &'static str,
        /// Values expected.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// The sizes in the config cannot build this graph.
    #[error("planning: {0}")]
    Config(String),
    /// Scores were all NaN, so nothing can be selected.
    #[error("planning: every value of `{0}` is NaN (non-finite perception input?)")]
    NonFinite(&'static str),
}

pub(crate) fn check_len(
    name: &'static str,
    got: usize,
    expected: usize,
) -> Result<(), PlanningError> {
    if got == expected {
        Ok(())
    } else {
        Err(PlanningError::Shape {
            name,
            expected,
            got,
        })
    }
}

/// Sizes of the planning inputs and outputs (floats), derived from the config.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlanningDims {
    /// Feature width C.
    pub c: usize,
    /// Decoder blocks L.
    pub blocks: usize,
    /// Path queries N_d.
    pub paths: usize,
    /// Waypoints per path W.
    pub waypoints: usize,
    /// Displacement anchors M.
    pub anchors: usize,
    /// Steps T+1.
    pub steps: usize,
    /// Longitudinal blocks K.
    pub long_blocks: usize,
    /// Cameras.
    pub cameras: usize,
    /// Agent queries N_a.
    pub agents: usize,
    /// Map queries N_m.
    pub map: usize,
    /// Agent classes.
    pub classes: usize,
    /// FPN floats of all cameras (per camera, per level `[C, H, W]`).
    pub features: usize,
}

impl PlanningDims {
    /// From the model and planning configs.
    pub fn new(model: &ModelConfig, plan: &PlanningConfig) -> Self {
        Self {
            c: model.embed_dims,
            blocks: model.decoder_layers,
            paths: plan.path_queries,
            waypoints: plan.path_waypoints,
            anchors: plan.long_anchors,
            steps: plan.steps(),
            long_blocks: plan.long_blocks,
            cameras: model.cameras,
            agents: model.det_queries,
            map: model.map_queries,
            classes: model.det_classes,
            features: model.feature_len(),
        }
    }

    /// Floats of [`PlanningOutputs::paths`] `[L, N_d, 2W]`.
    pub fn paths_len(&self) -> usize {
        self.blocks * self.paths * 2 * self.waypoints
    }

    /// Floats of [`PlanningOutputs::path_scores`] `[L, N_d]`.
    pub fn path_scores_len(&self) -> usize {
        self.blocks * self.paths
    }

    /// Floats of [`PlanningOutputs::displacements`] `[K, N_d, M, T+1]`.
    pub fn displacements_len(&self) -> usize {
        self.long_blocks * self.paths * self.anchors * self.steps
    }

    /// Floats of [`PlanningOutputs::long_scores`] `[K, N_d, M]`.
    pub fn long_scores_len(&self) -> usize {
        self.long_blocks * self.paths * self.anchors
    }
}

/// Perception outputs and driving inputs of one planning frame (row-major slices).
#[derive(Clone, Copy, Debug)]
pub struct PlanningInputs<'a> {
    /// FPN features: per camera, per level `[C, H_l, W_l]`.
    pub features: &'a [f32],
    /// `[cams, 4, 4]` lidar → image matrices.
    pub projection: &'a [f32],
    /// `det.layer_feat [L, N_a, C]`.
    pub det_layer_feat: &'a [f32],
    /// `det.layer_embed [L, N_a, C]`.
    pub det_layer_embed: &'a [f32],
    /// `map.layer_feat [L, N_m, C]`.
    pub map_layer_feat: &'a [f32],
    /// `map.layer_embed [L, N_m, C]`.
    pub map_layer_embed: &'a [f32],
    /// `det.boxes [N_a, 10]` decoded (`x, y, z, w, l, h, yaw, vx, vy, vz`).
    pub det_boxes: &'a [f32],
    /// `det.cls [N_a, classes]` logits.
    pub det_cls: &'a [f32],
    /// `det.score [N_a]`.
    pub det_score: &'a [f32],
    /// `motion.traj_5hz [N_a, T+1, 2]`.
    pub motion_traj_5hz: &'a [f32],
    /// `map.final_feat [N_m, C]`.
    pub map_final_feat: &'a [f32],
    /// `map.final_embed [N_m, C]`.
    pub map_final_embed: &'a [f32],
    /// `map.score [N_m]`.
    pub map_score: &'a [f32],
    /// Command one-hot `[6]` (HiP-AD: `RoadOption − 1`, VOID → LANEFOLLOW).
    pub command: &'a [f32],
    /// Target point in the lidar frame (m).
    pub target_point: [f32; 2],
}

/// Where a planning frame writes (sizes from [`PlanningDims`]).
#[derive(Debug)]
pub struct PlanningOutputs<'a> {
    /// Paths after every block `[L, N_d, 2W]`.
    pub paths: &'a mut [f32],
    /// Path logits after every block `[L, N_d]`.
    pub path_scores: &'a mut [f32],
    /// Displacements after every longitudinal block `[K, N_d, M, T+1]`.
    pub displacements: &'a mut [f32],
    /// Displacement logits after every block `[K, N_d, M]`.
    pub long_scores: &'a mut [f32],
    /// The selected trajectory `[T+1, 2]`.
    pub trajectory: &'a mut [f32],
    /// The selected displacements `[T+1]`.
    pub displacement: &'a mut [f32],
    /// The selected path `[2W]`.
    pub path: &'a mut [f32],
    /// The selected path's rescored displacement logits `[M]`.
    pub rescored: &'a mut [f32],
}

/// Owned output buffers (tests, benchmarks); [`PlanningBuffers::view`] lends them as outputs.
#[derive(Clone, Debug, Default)]
pub struct PlanningBuffers {
    /// See [`PlanningOutputs::paths`].
    pub paths: Vec<f32>,
    /// See [`PlanningOutputs::path_scores`].
    pub path_scores: Vec<f32>,
    /// See [`PlanningOutputs::displacements`].
    pub displacements: Vec<f32>,
    /// See [`PlanningOutputs::long_scores`].
    pub long_scores: Vec<f32>,
    /// See [`PlanningOutputs::trajectory`].
    pub trajectory: Vec<f32>,
    /// See [`PlanningOutputs::displacement`].
    pub displacement: Vec<f32>,
    /// See [`PlanningOutputs::path`].
    pub path: Vec<f32>,
    /// See [`PlanningOutputs::rescored`].
    pub rescored: Vec<f32>,
}

impl PlanningBuffers {
    /// Zeroed buffers of the right sizes.
    pub fn new(d: &PlanningDims) -> Self {
        Self {
            paths: vec![0.0; d.paths_len()],
            path_scores: vec![0.0; d.path_scores_len()],
            displacements: vec![0.0; d.displacements_len()],
            long_scores: vec![0.0; d.long_scores_len()],
            trajectory: vec![0.0; d.steps * 2],
            displacement: vec![0.0; d.steps],
            path: vec![0.0; 2 * d.waypoints],
            rescored: vec![0.0; d.anchors],
        }
    }

    /// Mutable views for [`Planner::forward`].
    pub fn view(&mut self) -> PlanningOutputs<'_> {
        PlanningOutputs {
            paths: &mut self.paths,
            path_scores: &mut self.path_scores,
            displacements: &mut self.displacements,
            long_scores: &mut self.long_scores,
            trajectory: &mut self.trajectory,
            displacement: &mut self.displacement,
            path: &mut self.path,
            rescored: &mut self.rescored,
        }
    }
}

/// The whole planning graph of one frame: drive path → agent re-encode → longitudinal →
/// selection. Keeps the drive path's temporal memory between frames.
#[derive(Clone, Debug)]
pub struct Planner {
    dims: PlanningDims,
    level_hw: [(usize, usize); FPN_LEVELS],
    maps: FeatureMaps,
    front_s32: Vec<f32>,
    drive_path: DrivePath,
    agents: AgentEncoder,
    longitudinal: Longitudinal,
    selection: Selection,
}

impl Planner {
    /// Loads every planning tensor under `vb` — the head's builder (`root.pp(HEAD_PREFIX)`).
    /// Weight problems are collected by `vb`; call `vb.finish(..)` after loading.
    pub fn load(
        model: &ModelConfig,
        plan: &PlanningConfig,
        vb: &Vb,
    ) -> Result<Self, PlanningError> {
        let dims = PlanningDims::new(model, plan);
        let level_hw: [(usize, usize); FPN_LEVELS] = std::array::from_fn(|l| model.level_hw(l));
        let (h, w) = level_hw[FPN_LEVELS - 1];
        Ok(Self {
            dims,
            level_hw,
            maps: FeatureMaps::new(model.cameras, model.embed_dims, &level_hw),
            front_s32: vec![0.0; model.embed_dims * h * w],
            drive_path: DrivePath::load(model, plan, vb)?,
            agents: AgentEncoder::load(model, plan, vb),
            longitudinal: Longitudinal::load(model, plan, vb),
            selection: Selection::new(model, plan),
        })
    }

    /// [`Planner::load`] from a whole config.
    pub fn from_config(cfg: &Config, vb: &Vb) -> Result<Self, PlanningError> {
        Self::load(&cfg.model, &cfg.planning, vb)
    }

    /// The sizes of inputs and outputs.
    pub fn dims(&self) -> &PlanningDims {
        &self.dims
    }

    /// The drive-path stage (final features, memory).
    pub fn drive_path(&self) -> &DrivePath {
        &self.drive_path
    }

    /// The agent encoder (E_a of the last frame).
    pub fn agents(&self) -> &AgentEncoder {
        &self.agents
    }

    /// The longitudinal stage.
    pub fn longitudinal(&self) -> &Longitudinal {
        &self.longitudinal
    }

    /// The selection stage (per-profile collisions of the last frame).
    pub fn selection(&self) -> &Selection {
        &self.selection
    }

    /// Forgets the temporal memory (e.g. when perception's instance bank resets).
    pub fn reset(&mut self) {
        self.drive_path.reset();
    }

    /// One frame. Allocates nothing in steady state.
    pub fn forward(
        &mut self,
        x: &PlanningInputs<'_>,
        out: &mut PlanningOutputs<'_>,
    ) -> Result<SelectionResult, PlanningError> {
        let d = self.dims;
        check_len("features", x.features.len(), d.features)?;
        let _span = tracing::debug_span!("planning").entered();
        // per camera, per level [C, H, W] → the channels-last sampling store
        let mut off = 0;
        for cam in 0..d.cameras {
            for (l, &(h, w)) in self.level_hw.iter().enumerate() {
                let len = d.c * h * w;
                self.maps
                    .set_camera_level(cam, l, &x.features[off..off + len]);
                if cam == 0 && l == FPN_LEVELS - 1 {
                    self.front_s32.copy_from_slice(&x.features[off..off + len]);
                }
                off += len;
            }
        }
        self.drive_path.forward(
            &DrivePathInputs {
                maps: &self.maps,
                front_s32: &self.front_s32,
                projection: x.projection,
                det_layer_feat: x.det_layer_feat,
                det_layer_embed: x.det_layer_embed,
                map_layer_feat: x.map_layer_feat,
                map_layer_embed: x.map_layer_embed,
                command: x.command,
                target_point: x.target_point,
            },
            &mut DrivePathOutputs {
                paths: out.paths,
                scores: out.path_scores,
            },
        )?;
        self.agents.forward(&AgentInputs {
            boxes: x.det_boxes,
            cls: x.det_cls,
            score: x.det_score,
            traj: x.motion_traj_5hz,
        })?;
        self.longitudinal.forward(
            &LongitudinalInputs {
                paths: self.drive_path.final_paths(),
                path_feat: self.drive_path.final_feat(),
                path_embed: self.drive_path.final_embed(),
                agents: self.agents.embed(),
                map_feat: x.map_final_feat,
                map_embed: x.map_final_embed,
                map_score: x.map_score,
            },
            &mut LongitudinalOutputs {
                displacements: out.displacements,
                scores: out.long_scores,
            },
        )?;
        let (l, k) = (d.blocks, d.long_blocks);
        let np = d.paths;
        let nms = d.paths * d.anchors * d.steps;
        let nm = d.paths * d.anchors;
        self.selection.forward(
            &SelectionInputs {
                paths: self.drive_path.final_paths(),
                path_scores: &out.path_scores[(l - 1) * np..l * np],
                displacements: &out.displacements[(k - 1) * nms..k * nms],
                long_scores: &out.long_scores[(k - 1) * nm..k * nm],
                boxes: x.det_boxes,
                cls: x.det_cls,
                traj: x.motion_traj_5hz,
            },
            &mut SelectionOutputs {
                trajectory: out.trajectory,
                displacement: out.displacement,
                path: out.path,
                rescored: out.rescored,
            },
        )
    }
}
