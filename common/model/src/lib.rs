//! The AlignDrive inference graph (arXiv 2601.01762), one module per paper concept.
//!
//! `perception`: ResNet + FPN, agent and map decoders with the temporal instance bank, motion.
//! `selection`: the official rule-based choice of the longitudinal candidate (and the graph's
//! rectangle geometry). `control`: the official agent's PID, creep state and navigation.
//! Every block is built from a weight-path prefix (`Vb::pp`) and never touches IPC.
#![deny(missing_docs)]

pub mod control;
pub mod perception;
pub mod selection;
