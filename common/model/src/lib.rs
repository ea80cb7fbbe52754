//! The AlignDrive inference graph (arXiv 2601.01762), one module per paper concept.
//!
//! `perception`: ResNet + FPN, agent and map decoders with the temporal instance bank, motion.
//! `planning`: drive-path predictor, agent re-encode, longitudinal module, selection, PID.
//! Every block is built from a weight-path prefix (`Vb::pp`) and never touches IPC.
#![deny(missing_docs)]

pub mod control;
pub mod perception;
pub mod planning;
pub mod selection;
