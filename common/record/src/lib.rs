//! Record, replay and look: every topic of a running pipeline into MCAP ([`recorder`]),
//! the files read back ([`reader`]), a replayed stage's outputs compared with the recorded
//! ones ([`compare`]), the contract schemas the channels carry ([`schema`]), the scene of
//! each plan ([`scene`]: Foxglove's SceneUpdate) and its bird's-eye picture ([`bev`]).
//!
//! The recorder subscribes like any consumer and never slows a stage: samples are copied into
//! a bounded queue ([`queue`]) and written by a thread of their own ([`writer`]); a slow disk
//! drops recorded samples and counts them.
#![deny(missing_docs)]

pub mod bev;
pub mod compare;
pub mod queue;
pub mod reader;
pub mod recorder;
pub mod scene;
pub mod schema;
pub mod writer;

pub use compare::{Comparison, TensorDiff, Tolerance};
pub use reader::{RecordedMessage, Recording};
pub use recorder::{RecordOptions, RecordSummary, record};
pub use writer::LimitAction;

/// Names of the metadata records every file holds.
pub mod metadata {
    /// The configuration the pipeline ran with: `toml`, `path`, `part`.
    pub const CONFIG: &str = "aligndrive.config";
    /// The recorder's counters at the file's close, per topic, plus `part` and `complete`.
    pub const COUNTS: &str = "aligndrive.counts";
}

/// Why recording, reading or comparing failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecordError {
    /// A file could not be written or read.
    #[error("{}: {detail}", path.display())]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// What failed.
        detail: String,
    },
    /// A topic's layout could not be built from the configuration.
    #[error("layout of {topic}: {detail}")]
    Layout {
        /// The topic.
        topic: &'static str,
        /// Why.
        detail: String,
    },
    /// The topic has no recorded form.
    #[error("topic {0} is not recorded (the recorder writes the data topics)")]
    NotRecordable(&'static str),
    /// Subscribing or receiving failed.
    #[error("iceoryx2: {0}")]
    Ipc(String),
    /// The size limit cannot be kept.
    #[error("size limit: {0}")]
    Limit(String),
    /// A picture could not be rendered.
    #[error("rendering: {0}")]
    Render(String),
    /// The file is not a recording this build can read.
    #[error("{}: {detail}", path.display())]
    Format {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong, and what to do.
        detail: String,
    },
}
