//! One error enum per operation: configuration, one frame, a whole file run, scenario parsing.

use std::path::PathBuf;

/// A bad augmentation configuration.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The TOML text did not parse (the message names the key and line).
    #[error("augmentation config: {0}")]
    Toml(#[from] toml::de::Error),
    /// A field broke a rule.
    #[error("augmentation config: `{field}` = {value} is invalid: {fix}")]
    Invalid {
        /// The offending field.
        field: &'static str,
        /// Its value, as written.
        value: String,
        /// What the value must be.
        fix: &'static str,
    },
    /// An unknown algorithm name.
    #[error(
        "unknown augmentation algorithm `{0}`: use `official` (the released code's, default) or `paper` (Algorithms 1 and 2)"
    )]
    UnknownAlgorithm(String),
    /// An unknown preset name.
    #[error("unknown augmentation preset `{0}`: use `nuscenes` or `b2d` (alias `bench2drive`)")]
    UnknownPreset(String),
}

/// A ground-truth frame that cannot be augmented as given.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum FrameError {
    /// A sequence has the wrong length.
    #[error("`{what}` has {found} entries but {expected} are needed ({fix})")]
    Length {
        /// Which sequence.
        what: &'static str,
        /// Required length.
        expected: usize,
        /// Actual length.
        found: usize,
        /// How to fix it.
        fix: &'static str,
    },
    /// A NaN or infinity.
    #[error("`{what}` holds a non-finite value at index {index}; clean the ground truth first")]
    NonFinite {
        /// Which field.
        what: &'static str,
        /// Flat index of the first bad value.
        index: usize,
    },
    /// The configuration is invalid (the message names the field).
    #[error("{0}")]
    InvalidConfig(String),
    /// The ego drives backwards along its path.
    #[error(
        "`ego_disp[{step}]` = {value} m is negative; longitudinal displacements along the drive \
         path must be >= 0 (small noise above -0.05 m is tolerated)"
    )]
    NegativeDisplacement {
        /// The step.
        step: usize,
        /// The value.
        value: f32,
    },
}

/// Why [`crate::run_augment`] failed. File problems name the file and the tensor.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AugmentError {
    /// The configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The input file could not be read.
    #[error("cannot read ground-truth frames `{path}`: {source}")]
    Read {
        /// The input file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The input is not a safetensors file.
    #[error(
        "`{path}` is not a valid safetensors file ({source}); write it with `safetensors.save_file`"
    )]
    Parse {
        /// The input file.
        path: PathBuf,
        /// The cause.
        source: safetensors::SafeTensorError,
    },
    /// A required tensor is absent.
    #[error(
        "`{path}` has no tensor `{name}`; the layout is documented in docs/augmentation.md ({expected})"
    )]
    MissingTensor {
        /// The input file.
        path: PathBuf,
        /// The tensor's name.
        name: &'static str,
        /// Its expected shape and dtype.
        expected: &'static str,
    },
    /// A tensor has the wrong dtype.
    #[error(
        "tensor `{name}` in `{path}` is {found}, expected {expected}; convert it before augmenting"
    )]
    Dtype {
        /// The input file.
        path: PathBuf,
        /// The tensor's name.
        name: &'static str,
        /// The expected dtype(s).
        expected: &'static str,
        /// The dtype found.
        found: String,
    },
    /// A tensor has the wrong shape.
    #[error("tensor `{name}` in `{path}` has shape {found:?}, expected {expected}")]
    Shape {
        /// The input file.
        path: PathBuf,
        /// The tensor's name.
        name: &'static str,
        /// The expected shape, with named dimensions.
        expected: String,
        /// The shape found.
        found: Vec<usize>,
    },
    /// The file's horizon disagrees with the configuration.
    #[error(
        "`{path}` has {file_steps} future steps per frame but the config asks for {config_steps} \
         (horizon_s / step_s); set horizon_s = {file_steps} * step_s or export {config_steps} steps"
    )]
    Horizon {
        /// The input file.
        path: PathBuf,
        /// Steps in the file (`ego_disp` dim 1).
        file_steps: usize,
        /// Steps from the configuration.
        config_steps: usize,
    },
    /// The input was already augmented.
    #[error(
        "`{path}` already holds `aug_status`: augment the ground-truth file, not an augmented one"
    )]
    AlreadyAugmented {
        /// The input file.
        path: PathBuf,
    },
    /// One frame is inconsistent.
    #[error("frame {frame} (row {row}) of `{path}`: {source}")]
    Frame {
        /// The input file.
        path: PathBuf,
        /// Row in the file.
        row: usize,
        /// The frame id (`frame_id`, or the row).
        frame: u64,
        /// What is wrong.
        source: FrameError,
    },
    /// The output could not be encoded.
    #[error("cannot encode augmented frames for `{path}`: {source}")]
    Encode {
        /// The output file.
        path: PathBuf,
        /// The cause.
        source: EncodeError,
    },
    /// The output or a figure could not be written.
    #[error("cannot write `{path}`: {source}; check the directory exists and is writable")]
    Write {
        /// The file or directory.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// Frames that cannot be written as one safetensors file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EncodeError {
    /// Frames of one file must share the step count T and the agent count A.
    #[error(
        "frame row {row} has T={steps}, A={agents} but row 0 has T={expected_steps}, \
         A={expected_agents}; pad agents with invalid slots and export one horizon per file"
    )]
    Ragged {
        /// The offending row.
        row: usize,
        /// Its steps.
        steps: usize,
        /// Its agent slots.
        agents: usize,
        /// Steps of row 0.
        expected_steps: usize,
        /// Agent slots of row 0.
        expected_agents: usize,
    },
    /// The safetensors encoder failed.
    #[error(transparent)]
    Safetensors(#[from] safetensors::SafeTensorError),
}

/// A scenario string that does not follow the grammar (see [`crate::scenario::GRAMMAR`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("bad scenario `{input}`: {reason}\n{grammar}", grammar = crate::scenario::GRAMMAR)]
pub struct ScenarioParseError {
    /// The whole string.
    pub input: String,
    /// What is wrong with it.
    pub reason: String,
}
