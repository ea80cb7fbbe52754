//! The AlignDrive inference graph (arXiv 2601.01762), one module per paper concept.
//!
//! `perception`: ResNet + FPN, agent and map decoders with the temporal instance bank, motion.
//! `drive_path`: the official drive-path predictor (`head.motion_plan_head`) and the plan side of
//! the query fusion, with its plan history.
//! `longitudinal`: the official longitudinal head (`head.longitudinal_head`).
//! `selection`: the official rule-based post-process that picks the trajectory (fast collision mode).
//! `graph`: the one loader of every weighted part from one checkpoint root.
//! `layout`: named tensors packed in one flat buffer (every stage's output block).
//! `control`: the official agent's `control_2m5hz` PID, its stuck/creep logic and navigation inputs.
//! Every block is built from a weight-path prefix (`Vb::pp`) and never touches IPC.
#![deny(missing_docs)]

pub mod control;
pub mod drive_path;
pub mod graph;
pub mod layout;
pub mod longitudinal;
pub mod perception;
pub mod selection;

/// `[model].precision` as the kernels' [`aligndrive_nn::Precision`], resolved for this CPU
/// (`bf16` falls back to fp32, with one warning, where no bf16 kernel exists).
pub(crate) fn precision(model: &aligndrive_config::ModelConfig) -> aligndrive_nn::Precision {
    aligndrive_nn::precision::resolve(match model.precision {
        aligndrive_config::Precision::Fp32 => aligndrive_nn::Precision::Fp32,
        aligndrive_config::Precision::Bf16 => aligndrive_nn::Precision::Bf16,
    })
}
