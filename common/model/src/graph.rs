//! The one checkpoint loader of the whole graph: every part that holds weights is built from ONE
//! root of one weight source under its official prefix (CONTRACT.md "Weights"), so one file — the
//! released checkpoint converted, or `WeightSource::generator(seed)` — feeds them all, and the
//! generated checkpoint (`examples/gen_weights.rs`) is exactly the official tensor set.
//! Selection and control hold no weights.

use aligndrive_config::Config;
use aligndrive_nn::Vb;

use crate::drive_path::{DrivePath, DrivePathShape};
use crate::longitudinal::{LongitudinalDims, LongitudinalError, LongitudinalHead};
use crate::perception::{Perception, PerceptionError};

/// Every weighted part of the graph, built against one weight source.
pub struct Graph {
    /// `img_backbone.*`, `img_neck.*`, `head.det_head.*`, `head.map_head.*` and the fusion's
    /// `agent_cross_map` (+ norm).
    pub perception: Perception,
    /// `head.motion_plan_head.*` and the plan ops of `head.fusion_model.*`.
    pub drive_path: DrivePath,
    /// `head.longitudinal_head.*`.
    pub longitudinal: LongitudinalHead,
}

/// A part of the graph refused its configuration.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum GraphError {
    /// The perception part.
    #[error("perception: {0}")]
    Perception(#[from] PerceptionError),
    /// The longitudinal head.
    #[error("longitudinal head: {0}")]
    Longitudinal(#[from] LongitudinalError),
}

impl Graph {
    /// Requests every tensor of every part from the checkpoint root `root` (the caller then
    /// finishes the weight source, strictly: missing, mis-shaped and unused tensors are named
    /// there).
    pub fn load(root: &Vb, cfg: &Config) -> Result<Self, GraphError> {
        let perception = Perception::load(root, &cfg.model)?;
        let drive_path = DrivePath::load(root, &DrivePathShape::new(&cfg.model, &cfg.drive_path));
        let longitudinal = LongitudinalHead::load(
            root,
            &cfg.longitudinal,
            LongitudinalDims::from_config(&cfg.model),
        )?;
        Ok(Self {
            perception,
            drive_path,
            longitudinal,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_config::TINY_TOML;
    use aligndrive_nn::WeightSource;

    #[test]
    fn every_generated_tensor_is_requested_by_exactly_the_graph() {
        let cfg = Config::from_toml_str(TINY_TOML, "tiny").expect("tiny");
        let src = WeightSource::generator(cfg.weights.seed);
        Graph::load(&src.root(), &cfg).expect("load");
        let report = src.finish(false).expect("strict");
        assert!(report.tensors > 0 && report.parameters > report.tensors);
        // Each part alone requests a strict subset of the whole graph's tensors.
        let part = WeightSource::generator(cfg.weights.seed);
        Perception::load(&part.root(), &cfg.model).expect("perception");
        let alone = part.finish(false).expect("perception alone");
        assert!(alone.tensors < report.tensors);
    }
}
