//! The crate's error type.

use std::path::PathBuf;

/// What can go wrong while configuring telemetry or reading and writing trace files.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TelemetryError {
    /// A filter directive (log or span filter) does not parse.
    #[error("invalid {which} filter {directive:?}: {source}")]
    Filter {
        /// Which filter (`log`, `span`).
        which: &'static str,
        /// The directive as given.
        directive: String,
        /// The parser's complaint.
        #[source]
        source: tracing_subscriber::filter::ParseError,
    },
    /// A configuration value is out of range.
    #[error("invalid telemetry configuration: {0}")]
    Config(String),
    /// A global subscriber was installed already.
    #[error("a tracing subscriber is already installed in this process")]
    AlreadyInitialized,
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A span dump does not parse.
    #[error("{path}:{line}: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// Line number (1-based).
        line: usize,
        /// The JSON error.
        #[source]
        source: serde_json::Error,
    },
    /// A span dump has no header line or a malformed one.
    #[error("{path}: {reason}")]
    BadDump {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

impl TelemetryError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
}
