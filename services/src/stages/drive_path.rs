//! Drive path: the features topic in (the FPN features sampled in place in the shared sample,
//! which perception writes channels-last for the sampler; the `fusion.*` selections, the
//! network projection and the navigation inputs perception passed through),
//! the paths topic out: the official drive-path head (`head.motion_plan_head` with the plan
//! side of `head.fusion_model`) writes its outputs straight into the loaned sample, then the
//! ego status and command go behind them for control.

use aligndrive_config::Config;
use aligndrive_config::model::FPN_LEVELS;
use aligndrive_contracts::layout::{features as f, paths as p};
use aligndrive_contracts::{TensorLayout, Topic};
use aligndrive_model::drive_path::{
    DrivePath, DrivePathInputs, DrivePathLayout, DrivePathShape, FusionInputs,
};
use aligndrive_nn::{FeatureGeometry, Vb};
use aligndrive_runtime::stage::FrameContext;
use aligndrive_runtime::{Stage, StageError};

use super::{BuildError, stage_err, tensor};

const INPUTS: [Topic; 1] = [Topic::Features];
const READS: [&str; 15] = [
    f::FPN,
    f::FUSION_AGENT_FEAT,
    f::FUSION_AGENT_EMBED,
    f::FUSION_AGENT_DIST,
    f::FUSION_MAP_FEAT,
    f::FUSION_MAP_EMBED,
    f::FUSION_MAP_DIST,
    f::FUSION_TEMP_FEAT,
    f::FUSION_TEMP_EMBED,
    f::FUSION_TEMP_DIST,
    f::FUSION_TEMP_VALID,
    f::PROJECTION,
    f::NAV_COMMAND,
    f::NAV_TP_NEAR,
    f::NAV_TP_FAR,
];

/// The drive-path stage.
#[derive(Debug)]
pub struct DrivePathStage {
    model: DrivePath,
    layout: DrivePathLayout,
    image_wh: (f32, f32),
    /// Rows of the command codebook (`drive_path.commands`).
    commands: usize,
    /// Where each camera's and level's channels-last map sits in the sample's `features`.
    geometry: FeatureGeometry,
    /// Neutral features for [`Stage::warm_up`] (dropped after it).
    warm: Option<(TensorLayout, Vec<f32>)>,
}

/// The official command index of a `nav.command` value: an integer in `0..commands`.
pub(crate) fn command_index(v: f32, commands: usize) -> Result<usize, StageError> {
    if v.is_finite() && v >= 0.0 && v.fract() == 0.0 && (v as usize) < commands {
        Ok(v as usize)
    } else {
        Err(StageError(format!(
            "nav.command is {v}, expected an integer command 0..{commands} (the official \
             RoadOption - 1 after extend/refine)"
        )))
    }
}

impl DrivePathStage {
    /// Builds the head from `root` (the checkpoint root) and checks the paths contract.
    pub fn new(cfg: &Config, root: &Vb) -> Result<Self, BuildError> {
        let m = &cfg.model;
        let shape = DrivePathShape::new(m, &cfg.drive_path);
        let model = DrivePath::load(root, &shape);
        let layout = DrivePathLayout::new(&shape);
        let level_hw: [(usize, usize); FPN_LEVELS] = std::array::from_fn(|l| m.level_hw(l));
        let features = TensorLayout::features(cfg)?;
        let neutral = super::neutral_payload(cfg, &features)?;
        Ok(Self {
            warm: Some((features, neutral)),
            model,
            layout,
            geometry: FeatureGeometry::new(m.cameras, m.embed_dims, &level_hw),
            image_wh: (m.image_width as f32, m.image_height as f32),
            commands: cfg.drive_path.commands,
        })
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
        ctx: &FrameContext,
        inputs: &[&[f32]],
        layouts: &[&TensorLayout],
        output: &mut [f32],
        out_layout: &TensorLayout,
    ) -> Result<(), StageError> {
        let (fl, x) = (layouts[0], inputs[0]);
        // Sampled in place: perception wrote them channels-last, the sampler's layout.
        let features = tensor(fl, x, f::FPN)?;
        let maps = self.geometry.view(features).ok_or_else(|| {
            StageError(format!(
                "features hold {} floats, the FPN maps of [model] need {} (same config as \
                 perception)",
                features.len(),
                self.geometry.len()
            ))
        })?;
        let t = |name| tensor(fl, x, name);
        let two = |name| -> Result<[f32; 2], StageError> {
            let v = tensor(fl, x, name)?;
            Ok([v[0], v[1]])
        };
        let command = command_index(t(f::NAV_COMMAND)?[0], self.commands)?;
        let inp = DrivePathInputs {
            features: maps,
            projection: t(f::PROJECTION)?,
            image_wh: self.image_wh,
            fusion: FusionInputs {
                agent_feat: t(f::FUSION_AGENT_FEAT)?,
                agent_embed: t(f::FUSION_AGENT_EMBED)?,
                agent_dist: t(f::FUSION_AGENT_DIST)?,
                map_feat: t(f::FUSION_MAP_FEAT)?,
                map_embed: t(f::FUSION_MAP_EMBED)?,
                map_dist: t(f::FUSION_MAP_DIST)?,
                temp_feat: t(f::FUSION_TEMP_FEAT)?,
                temp_embed: t(f::FUSION_TEMP_EMBED)?,
                temp_dist: t(f::FUSION_TEMP_DIST)?,
                temp_valid: t(f::FUSION_TEMP_VALID)?[0] > 0.5,
            },
            command,
            tp_near: two(f::NAV_TP_NEAR)?,
            tp_far: two(f::NAV_TP_FAR)?,
            timestamp: ctx.sensor_time_ns as f64 * 1e-9,
        };
        for (dst, src) in p::PASS_THROUGH {
            out_layout
                .tensor_mut(output, dst)
                .map_err(stage_err)?
                .copy_from_slice(tensor(fl, x, src)?);
        }
        let mut outs = self
            .layout
            .split(&mut output[..self.layout.len()])
            .map_err(stage_err)?;
        // An invalid input is computed on but leaves the plan history as it was.
        self.model
            .forward_learning(&inp, &mut outs, ctx.learn)
            .map_err(stage_err)?;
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
        // The first real frame starts with an empty plan history.
        self.model.reset();
        r
    }
}
