//! Perception: the sensor frame in, the features topic out. The native camera frames are
//! preprocessed here, in the perception process, as the official agent does
//! ([`aligndrive_camera::Preprocessor`]: JPEG round trip, Pillow bicubic resize, crop,
//! BGR->RGB, normalisation) into the stage's own network-input buffer, and the native
//! projections are updated to the network input's pixels. The model writes its twenty outputs
//! (FPN features first) straight into the loaned sample; behind them go the network-input
//! projection and the frame tensors planning needs (pose, ego status, command, target
//! points) and the scene's traffic-light ground truth (for the record), passed through.

use aligndrive_camera::Preprocessor;
use aligndrive_config::Config;
use aligndrive_contracts::layout::{features as f, frame};
use aligndrive_contracts::{TensorLayout, Topic};
use aligndrive_model::perception::{Perception, PerceptionInput};
use aligndrive_nn::Vb;
use aligndrive_runtime::stage::FrameContext;
use aligndrive_runtime::{Stage, StageError};

use super::{BuildError, stage_err, tensor};

const INPUTS: [Topic; 1] = [Topic::Frame];
const READS: [&str; 8] = [
    frame::IMAGES,
    frame::PROJECTION,
    frame::LIDAR2GLOBAL,
    frame::EGO_STATUS,
    frame::NAV_COMMAND,
    frame::NAV_TP_NEAR,
    frame::NAV_TP_FAR,
    frame::SCENE_LIGHT,
];

/// The perception stage.
#[derive(Debug)]
pub struct PerceptionStage {
    model: Perception,
    model_len: usize,
    /// Native frames to the network input.
    pre: Preprocessor,
    /// The network input `[cameras, 3, H, W]` (allocated once).
    images: Vec<f32>,
    /// The network-input projections `[cameras, 4, 4]` (allocated once).
    projection: Vec<f32>,
    /// A neutral frame for [`Stage::warm_up`] (dropped after it).
    warm: Option<(TensorLayout, Vec<f32>)>,
}

/// Checks that the features contract starts with exactly the model's outputs (names, offsets,
/// lengths): the model writes into the sample by its own layout.
pub fn check_contract(
    model: &aligndrive_model::perception::OutputLayout,
    contract: &TensorLayout,
) -> Result<(), BuildError> {
    let bad = |detail: String| BuildError::Contract {
        topic: "perception/features",
        detail,
    };
    if model.entries().len() > contract.specs().len() {
        return Err(bad(format!(
            "the model writes {} tensors, the contract declares {}",
            model.entries().len(),
            contract.specs().len()
        )));
    }
    for (m, c) in model.entries().iter().zip(contract.specs()) {
        if m.name != c.name || m.offset != c.offset || m.len != c.len || m.shape != c.dims() {
            return Err(bad(format!(
                "model `{}` {:?} at {} vs contract `{}` {:?} at {}",
                m.name,
                m.shape,
                m.offset,
                c.name,
                c.dims(),
                c.offset
            )));
        }
    }
    if contract.model_outputs_len() != model.total_len() {
        return Err(bad(format!(
            "model outputs hold {} floats, the contract {}",
            model.total_len(),
            contract.model_outputs_len()
        )));
    }
    Ok(())
}

impl PerceptionStage {
    /// Builds the graph from `root` (the checkpoint root) and checks the features contract.
    /// The caller validates the weights (`weights::finish_stage`) before running.
    pub fn new(cfg: &Config, root: &Vb) -> Result<Self, BuildError> {
        let model =
            Perception::load(root, &cfg.model).map_err(|e| BuildError::Model(e.to_string()))?;
        check_contract(model.layout(), &TensorLayout::features(cfg)?)?;
        let frame_layout = TensorLayout::frame(cfg)?;
        let neutral = super::neutral_payload(cfg, &frame_layout)?;
        let pre = Preprocessor::from_config(cfg)?;
        Ok(Self {
            model_len: model.layout().total_len(),
            model,
            images: vec![0.0; pre.input_len()],
            projection: vec![0.0; cfg.model.cameras * 16],
            pre,
            warm: Some((frame_layout, neutral)),
        })
    }
}

impl Stage for PerceptionStage {
    fn inputs(&self) -> &[Topic] {
        &INPUTS
    }

    fn output(&self) -> Topic {
        Topic::Features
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
        let (fl, fr) = (layouts[0], inputs[0]);
        let frames = fl.tensor_u8(fr, frame::IMAGES).map_err(stage_err)?;
        self.pre
            .images(frames, &mut self.images)
            .map_err(stage_err)?;
        self.pre
            .projections(tensor(fl, fr, frame::PROJECTION)?, &mut self.projection)
            .map_err(stage_err)?;
        let input = PerceptionInput {
            images: &self.images,
            projection: &self.projection,
            lidar2global: tensor(fl, fr, frame::LIDAR2GLOBAL)?,
            // Seconds on the pipeline clock (simulation time in lockstep): the bank uses differences.
            timestamp: ctx.sensor_time_ns as f64 * 1e-9,
        };
        // Pass-through first (the model's views borrow the front of the sample).
        for (dst, src) in f::PASS_THROUGH {
            let s = out_layout.get(dst).map_err(stage_err)?;
            output[s.offset..s.offset + s.len].copy_from_slice(tensor(fl, fr, src)?);
        }
        out_layout
            .tensor_mut(output, f::PROJECTION)
            .map_err(stage_err)?
            .copy_from_slice(&self.projection);
        let mut outs = self
            .model
            .layout()
            .split(&mut output[..self.model_len])
            .map_err(stage_err)?;
        // An invalid input is computed on but leaves the det bank as it was.
        self.model
            .forward_learning(&input, &mut outs, ctx.learn)
            .map_err(stage_err)
    }

    fn warm_up(&mut self, output: &mut [f32], out_layout: &TensorLayout) -> Result<(), StageError> {
        let Some((layout, frame)) = self.warm.take() else {
            return Ok(());
        };
        let ctx = FrameContext {
            frame_id: 0,
            sensor_time_ns: 0,
            ego: [0.0; 4],
            learn: false, // a warm-up leaves no temporal memory behind
        };
        let r = self.process(&ctx, &[&frame], &[&layout], output, out_layout);
        // The first real frame starts with an empty instance bank.
        self.model.reset();
        r
    }
}
