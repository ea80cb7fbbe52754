//! `init_subscriber` end to end: installs the global subscriber, records, dumps at finish.

use aligndrive_telemetry::{TelemetryConfig, TelemetryError, init_subscriber, read_spans};

#[test]
fn init_records_and_dumps_once() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = TelemetryConfig {
        record_spans: true,
        // This test binary's target is `init`.
        span_filter: "init=trace".into(),
        span_capacity: 64,
        trace_dir: Some(dir.path().to_owned()),
        ..TelemetryConfig::default()
    };
    let mut guard = init_subscriber(&cfg, "control").expect("first init");
    {
        let _s = tracing::info_span!("control").entered();
        let _p = tracing::trace_span!("pid", step = 3u64).entered();
    }
    assert!(matches!(
        init_subscriber(&cfg, "control"),
        Err(TelemetryError::AlreadyInitialized)
    ));
    let path = guard.finish().expect("dump").expect("a dump path");
    assert_eq!(guard.finish().expect("second finish"), None);
    let spans = read_spans(&path).expect("read back");
    let names: Vec<_> = spans.spans.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["pid", "control"]);
    assert_eq!(spans.spans[0].arg, Some(("step".into(), 3)));
    assert_eq!(spans.pid, std::process::id());
}
