//! `[telemetry]` configuration: the struct lives in `aligndrive-config` (so the one file holds
//! it); this module adds the checks that need the subscriber's filter parser.

pub use aligndrive_config::TelemetryConfig;
pub use aligndrive_config::telemetry::{MAX_SPAN_CAPACITY, MAX_STATS_WINDOW};

use crate::TelemetryError;

/// Checks ranges and that both filters parse.
pub fn validate(cfg: &TelemetryConfig) -> Result<(), TelemetryError> {
    if cfg.span_capacity == 0 || cfg.span_capacity > MAX_SPAN_CAPACITY {
        return Err(TelemetryError::Config(format!(
            "span_capacity {} not in 1..={MAX_SPAN_CAPACITY}",
            cfg.span_capacity
        )));
    }
    if cfg.stats_window == 0 || cfg.stats_window > MAX_STATS_WINDOW {
        return Err(TelemetryError::Config(format!(
            "stats_window {} not in 1..={MAX_STATS_WINDOW}",
            cfg.stats_window
        )));
    }
    crate::subscriber::parse_filter("log", &cfg.log_filter)?;
    crate::subscriber::parse_span_filter(&cfg.span_filter)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_values_do_not() {
        validate(&TelemetryConfig::default()).unwrap();
        let bad = TelemetryConfig {
            span_capacity: 0,
            ..Default::default()
        };
        assert!(matches!(validate(&bad), Err(TelemetryError::Config(_))));
        let bad = TelemetryConfig {
            log_filter: "a=notalevel".into(),
            ..Default::default()
        };
        assert!(matches!(
            validate(&bad),
            Err(TelemetryError::Filter { which: "log", .. })
        ));
        let bad = TelemetryConfig {
            span_filter: "aligndrive=loud".into(),
            ..Default::default()
        };
        assert!(matches!(
            validate(&bad),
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
