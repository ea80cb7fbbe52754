//! The four topic payloads the model stages read and write, laid out by the contracts of a
//! configuration, as zeroed buffers: what an in-process test of the stages passes where the
//! processes pass loaned samples.

use aligndrive_config::Config;
use aligndrive_contracts::{LayoutError, TensorLayout};

/// Layouts and buffers of the frame, features, paths and plan topics.
#[derive(Debug, Clone)]
pub struct Payloads {
    /// `sensor/frame`.
    pub lf: TensorLayout,
    /// `perception/features`.
    pub lx: TensorLayout,
    /// `drive_path/paths`.
    pub lp: TensorLayout,
    /// `longitudinal/plan`.
    pub lq: TensorLayout,
    /// A frame payload.
    pub fr: Vec<f32>,
    /// A features payload.
    pub fx: Vec<f32>,
    /// A paths payload.
    pub fp: Vec<f32>,
    /// A plan payload.
    pub fq: Vec<f32>,
}

impl Payloads {
    /// Zeroed payloads of `cfg`'s contracts.
    pub fn new(cfg: &Config) -> Result<Self, LayoutError> {
        let (lf, lx, lp, lq) = (
            TensorLayout::frame(cfg)?,
            TensorLayout::features(cfg)?,
            TensorLayout::paths(cfg)?,
            TensorLayout::plan(cfg)?,
        );
        Ok(Self {
            fr: vec![0.0; lf.len()],
            fx: vec![0.0; lx.len()],
            fp: vec![0.0; lp.len()],
            fq: vec![0.0; lq.len()],
            lf,
            lx,
            lp,
            lq,
        })
    }
}
