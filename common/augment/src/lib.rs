//! Planning-oriented data augmentation of AlignDrive: insert a virtual agent into a training
//! frame and relabel the ego's longitudinal target so that it yields to it. Two algorithms
//! ([`Algorithm`], `algorithm = "official" | "paper"`):
//!
//! - [`official`] (default): the released code's augmentation (`generate_fake_bbox` in
//!   `projects_sp/mmdet3d_plugin/datasets/utils.py`): a virtual car in one of three geometries,
//!   corner distances, a safe travel distance and the defensive 5 Hz target.
//! - the paper's Algorithms 1 and 2 (§3.3 and appendix): [`insertion`] and [`relabel`].
//!
//! - [`config`]: [`AugmentConfig`] with the algorithm switch, the `[official]` table
//!   ([`OfficialConfig`]) and the paper's nuScenes and Bench2Drive presets.
//! - [`insertion`]: Algorithm 1 (role, start, waypoint, arrival time, constant-velocity motion,
//!   lowest-confidence replacement).
//! - [`relabel`]: Algorithm 2 (last safe step, uniform β) and our per-step safety refinement.
//! - [`augment_frame`]: one frame through both; [`run_augment`]: a whole safetensors file
//!   ([`io`] documents the layout), with optional SVG figures ([`figure`]).
//! - [`scenario`]: run-time injection of a virtual agent from a `KIND@key=value` string.
//! - [`synth`]: a seeded generator of synthetic ground-truth frames.
//!
//! Everything is seeded: frame `i` draws from ChaCha8(`seed`) on stream `frame_id`, so results
//! never depend on the order in which frames are processed. See docs/augmentation.md.
#![deny(missing_docs)]

pub mod augment;
pub mod config;
pub mod error;
pub mod figure;
pub mod frame;
pub mod geometry;
pub mod insertion;
pub mod io;
pub mod official;
pub mod relabel;
pub mod scenario;
pub mod synth;

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};

use tracing::{debug, info_span};

pub use augment::{
    AugmentedFrame, Insertion, OfficialInsertion, Outcome, RelabelKind, augment_frame,
};
pub use config::{AgentTiming, Algorithm, AugmentConfig, OfficialConfig, Preset};
pub use error::{AugmentError, ConfigError, EncodeError, FrameError, ScenarioParseError};
pub use frame::{Agent, GtFrame};
pub use geometry::{AgentBox, Plane, Vec2};
pub use insertion::{InsertedAgent, Role, StartKind};
pub use official::virtual_car::Geometry;
pub use scenario::{AgentTrack, InjectOutcome, Injection, ScenarioContext, ScenarioPlan};

/// Counts of what [`run_augment`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AugmentReport {
    /// Frames read.
    pub frames: usize,
    /// Frames skipped as stationary (travel below δ).
    pub stationary: usize,
    /// Eligible frames the α draw skipped.
    pub not_sampled: usize,
    /// Frames without an agent slot.
    pub no_slot: usize,
    /// Frames that took an agent.
    pub inserted: usize,
    /// Of those, threatening agents.
    pub threatening: usize,
    /// Insertions whose labels stayed unchanged.
    pub unchanged: usize,
    /// Insertions relabelled with the paper's β.
    pub paper_scaled: usize,
    /// Insertions relabelled with a refined, smaller β.
    pub refined: usize,
    /// Frames whose every draw was rejected (left unchanged).
    pub rejected: usize,
    /// Official: frames whose ego travels under `official.min_travel_m`.
    pub too_short: usize,
    /// Official: virtual cars inserted, by geometry (rear-side, close, far).
    pub official_cars: [usize; 3],
    /// Official: of those, targets that stop short (the rest keep the original).
    pub official_stopped: usize,
    /// SVG figures written.
    pub figures: usize,
    /// The output file.
    pub output: PathBuf,
}

