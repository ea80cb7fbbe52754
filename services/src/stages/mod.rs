//! The three model stages as [`aligndrive_runtime::Stage`] adapters: each carves its input
//! samples and its loaned output sample by the contracts' layouts and lets the model read and
//! write them in place. No IPC here, no staging buffers: the runtime's generic loop owns the
//! samples, this code only maps tensors to the model's arguments.

pub mod drive_path;
pub mod longitudinal;
pub mod perception;

use aligndrive_contracts::{LayoutError, TensorLayout};
use aligndrive_runtime::StageError;

pub use drive_path::DrivePathStage;
pub use longitudinal::LongitudinalStage;
pub use perception::PerceptionStage;

/// Why a stage adapter could not be built.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BuildError {
    /// A contract layout could not be built.
    #[error(transparent)]
    Layout(#[from] LayoutError),
    /// The model writes or reads another layout than the contracts declare.
    #[error("the {topic} contract disagrees with the model: {detail}")]
    Contract {
        /// The topic.
        topic: &'static str,
        /// What differs.
        detail: String,
    },
    /// The weights do not fit the stage.
    #[error(transparent)]
    Weights(#[from] crate::weights::WeightsError),
    /// The camera rig could not be built.
    #[error(transparent)]
    Rig(#[from] aligndrive_camera::RigError),
    /// The camera preprocessing could not be set up.
    #[error(transparent)]
    Preprocess(#[from] aligndrive_camera::PreprocessError),
    /// The network-input projection could not be computed.
    #[error(transparent)]
    Transform(#[from] aligndrive_camera::transform::TransformError),
    /// A model part refused the configuration's sizes.
    #[error("model: {0}")]
    Model(String),
}

/// The floats of tensor `name` in a payload of `layout` (the loop checked the length).
pub(crate) fn tensor<'a>(
    layout: &TensorLayout,
    data: &'a [f32],
    name: &str,
) -> Result<&'a [f32], StageError> {
    layout
        .tensor(data, name)
        .map_err(|e| StageError(e.to_string()))
}

/// Turns any error into the loop's [`StageError`] (the output is sent marked invalid).
pub(crate) fn stage_err(e: impl std::fmt::Display) -> StageError {
    StageError(e.to_string())
}

/// A neutral payload of `layout` for warm-up: zeros (black frames), with the camera rig's
/// projections (native in a frame, network-input in the features), an identity-heading pose
/// the configured command and straight-ahead target points where the layout has them (allocated once, at start-up).
pub(crate) fn neutral_payload(
    cfg: &aligndrive_config::Config,
    layout: &TensorLayout,
) -> Result<Vec<f32>, BuildError> {
    use aligndrive_contracts::layout::{features as f, frame};
    use aligndrive_contracts::messages::VehicleState;
    let mut v = vec![0.0f32; layout.len()];
    let native = aligndrive_camera::CameraRig::from_config(cfg)?.projections();
    let mut network = vec![0.0f32; native.len()];
    aligndrive_camera::ImageTransform::from_config(&cfg.input).apply(&native, &mut network)?;
    let pose = aligndrive_runtime::scene::lidar2global(&VehicleState::default());
    let command = [cfg.runtime.sensor.command as f32];
    // Straight ahead, at the official route planners' near and far distances.
    let (near, far) = ([0.0f32, 4.0], [0.0f32, 7.5]);
    let fills: [(&str, &[f32]); 10] = [
        (frame::PROJECTION, &native),
        (frame::LIDAR2GLOBAL, &pose),
        (frame::NAV_COMMAND, &command),
        (frame::NAV_TP_NEAR, &near),
        (frame::NAV_TP_FAR, &far),
        (f::PROJECTION, &network),
        (f::LIDAR2GLOBAL, &pose),
        (f::NAV_COMMAND, &command),
        (f::NAV_TP_NEAR, &near),
        (f::NAV_TP_FAR, &far),
    ];
    for (name, src) in fills {
        if let Ok(t) = layout.tensor_mut(&mut v, name)
            && t.len() == src.len()
        {
            t.copy_from_slice(src);
        }
    }
    Ok(v)
}
