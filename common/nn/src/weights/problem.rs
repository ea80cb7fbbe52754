//! What can go wrong while reading, validating or writing weights, and the success report.

use std::fmt;
use std::path::PathBuf;

use safetensors::tensor::SafeTensorError;

/// Hint appended to validation failures.
const REGEN_HINT: &str = "fix: export a checkpoint matching this model/config, or regenerate one with \
`aligndrive gen-weights --config <model.toml> --out <file.safetensors>`";

/// One problem found while resolving a model's tensors.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum LoadProblem {
    /// The model requested a tensor the checkpoint lacks.
    Missing {
        /// Full dotted name.
        name: String,
        /// Shape the model expects.
        expected: Vec<usize>,
    },
    /// The checkpoint tensor has a different shape.
    ShapeMismatch {
        /// Full dotted name.
        name: String,
        /// Shape the model expects.
        expected: Vec<usize>,
        /// Shape found in the checkpoint.
        actual: Vec<usize>,
    },
    /// The checkpoint tensor is not a float dtype (f16, bf16, f32, f64).
    NotFloat {
        /// Full dotted name.
        name: String,
        /// Dtype found, as safetensors names it.
        dtype: String,
    },
    /// The tensor holds NaN or infinite values.
    NonFinite {
        /// Full dotted name.
        name: String,
        /// Number of non-finite values.
        count: usize,
        /// Total number of values.
        numel: usize,
    },
    /// The checkpoint holds a tensor the model never requested.
    Unexpected {
        /// Full dotted name.
        name: String,
        /// Its shape.
        shape: Vec<usize>,
    },
    /// The same name was requested twice with different shapes (a model-code bug).
    ConflictingRequest {
        /// Full dotted name.
        name: String,
        /// Shape of the first request.
        first: Vec<usize>,
        /// Shape of the later request.
        second: Vec<usize>,
    },
    /// `Init::Values` had the wrong length (a model-code bug).
    BadInit {
        /// Full dotted name.
        name: String,
        /// Explanation.
        reason: String,
    },
}

impl fmt::Display for LoadProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Missing { name, expected } => {
                write!(f, "missing tensor `{name}` (expected shape {expected:?})")
            }
            Self::ShapeMismatch {
                name,
                expected,
                actual,
            } => write!(
                f,
                "tensor `{name}` has shape {actual:?}, the model expects {expected:?} \
                 (checkpoint built for another config?)"
            ),
            Self::NotFloat { name, dtype } => {
                write!(
                    f,
                    "tensor `{name}` has dtype {dtype}, expected f16/bf16/f32/f64"
                )
            }
            Self::NonFinite { name, count, numel } => {
                write!(
                    f,
                    "tensor `{name}` has {count} non-finite values out of {numel}"
                )
            }
            Self::Unexpected { name, shape } => write!(
                f,
                "unexpected tensor `{name}` {shape:?} not used by the model \
                 (pass allow_unexpected to ignore)"
            ),
            Self::ConflictingRequest {
                name,
                first,
                second,
            } => write!(
                f,
                "tensor `{name}` requested with shape {first:?} and again with {second:?} (model bug)"
            ),
            Self::BadInit { name, reason } => {
                write!(f, "bad init for `{name}`: {reason} (model bug)")
            }
        }
    }
}

/// Errors from reading, validating or writing checkpoints.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CheckpointError {
    /// The file could not be opened, mapped or written.
    #[error("cannot access checkpoint `{}`: {source} (check the path and permissions)", path.display())]
    Io {
        /// File concerned.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not a valid safetensors file (truncated, corrupt or absurd header).
    #[error(
        "`{}` is not a valid safetensors file: {source} (truncated or corrupt; re-export it or \
         regenerate with `aligndrive gen-weights --config <model.toml> --out <file>`)",
        path.display()
    )]
    Format {
        /// File concerned (`<memory>` for in-memory buffers).
        path: PathBuf,
        /// Error reported by the safetensors crate.
        #[source]
        source: SafeTensorError,
    },
    /// An in-memory tensor given to [`Checkpoint::from_tensors`] is inconsistent.
    #[error("invalid in-memory tensor `{name}`: {reason}")]
    InvalidTensor {
        /// Tensor name.
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// Writing a safetensors file failed.
    #[error("cannot write safetensors file `{}`: {source}", path.display())]
    Write {
        /// Target file.
        path: PathBuf,
        /// Error reported by the safetensors crate.
        #[source]
        source: SafeTensorError,
    },
    /// The checkpoint does not match the model; every problem is listed.
    #[error("{}", format_problems(source_desc, problems))]
    Validation {
        /// Where the weights came from.
        source_desc: String,
        /// Every problem found, in request order (unexpected tensors last, sorted).
        problems: Vec<LoadProblem>,
    },
}

fn format_problems(source_desc: &str, problems: &[LoadProblem]) -> String {
    let mut s = format!(
        "weights from {source_desc} do not match the model: {} problem(s)\n",
        problems.len()
    );
    for p in problems {
        s.push_str("  - ");
        s.push_str(&p.to_string());
        s.push('\n');
    }
    s.push_str(REGEN_HINT);
    s
}

/// Summary of a successful load.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LoadReport {
    /// Distinct tensors resolved.
    pub tensors: usize,
    /// Total number of scalar parameters resolved.
    pub parameters: usize,
    /// Checkpoint tensors never requested (only non-empty when `allow_unexpected` was set).
    pub unexpected: Vec<String>,
    /// `true` for the generator backend.
    pub generated: bool,
}
