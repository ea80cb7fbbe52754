//! `[telemetry]` configuration.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::TelemetryError;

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
    /// Checks ranges and that both filters parse.
    pub fn validate(&self) -> Result<(), TelemetryError> {
        if self.span_capacity == 0 || self.span_capacity > MAX_SPAN_CAPACITY {
            return Err(TelemetryError::Config(format!(
                "span_capacity {} not in 1..={MAX_SPAN_CAPACITY}",
                self.span_capacity
            )));
        }
        if self.stats_window == 0 || self.stats_window > MAX_STATS_WINDOW {
            return Err(TelemetryError::Config(format!(
                "stats_window {} not in 1..={MAX_STATS_WINDOW}",
                self.stats_window
            )));
        }
        crate::subscriber::parse_filter("log", &self.log_filter)?;
        crate::subscriber::parse_span_filter(&self.span_filter)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_values_do_not() {
        TelemetryConfig::default().validate().unwrap();
        let bad = TelemetryConfig {
            span_capacity: 0,
            ..Default::default()
        };
        assert!(matches!(bad.validate(), Err(TelemetryError::Config(_))));
        let bad = TelemetryConfig {
            log_filter: "a=notalevel".into(),
            ..Default::default()
        };
        assert!(matches!(
            bad.validate(),
            Err(TelemetryError::Filter { which: "log", .. })
        ));
        let bad = TelemetryConfig {
            span_filter: "aligndrive=loud".into(),
            ..Default::default()
        };
        assert!(matches!(
            bad.validate(),
            Err(TelemetryError::Filter { which: "span", .. })
        ));
    }

    #[test]
    fn missing_fields_default_and_unknown_fields_fail() {
        let c: TelemetryConfig =
            serde_json::from_str(r#"{"record_spans": true, "trace_dir": "/tmp/t"}"#).unwrap();
        assert!(c.record_spans);
        assert_eq!(c.span_capacity, TelemetryConfig::default().span_capacity);
        assert!(serde_json::from_str::<TelemetryConfig>(r#"{"recrd_spans": true}"#).is_err());
    }
}
