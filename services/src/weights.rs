//! Where the weights of a configuration come from, and the whole-graph checks.
//!
//! One checkpoint holds every stage under the official names of the released AlignDrive:
//! perception (`img_backbone.*`, `img_neck.*`, `head.det_head.*`, `head.map_head.*` and the
//! agent_cross_map ops of `head.fusion_model`), the drive path (`head.motion_plan_head.*` and
//! the plan ops of `head.fusion_model`) and the longitudinal head (`head.longitudinal_head.*`).
//! A stage process builds only its own modules against [`open`]'s source and calls
//! [`finish_stage`] (other stages' tensors are expected there); `gen-weights`,
//! `check-weights` and `convert` build the whole graph and validate strictly ([`build_all`]).

use std::path::{Path, PathBuf};

use aligndrive_config::Config;
use aligndrive_model::drive_path::{DrivePath, DrivePathShape};
use aligndrive_model::longitudinal::{LongitudinalDims, LongitudinalHead};
use aligndrive_model::perception::Perception;
use aligndrive_nn::{CheckpointError, LoadReport, WeightSource};

/// Why weights could not be opened, built or validated.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WeightsError {
    /// The checkpoint named by `[weights].path` could not be read.
    #[error("cannot open the checkpoint {}: {source}", path.display())]
    Open {
        /// The file.
        path: PathBuf,
        /// Why.
        source: CheckpointError,
    },
    /// The weights do not match the graph (every problem listed in one error).
    #[error(transparent)]
    Check(CheckpointError),
    /// A model part refused the configuration's sizes.
    #[error("model: {0}")]
    Model(String),
    /// The checkpoint could not be written.
    #[error(transparent)]
    Save(CheckpointError),
}

/// Where [`open`] takes the weights from, for messages.
pub fn describe(cfg: &Config) -> String {
    match &cfg.weights.path {
        Some(p) => format!("checkpoint {}", cfg.resolve(p).display()),
        None => format!("generator (seed {})", cfg.weights.seed),
    }
}

/// The weight source of a configuration: the `[weights].path` checkpoint (resolved against
/// the configuration file's directory) if set, else the deterministic generator seeded with
/// `[weights].seed`.
pub fn open(cfg: &Config) -> Result<WeightSource, WeightsError> {
    match &cfg.weights.path {
        Some(p) => {
            let path = cfg.resolve(p);
            WeightSource::from_file(&path).map_err(|source| WeightsError::Open { path, source })
        }
        None => Ok(WeightSource::generator(cfg.weights.seed)),
    }
}

/// Validates what one stage process built: every tensor it requested present, of the right
/// shape and finite. Tensors of the other stages are allowed (the checkpoint is shared).
pub fn finish_stage(src: &WeightSource) -> Result<LoadReport, WeightsError> {
    src.finish(true).map_err(WeightsError::Check)
}

/// Builds every part of the graph against `src` and validates strictly: every expected
/// tensor present, shapes, finite, and (unless `[weights].allow_unexpected`) nothing unused.
/// All problems come back in one error.
pub fn build_all(cfg: &Config, src: &WeightSource) -> Result<LoadReport, WeightsError> {
    let root = src.root();
    let perception = Perception::load(&root, &cfg.model).map(drop);
    let _drive_path = DrivePath::load(&root, &DrivePathShape::new(&cfg.model, &cfg.drive_path));
    let longitudinal = LongitudinalHead::load(
        &root,
        &cfg.longitudinal,
        LongitudinalDims::from_config(&cfg.model),
    )
    .map(drop);
    let report = src.finish(cfg.weights.allow_unexpected);
    // Report the weight problems first: they are the likelier cause of a size refusal.
    let report = report.map_err(WeightsError::Check)?;
    perception.map_err(|e| WeightsError::Model(e.to_string()))?;
    longitudinal.map_err(|e| WeightsError::Model(e.to_string()))?;
    Ok(report)
}

/// `gen-weights`: generates the whole graph from `[weights].seed` and writes the checkpoint.
pub fn generate(cfg: &Config, out: &Path) -> Result<LoadReport, WeightsError> {
    let src = WeightSource::generator(cfg.weights.seed);
    let report = build_all(cfg, &src)?;
    src.save_safetensors(out).map_err(WeightsError::Save)?;
    Ok(report)
}

/// `check-weights`: opens the configuration's weights and validates the whole graph.
pub fn check(cfg: &Config) -> Result<LoadReport, WeightsError> {
    build_all(cfg, &open(cfg)?)
}