impl AugmentReport {
    fn count(&mut self, outcome: &Outcome) {
        self.frames += 1;
        match outcome {
            Outcome::Stationary { .. } => self.stationary += 1,
            Outcome::NotSampled => self.not_sampled += 1,
            Outcome::NoSlot => self.no_slot += 1,
            Outcome::Rejected { .. } => self.rejected += 1,
            Outcome::TooShort { .. } => self.too_short += 1,
            Outcome::Official(o) => {
                self.official_cars[usize::from(o.plan.car.geometry.code() - 1)] += 1;
                self.official_stopped += usize::from(!o.plan.defensive.kept);
            }
            Outcome::Inserted(i) => {
                self.inserted += 1;
                self.threatening += usize::from(i.agent.plan.role == Role::Threatening);
                match i.relabel {
                    RelabelKind::Unchanged => self.unchanged += 1,
                    RelabelKind::PaperScale => self.paper_scaled += 1,
                    RelabelKind::Refined => self.refined += 1,
                }
            }
        }
    }
}

impl fmt::Display for AugmentReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let cars: usize = self.official_cars.iter().sum();
        if cars > 0 || self.too_short > 0 {
            let [rear, close, far] = self.official_cars;
            return write!(
                f,
                "{} frames -> {}: {cars} virtual cars (official; {rear} rear-side, {close} close, \
                 {far} far; {} stopped, {} kept), {} too short, {} not sampled, {} without a slot; \
                 {} figures",
                self.frames,
                self.output.display(),
                self.official_stopped,
                cars - self.official_stopped,
                self.too_short,
                self.not_sampled,
                self.no_slot,
                self.figures
            );
        }
        write!(
            f,
            "{} frames -> {}: {} inserted ({} threatening; labels: {} unchanged, {} paper β, \
             {} refined β), {} stationary, {} not sampled, {} without a slot, {} rejected; {} figures",
            self.frames,
            self.output.display(),
            self.inserted,
            self.threatening,
            self.unchanged,
            self.paper_scaled,
            self.refined,
            self.stationary,
            self.not_sampled,
            self.no_slot,
            self.rejected,
            self.figures
        )
    }
}

/// File name of frame `frame_id`'s figure inside the figures directory.
pub fn figure_name(frame_id: u64) -> String {
    format!("frame_{frame_id:06}.svg")
}

/// Augments every frame of `input` (layout in [`io`]) and writes `output` in the same layout
/// plus the `aug_*` record; with `figures`, also one SVG per frame there ([`figure_name`]).
///
/// The whole input is checked before anything is written, so a bad file leaves no output.
pub fn run_augment(
    input: &Path,
    output: &Path,
    figures: Option<&Path>,
    cfg: &AugmentConfig,
) -> Result<AugmentReport, AugmentError> {
    let _span = info_span!("augment", input = %input.display()).entered();
    cfg.validate()?;
    let file = io::read_frames(input)?;
    if !file.frames.is_empty() && file.steps != cfg.horizon_steps() {
        return Err(AugmentError::Horizon {
            path: input.to_path_buf(),
            file_steps: file.steps,
            config_steps: cfg.horizon_steps(),
        });
    }
    let augmented = file
        .frames
        .iter()
        .enumerate()
        .map(|(row, f)| {
            augment_frame(f, cfg).map_err(|source| AugmentError::Frame {
                path: input.to_path_buf(),
                row,
                frame: f.frame_id,
                source,
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut report = AugmentReport {
        output: output.to_path_buf(),
        ..AugmentReport::default()
    };
    for a in &augmented {
        report.count(&a.outcome);
    }
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), "aligndrive-augment/1".to_string());
    meta.insert(
        "augment_config".to_string(),
        toml::to_string(cfg).unwrap_or_default(),
    );
    let bytes = io::encode_augmented(&augmented, file.steps, &file.extras, Some(meta)).map_err(
        |source| AugmentError::Encode {
            path: output.to_path_buf(),
            source,
        },
    )?;
    std::fs::write(output, bytes).map_err(|source| AugmentError::Write {
        path: output.to_path_buf(),
        source,
    })?;
    if let Some(dir) = figures {
        std::fs::create_dir_all(dir).map_err(|source| AugmentError::Write {
            path: dir.to_path_buf(),
            source,
        })?;
        for (orig, aug) in file.frames.iter().zip(&augmented) {
            let path = dir.join(figure_name(orig.frame_id));
            std::fs::write(&path, figure::render_frame(orig, aug))
                .map_err(|source| AugmentError::Write { path, source })?;
            report.figures += 1;
        }
    }
    debug!(%report, "augmentation done");
    Ok(report)
}
