//! `[telemetry]`: logging, span recording and online statistics of every process.
//!
//! The filters' syntax is checked by `aligndrive-telemetry` when the subscriber is installed;
//! this module checks ranges so a bad file fails at load time with its key and line.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Largest span buffer (records) a process may ask for (~64 B each).
pub const MAX_SPAN_CAPACITY: usize = 1 << 24;
/// Largest statistics window (frames).
pub const MAX_STATS_WINDOW: usize = 1 << 16;

/// Telemetry settings of one process (`[telemetry]` in the configuration file).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TelemetryConfig {
    /// Log filter of the `fmt` layer (EnvFilter syntax); `RUST_LOG`, when set, wins.
    pub log_filter: String,
    /// Record spans into the preallocated buffer.
    pub record_spans: bool,
    /// Which spans to record: comma-separated `target=level` directives (no span or field
    /// directives); `aligndrive=trace` records every span of our crates (their targets start
    /// with `aligndrive`) and nothing of the dependencies.
    pub span_filter: String,
    /// Capacity of the span buffer (records); spans beyond it are counted and dropped.
    pub span_capacity: usize,
    /// Frames in the sliding window of the online statistics.
    pub stats_window: usize,
    /// Where processes dump their spans at exit (`<trace_dir>/<process>.spans.jsonl`); none:
    /// no dump.
    pub trace_dir: Option<PathBuf>,
}

impl Default for TelemetryConfig {
    fn default() -> Self {
        Self {
            log_filter: "info".into(),
            record_spans: false,
            span_filter: "aligndrive=trace".into(),
            span_capacity: 1 << 17,
            stats_window: 512,
            trace_dir: None,
        }
    }
}

impl TelemetryConfig {
    pub(crate) fn validate(&self, p: &mut Vec<(String, String)>) {
        if self.span_capacity == 0 || self.span_capacity > MAX_SPAN_CAPACITY {
            p.push((
                "telemetry.span_capacity".into(),
                format!(
                    "must lie in 1..={MAX_SPAN_CAPACITY}, got {}",
                    self.span_capacity
                ),
            ));
        }
        if self.stats_window == 0 || self.stats_window > MAX_STATS_WINDOW {
            p.push((
                "telemetry.stats_window".into(),
                format!(
                    "must lie in 1..={MAX_STATS_WINDOW}, got {}",
                    self.stats_window
                ),
            ));
        }
    }
}
