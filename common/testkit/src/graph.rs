//! The whole graph from one weight source, with the source and its load report (for the
//! generator example and the parity tools).

use std::path::Path;

use aligndrive_config::Config;
use aligndrive_model::drive_path::DrivePath;
use aligndrive_model::longitudinal::LongitudinalHead;
use aligndrive_model::perception::Perception;
use aligndrive_nn::{LoadReport, WeightSource};

/// The whole graph built against one weight source (selection and control have no weights).
pub struct Graph {
    /// The perception part.
    pub perception: Perception,
    /// The drive-path part.
    pub drive_path: DrivePath,
    /// The longitudinal head.
    pub longitudinal: LongitudinalHead,
    /// The source it was built from (for `gen_weights`: the generated checkpoint).
    pub source: WeightSource,
    /// What the strict finish resolved (tensors, values).
    pub report: LoadReport,
}

/// Builds every part ([`aligndrive_model::graph::Graph::load`]) from ONE root of `weights` or,
/// when `None`, of `WeightSource::generator(seed)` (the one checkpoint generator), then finishes
/// strictly: every tensor of the file must be used, unless `[weights].allow_unexpected`.
pub fn load_graph(cfg: &Config, weights: Option<&Path>) -> Result<Graph, String> {
    let source = match weights {
        Some(p) => WeightSource::from_file(p).map_err(|e| e.to_string())?,
        None => WeightSource::generator(cfg.weights.seed),
    };
    let g = aligndrive_model::graph::Graph::load(&source.root(), cfg).map_err(|e| e.to_string())?;
    let report = source
        .finish(cfg.weights.allow_unexpected)
        .map_err(|e| e.to_string())?;
    Ok(Graph {
        perception: g.perception,
        drive_path: g.drive_path,
        longitudinal: g.longitudinal,
        source,
        report,
    })
}
