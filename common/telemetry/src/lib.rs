//! Latency tracing for AlignDrive-RT: one timeline per frame, across processes, live and after
//! the fact.
//!
//! * [`init_subscriber`] installs a process's `tracing` subscriber: a `fmt` layer filtered by
//!   `RUST_LOG` (or [`TelemetryConfig::log_filter`]) and, optionally, a [`SpanRecorderLayer`]
//!   that records every span into a preallocated buffer (no allocation per span once warm).
//!   The returned [`TelemetryGuard`] dumps the spans to `<trace_dir>/<process>.spans.jsonl`.
//! * [`FrameRecord`] rebuilds a frame's path from the per-stage stamps of the message headers;
//!   [`FrameRecord::breakdown`] splits it into queueing, compute and transport per stage.
//! * [`StatsWindow`] keeps p50/p99/max per stage over a sliding window without allocating and
//!   produces a `#[repr(C)]` [`StatsTable`] that can be published on a topic.
//! * [`render_table`] and [`render_top`] print the end-of-run table and the live view.
//! * [`write_chrome_trace`] writes a Chrome trace-event JSON file that Perfetto loads: one
//!   process per pipeline stage, one slice per stage per frame, in-process spans nested inside,
//!   flows linking each frame across processes.
//! * [`heap`]: the counting global allocator every process installs (its count goes into the
//!   health report).
//!
//! Every timestamp is CLOCK_MONOTONIC in nanoseconds ([`monotonic_ns`]), the time base of the
//! header stamps, so spans and stamps of all processes on one machine share one time axis.
#![deny(missing_docs)]

mod chrome;
mod clock;
mod config;
mod error;
pub mod heap;
#[cfg(feature = "perfetto")]
pub mod perfetto;
mod record;
mod render;
mod stats;
mod subscriber;

pub use chrome::{TraceSummary, write_chrome_trace, write_chrome_trace_to};
pub use clock::monotonic_ns;
pub use config::TelemetryConfig;
pub use error::TelemetryError;
pub use record::{FrameBreakdown, FrameRecord, StageBreakdown};
pub use render::{render_table, render_top, stats_json};
pub use stats::{Metric, StageStats, StatsTable, StatsWindow, nearest_rank};
pub use subscriber::{
    ProcessSpans, SpanEvent, SpanRecord, SpanRecorder, SpanRecorderLayer, TelemetryGuard,
    init_subscriber, read_spans, read_trace_dir, spans_file_name,
};
