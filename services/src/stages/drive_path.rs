//! Drive path: the features topic in (FPN features and per-block agent/map queries, read in
//! place; the frame's rig, command and target point passed through by perception), the paths
//! topic out (every block's paths and scores written by the model into the loaned sample, then
//! the final path queries and embeddings the longitudinal stage attends with).

use aligndrive_config::Config;
use aligndrive_config::model::FPN_LEVELS;
use aligndrive_contracts::layout::{features as f, paths as p};
use aligndrive_contracts::{TensorLayout, Topic};
use aligndrive_model::planning::{DrivePath, DrivePathInputs, DrivePathOutputs, HEAD_PREFIX};
use aligndrive_nn::{FeatureMaps, Vb};
use aligndrive_runtime::stage::FrameContext;
use aligndrive_runtime::{Stage, StageError};

use super::{BuildError, stage_err, tensor};

const INPUTS: [Topic; 1] = [Topic::Features];
const READS: [&str; 8] = [
    f::FPN,
    f::DET_LAYER_FEAT,
    f::DET_LAYER_EMBED,
    f::MAP_LAYER_FEAT,
    f::MAP_LAYER_EMBED,
    f::PROJECTION,
    f::COMMAND,
    f::TARGET_POINT,
];

/// The drive-path stage.
#[derive(Debug)]
pub struct DrivePathStage {
    model: DrivePath,
    level_hw: [(usize, usize); FPN_LEVELS],
    cameras: usize,
    c: usize,
    /// The channels-last sampling store the deformable aggregation reads (the model's own
    /// layout; filled from the shared sample once per frame).
    maps: FeatureMaps,
    /// FRONT camera's stride-32 map `[C, h, w]`.
    front_s32: Vec<f32>,
    /// Neutral features for [`Stage::warm_up`] (dropped after it).
    warm: Option<(TensorLayout, Vec<f32>)>,
}

impl DrivePathStage {
    /// Builds the drive path from `root` (the checkpoint root; its tensors live under
    /// `head.onedecoder_head`).
    pub fn new(cfg: &Config, root: &Vb) -> Result<Self, BuildError> {
        let m = &cfg.model;
        let level_hw: [(usize, usize); FPN_LEVELS] = std::array::from_fn(|l| m.level_hw(l));
        let (h, w) = level_hw[FPN_LEVELS - 1];
        let features = TensorLayout::features(cfg)?;
        let neutral = super::neutral_payload(cfg, &features);
        Ok(Self {
            warm: Some((features, neutral)),
            model: DrivePath::load(m, &cfg.planning, &root.pp(HEAD_PREFIX))?,
            maps: FeatureMaps::new(m.cameras, m.embed_dims, &level_hw),
            front_s32: vec![0.0; m.embed_dims * h * w],
            level_hw,
            cameras: m.cameras,
            c: m.embed_dims,
        })
    }

    /// The model (final features, memory).
    pub fn model(&self) -> &DrivePath {
        &self.model
    }
}

impl Stage for DrivePathStage {
    fn inputs(&self) -> &[Topic] {
        &INPUTS
    }

    fn output(&self) -> Topic {
        Topic::Paths
    }

    fn reads(&self, _k: usize) -> &[&'static str] {
        &READS
    }

    fn process(
        &mut self,
        _ctx: &FrameContext,
        inputs: &[&[f32]],
        layouts: &[&TensorLayout],
        output: &mut [f32],
        out_layout: &TensorLayout,
    ) -> Result<(), StageError> {
        let (fl, x) = (layouts[0], inputs[0]);
        let features = tensor(fl, x, f::FPN)?;
        // per camera, per level [C, H, W] → the channels-last sampling store
        let mut off = 0;
        for cam in 0..self.cameras {
            for (l, &(h, w)) in self.level_hw.iter().enumerate() {
                let len = self.c * h * w;
                self.maps
                    .set_camera_level(cam, l, &features[off..off + len]);
                if cam == 0 && l == FPN_LEVELS - 1 {
                    self.front_s32.copy_from_slice(&features[off..off + len]);
                }
                off += len;
            }
        }
        let tp = tensor(fl, x, f::TARGET_POINT)?;
        let [paths, scores, feat, embed] = out_layout.split_mut::<4>(output).map_err(stage_err)?;
        self.model
            .forward(
                &DrivePathInputs {
                    maps: &self.maps,
                    front_s32: &self.front_s32,
                    projection: tensor(fl, x, f::PROJECTION)?,
                    det_layer_feat: tensor(fl, x, f::DET_LAYER_FEAT)?,
                    det_layer_embed: tensor(fl, x, f::DET_LAYER_EMBED)?,
                    map_layer_feat: tensor(fl, x, f::MAP_LAYER_FEAT)?,
                    map_layer_embed: tensor(fl, x, f::MAP_LAYER_EMBED)?,
                    command: tensor(fl, x, f::COMMAND)?,
                    target_point: [tp[0], tp[1]],
                },
                &mut DrivePathOutputs { paths, scores },
            )
            .map_err(stage_err)?;
        feat.copy_from_slice(self.model.final_feat());
        embed.copy_from_slice(self.model.final_embed());
        debug_assert_eq!(out_layout.specs()[2].name, p::PATH_FEAT);
        Ok(())
    }

    fn warm_up(&mut self, output: &mut [f32], out_layout: &TensorLayout) -> Result<(), StageError> {
        let Some((layout, features)) = self.warm.take() else {
            return Ok(());
        };
        let ctx = FrameContext {
            frame_id: 0,
            sensor_time_ns: 0,
            ego: [0.0; 4],
            learn: false, // a warm-up leaves no temporal memory behind
        };
        let r = self.process(&ctx, &[&features], &[&layout], output, out_layout);
        // The first real frame starts without temporal memory.
        self.model.reset();
        r
    }
}
