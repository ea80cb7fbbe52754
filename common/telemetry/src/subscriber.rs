//! The process's `tracing` subscriber and the span recorder.
//!
//! [`init_subscriber`] installs a registry with two layers:
//!
//! * a `fmt` layer on stderr, filtered by `RUST_LOG` when set, else by
//!   [`TelemetryConfig::log_filter`];
//! * when [`TelemetryConfig::record_spans`] is on, a [`SpanRecorderLayer`] filtered by
//!   [`TelemetryConfig::span_filter`]. It stamps each span's enter and exit with
//!   CLOCK_MONOTONIC and writes one [`SpanRecord`] per enter/exit pair into a buffer allocated
//!   once: a slot is claimed with one atomic add and committed with one release store, so
//!   recording takes no lock and never allocates. When the buffer is full, further spans are
//!   counted as dropped.
//!
//! The parent of a span is the span entered on the same thread when it was entered (the
//! nesting a timeline shows). Each record may carry the first integer field of the span (e.g.
//! `layer = 3` of `trace_span!("decoder_layer", layer = 3)`), captured without allocating from
//! a small per-thread table filled when the span is created.
//!
//! The [`TelemetryGuard`] writes the spans to `<trace_dir>/<process>.spans.jsonl` (a header
//! line, then one [`SpanEvent`] per line) when finished or dropped; [`read_spans`] reads it
//! back for the launcher's merge.

use std::cell::{Cell, RefCell, UnsafeCell};
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};

use aligndrive_contracts::Stage;
use serde::{Deserialize, Serialize};
use tracing::Subscriber;
use tracing::field::{Field, Visit};
use tracing::span::{Attributes, Id};
use tracing_subscriber::EnvFilter;
use tracing_subscriber::filter::{FilterExt, Targets};
use tracing_subscriber::layer::{Context, Layer, SubscriberExt};
use tracing_subscriber::registry::LookupSpan;

use crate::{TelemetryConfig, TelemetryError, monotonic_ns};

/// Format tag of the first line of a span dump.
const DUMP_FORMAT: &str = "aligndrive-spans/1";
/// Deepest nesting tracked per thread; deeper spans are not recorded.
const MAX_DEPTH: usize = 64;
/// [`MAX_DEPTH`] for the exporter's ancestor walk.
pub(crate) const MAX_DEPTH_PUB: usize = MAX_DEPTH;
/// Spans per thread whose integer field is remembered between creation and entry.
const PENDING: usize = 8;

/// One recorded span (hot-path form: no owned data).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct SpanRecord {
    /// Id unique within the process (1-based, in order of entry).
    pub id: u64,
    /// Id of the span entered on the same thread when this one was entered (0: none).
    pub parent: u64,
    /// Span name.
    pub name: &'static str,
    /// Span target (module path).
    pub target: &'static str,
    /// Enter (CLOCK_MONOTONIC ns).
    pub start_ns: u64,
    /// Exit (CLOCK_MONOTONIC ns).
    pub end_ns: u64,
    /// OS thread id.
    pub tid: u32,
    /// Name of the first integer field ("" if none).
    pub arg_name: &'static str,
    /// Value of the first integer field.
    pub arg: i64,
}

struct Slot {
    ready: AtomicBool,
    rec: UnsafeCell<SpanRecord>,
}

/// The preallocated span buffer shared by the layer and the recorder handle.
struct SpanBuffer {
    slots: Box<[Slot]>,
    claimed: AtomicUsize,
    dropped: AtomicU64,
    next_id: AtomicU64,
}

// SAFETY: a slot's record is written only by the thread that claimed its index (each index is
// handed out once by `claimed.fetch_add`) and read only after its `ready` flag was set with
// release ordering, after which it is never written again.
unsafe impl Sync for SpanBuffer {}

impl SpanBuffer {
    fn new(capacity: usize) -> Self {
        Self {
            slots: (0..capacity)
                .map(|_| Slot {
                    ready: AtomicBool::new(false),
                    rec: UnsafeCell::new(SpanRecord::default()),
                })
                .collect(),
            claimed: AtomicUsize::new(0),
            dropped: AtomicU64::new(0),
            next_id: AtomicU64::new(1),
        }
    }

    #[inline]
    fn push(&self, rec: SpanRecord) {
        let i = self.claimed.fetch_add(1, Ordering::Relaxed);
        match self.slots.get(i) {
            Some(slot) => {
                // SAFETY: index `i` was claimed by this thread alone (see `impl Sync`).
                unsafe { *slot.rec.get() = rec };
                slot.ready.store(true, Ordering::Release);
            }
            None => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    fn snapshot(&self) -> Vec<SpanRecord> {
        let n = self.claimed.load(Ordering::Acquire).min(self.slots.len());
        self.slots[..n]
            .iter()
            .filter(|s| s.ready.load(Ordering::Acquire))
            // SAFETY: `ready` is set, so the record is complete and never written again.
            .map(|s| unsafe { *s.rec.get() })
            .collect()
    }
}

#[derive(Clone, Copy)]
struct Open {
    span: u64,
    id: u64,
    parent: u64,
    start_ns: u64,
    name: &'static str,
    target: &'static str,
    arg_name: &'static str,
    arg: i64,
}

impl Open {
    const EMPTY: Open = Open {
        span: 0,
        id: 0,
        parent: 0,
        start_ns: 0,
        name: "",
        target: "",
        arg_name: "",
        arg: 0,
    };
}

struct Stack {
    open: [Open; MAX_DEPTH],
    len: usize,
    /// Enters not tracked because the stack was full.
    overflow: usize,
}

#[derive(Clone, Copy)]
struct PendingArg {
    span: u64,
    name: &'static str,
    value: i64,
}

thread_local! {
    static STACK: RefCell<Stack> = const {
        RefCell::new(Stack { open: [Open::EMPTY; MAX_DEPTH], len: 0, overflow: 0 })
    };
    static PENDING_ARGS: RefCell<([PendingArg; PENDING], usize)> = const {
        RefCell::new(([PendingArg { span: 0, name: "", value: 0 }; PENDING], 0))
    };
    static TID: Cell<u32> = const { Cell::new(0) };
}

fn current_tid() -> u32 {
    TID.with(|t| {
        if t.get() == 0 {
            // SAFETY: gettid has no preconditions.
            t.set(unsafe { libc::syscall(libc::SYS_gettid) } as u32);
        }
        t.get()
    })
}

/// Finds the first integer field of a span without allocating.
#[derive(Default)]
struct FirstInt {
    found: Option<(&'static str, i64)>,
}

impl Visit for FirstInt {
    fn record_i64(&mut self, field: &Field, value: i64) {
        self.found.get_or_insert((field.name(), value));
    }
    fn record_u64(&mut self, field: &Field, value: u64) {
        self.found
            .get_or_insert((field.name(), i64::try_from(value).unwrap_or(i64::MAX)));
    }
    fn record_debug(&mut self, _field: &Field, _value: &dyn std::fmt::Debug) {}
}

/// A handle on a process's span buffer: creates the layer, reads and dumps the records.
#[derive(Clone)]
pub struct SpanRecorder {
    buf: Arc<SpanBuffer>,
}

impl std::fmt::Debug for SpanRecorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SpanRecorder")
            .field("capacity", &self.capacity())
            .field("recorded", &self.len())
            .field("dropped", &self.dropped())
            .finish()
    }
}

impl SpanRecorder {
    /// A recorder with room for `capacity` spans (allocated now, at least 1).
    pub fn new(capacity: usize) -> Self {
        Self {
            buf: Arc::new(SpanBuffer::new(capacity.max(1))),
        }
    }

    /// The `tracing` layer writing into this recorder.
    pub fn layer(&self) -> SpanRecorderLayer {
        SpanRecorderLayer {
            buf: Arc::clone(&self.buf),
        }
    }

    /// Capacity (spans).
    pub fn capacity(&self) -> usize {
        self.buf.slots.len()
    }

    /// Spans recorded so far.
    pub fn len(&self) -> usize {
        self.buf
            .claimed
            .load(Ordering::Relaxed)
            .min(self.buf.slots.len())
    }

    /// No span recorded yet.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Spans dropped because the buffer was full.
    pub fn dropped(&self) -> u64 {
        self.buf.dropped.load(Ordering::Relaxed)
    }

    /// A copy of the completed records, in order of exit.
    pub fn records(&self) -> Vec<SpanRecord> {
        self.buf.snapshot()
    }

    /// The records in owned form, labelled with the process.
    pub fn process_spans(&self, process: &str) -> ProcessSpans {
        ProcessSpans {
            process: process.to_owned(),
            stage: Stage::from_name(process),
            pid: std::process::id(),
            dropped: self.dropped(),
            spans: self.records().iter().map(SpanEvent::from).collect(),
        }
    }

    /// Writes the records to `<dir>/<process>.spans.jsonl` (through a temporary file, so that
    /// a reader never sees half a dump) and returns the path.
    pub fn dump(&self, dir: &Path, process: &str) -> Result<PathBuf, TelemetryError> {
        let spans = self.process_spans(process);
        std::fs::create_dir_all(dir).map_err(|e| TelemetryError::io(dir, e))?;
        let path = dir.join(spans_file_name(process));
        let tmp = dir.join(format!(".{}.tmp", spans_file_name(process)));
        write_dump(&tmp, &spans, self.capacity())?;
        std::fs::rename(&tmp, &path).map_err(|e| TelemetryError::io(&path, e))?;
        Ok(path)
    }
}

/// File name of a process's span dump.
pub fn spans_file_name(process: &str) -> String {
    format!("{process}.spans.jsonl")
}

/// The `tracing` layer of a [`SpanRecorder`].
pub struct SpanRecorderLayer {
    buf: Arc<SpanBuffer>,
}

impl<S> Layer<S> for SpanRecorderLayer
where
    S: Subscriber + for<'a> LookupSpan<'a>,
{
    fn on_new_span(&self, attrs: &Attributes<'_>, id: &Id, _ctx: Context<'_, S>) {
        let mut v = FirstInt::default();
        attrs.record(&mut v);
        if let Some((name, value)) = v.found {
            let span = id.into_u64();
            PENDING_ARGS.with(|p| {
                let (slots, next) = &mut *p.borrow_mut();
                let at = slots.iter().position(|s| s.span == span).unwrap_or(*next);
                slots[at] = PendingArg { span, name, value };
                if at == *next {
                    *next = (*next + 1) % PENDING;
                }
            });
        }
    }

    fn on_enter(&self, id: &Id, ctx: Context<'_, S>) {
        let Some(meta) = ctx.metadata(id) else {
            return;
        };
        let span = id.into_u64();
        let (arg_name, arg) = PENDING_ARGS.with(|p| {
            p.borrow()
                .0
                .iter()
                .find(|s| s.span == span && !s.name.is_empty())
                .map_or(("", 0), |s| (s.name, s.value))
        });
        let rec_id = self.buf.next_id.fetch_add(1, Ordering::Relaxed);
        STACK.with(|s| {
            let mut s = s.borrow_mut();
            if s.len == MAX_DEPTH {
                s.overflow += 1;
                return;
            }
            let parent = if s.len > 0 { s.open[s.len - 1].id } else { 0 };
            let at = s.len;
            s.open[at] = Open {
                span,
                id: rec_id,
                parent,
                start_ns: monotonic_ns(),
                name: meta.name(),
                target: meta.target(),
                arg_name,
                arg,
            };
            s.len += 1;
        });
    }

    fn on_exit(&self, id: &Id, _ctx: Context<'_, S>) {
        let end_ns = monotonic_ns();
        let span = id.into_u64();
        let open = STACK.with(|s| {
            let mut s = s.borrow_mut();
            let len = s.len;
            match s.open[..len].iter().rposition(|o| o.span == span) {
                Some(at) => {
                    let o = s.open[at];
                    // Out-of-order exits are rare; keep the others in order.
                    s.open.copy_within(at + 1..len, at);
                    s.len -= 1;
                    Some(o)
                }
                None => {
                    s.overflow = s.overflow.saturating_sub(1);
                    None
                }
            }
        });
        if let Some(o) = open {
            self.buf.push(SpanRecord {
                id: o.id,
                parent: o.parent,
                name: o.name,
                target: o.target,
                start_ns: o.start_ns,
                end_ns,
                tid: current_tid(),
                arg_name: o.arg_name,
                arg: o.arg,
            });
        }
    }
}

/// One span in owned form (as dumped and read back).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SpanEvent {
    /// Id unique within the process.
    pub id: u64,
    /// Parent id (0: none).
    pub parent: u64,
    /// Span name.
    pub name: String,
    /// Span target.
    pub target: String,
    /// Enter (CLOCK_MONOTONIC ns).
    pub start_ns: u64,
    /// Exit (CLOCK_MONOTONIC ns).
    pub end_ns: u64,
    /// OS thread id.
    pub tid: u32,
    /// First integer field, if any: (name, value).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arg: Option<(String, i64)>,
}

impl From<&SpanRecord> for SpanEvent {
    fn from(r: &SpanRecord) -> Self {
        Self {
            id: r.id,
            parent: r.parent,
            name: r.name.to_owned(),
            target: r.target.to_owned(),
            start_ns: r.start_ns,
            end_ns: r.end_ns,
            tid: r.tid,
            arg: (!r.arg_name.is_empty()).then(|| (r.arg_name.to_owned(), r.arg)),
        }
    }
}

/// The spans of one process.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ProcessSpans {
    /// Process name (`perception`, `launcher`, …).
    pub process: String,
    /// The pipeline stage the process runs, if it is one.
    pub stage: Option<Stage>,
    /// OS process id (also the id of its main thread).
    pub pid: u32,
    /// Spans dropped because the buffer was full.
    pub dropped: u64,
    /// The spans, in order of exit.
    pub spans: Vec<SpanEvent>,
}

#[derive(Serialize, Deserialize)]
struct DumpHeader {
    format: String,
    process: String,
    stage: Option<String>,
    pid: u32,
    dropped: u64,
    capacity: usize,
    spans: usize,
}

fn write_dump(path: &Path, spans: &ProcessSpans, capacity: usize) -> Result<(), TelemetryError> {
    let io = |e| TelemetryError::io(path, e);
    let file = File::create(path).map_err(io)?;
    let mut w = BufWriter::new(file);
    let header = DumpHeader {
        format: DUMP_FORMAT.into(),
        process: spans.process.clone(),
        stage: spans.stage.map(|s| s.name().to_owned()),
        pid: spans.pid,
        dropped: spans.dropped,
        capacity,
        spans: spans.spans.len(),
    };
    let json = |e: serde_json::Error| TelemetryError::io(path, std::io::Error::other(e));
    serde_json::to_writer(&mut w, &header).map_err(json)?;
    w.write_all(b"\n").map_err(io)?;
    for s in &spans.spans {
        serde_json::to_writer(&mut w, s).map_err(json)?;
        w.write_all(b"\n").map_err(io)?;
    }
    w.flush().map_err(io)
}

/// Reads a span dump written by [`SpanRecorder::dump`] / [`TelemetryGuard`].
pub fn read_spans(path: &Path) -> Result<ProcessSpans, TelemetryError> {
    let file = File::open(path).map_err(|e| TelemetryError::io(path, e))?;
    let mut lines = BufReader::new(file).lines();
    let bad = |reason: &str| TelemetryError::BadDump {
        path: path.to_owned(),
        reason: reason.to_owned(),
    };
    let first = lines
        .next()
        .ok_or_else(|| bad("empty file"))?
        .map_err(|e| TelemetryError::io(path, e))?;
    let header: DumpHeader =
        serde_json::from_str(&first).map_err(|source| TelemetryError::Json {
            path: path.to_owned(),
            line: 1,
            source,
        })?;
    if header.format != DUMP_FORMAT {
        return Err(bad(&format!(
            "format {:?}, expected {DUMP_FORMAT:?}",
            header.format
        )));
    }
    let mut spans = Vec::with_capacity(header.spans);
    for (i, line) in lines.enumerate() {
        let line = line.map_err(|e| TelemetryError::io(path, e))?;
        if line.trim().is_empty() {
            continue;
        }
        spans.push(
            serde_json::from_str(&line).map_err(|source| TelemetryError::Json {
                path: path.to_owned(),
                line: i + 2,
                source,
            })?,
        );
    }
    Ok(ProcessSpans {
        stage: header.stage.as_deref().and_then(Stage::from_name),
        process: header.process,
        pid: header.pid,
        dropped: header.dropped,
        spans,
    })
}

/// Reads every `*.spans.jsonl` of a trace directory, sorted by process name.
pub fn read_trace_dir(dir: &Path) -> Result<Vec<ProcessSpans>, TelemetryError> {
    let entries = std::fs::read_dir(dir).map_err(|e| TelemetryError::io(dir, e))?;
    let mut out = Vec::new();
    for e in entries {
        let path = e.map_err(|e| TelemetryError::io(dir, e))?.path();
        if path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.ends_with(".spans.jsonl") && !n.starts_with('.'))
        {
            out.push(read_spans(&path)?);
        }
    }
    out.sort_by(|a, b| a.process.cmp(&b.process));
    Ok(out)
}

/// The span filter: static `target=level` directives only. (`EnvFilter` would take a lock
/// on every enter and exit to track span scopes, which costs as much as the recording.)
pub(crate) fn parse_span_filter(directive: &str) -> Result<Targets, TelemetryError> {
    directive.parse().map_err(|source| TelemetryError::Filter {
        which: "span",
        directive: directive.to_owned(),
        source,
    })
}

pub(crate) fn parse_filter(
    which: &'static str,
    directive: &str,
) -> Result<EnvFilter, TelemetryError> {
    EnvFilter::builder()
        .parse(directive)
        .map_err(|source| TelemetryError::Filter {
            which,
            directive: directive.to_owned(),
            source,
        })
}

/// Keeps the process's telemetry alive; dumps the recorded spans when finished or dropped.
#[derive(Debug)]
pub struct TelemetryGuard {
    process: String,
    recorder: Option<SpanRecorder>,
    trace_dir: Option<PathBuf>,
    dumped: bool,
}

impl TelemetryGuard {
    /// The span recorder, if spans are recorded.
    pub fn recorder(&self) -> Option<&SpanRecorder> {
        self.recorder.as_ref()
    }

    /// Writes the span dump now (if spans are recorded and a trace directory is set) and
    /// returns its path; later calls and the drop do nothing more.
    pub fn finish(&mut self) -> Result<Option<PathBuf>, TelemetryError> {
        if self.dumped {
            return Ok(None);
        }
        self.dumped = true;
        match (&self.recorder, &self.trace_dir) {
            (Some(r), Some(dir)) => r.dump(dir, &self.process).map(Some),
            _ => Ok(None),
        }
    }
}

impl Drop for TelemetryGuard {
    fn drop(&mut self) {
        // Best effort: `finish` reports the error to callers that want it.
        if let Err(e) = self.finish() {
            tracing::warn!(error = %e, "span dump failed");
        }
    }
}

/// Installs the process's global subscriber (see the module documentation) and returns the
/// guard that dumps the spans. `process` names the dump (and the stage, if it is one).
pub fn init_subscriber(
    cfg: &TelemetryConfig,
    process: &str,
) -> Result<TelemetryGuard, TelemetryError> {
    crate::config::validate(cfg)?;
    let log_filter = match std::env::var("RUST_LOG") {
        Ok(s) if !s.trim().is_empty() => parse_filter("RUST_LOG", &s)?,
        _ => parse_filter("log", &cfg.log_filter)?,
    };
    // Events only: the log lines never showed span context (every per-frame span is a model
    // kernel's), and the fmt layer formats each new span's fields into a heap-allocated
    // extension, an allocation per span per frame. The span recorder keeps the spans.
    let events_only = tracing_subscriber::filter::filter_fn(|m| m.is_event());
    let fmt = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_filter(log_filter.and(events_only));
    let recorder = cfg
        .record_spans
        .then(|| SpanRecorder::new(cfg.span_capacity));
    let record_layer = match &recorder {
        Some(r) => Some(r.layer().with_filter(parse_span_filter(&cfg.span_filter)?)),
        None => None,
    };
    let subscriber = tracing_subscriber::registry().with(fmt).with(record_layer);
    tracing::subscriber::set_global_default(subscriber)
        .map_err(|_| TelemetryError::AlreadyInitialized)?;
    Ok(TelemetryGuard {
        process: process.to_owned(),
        recorder,
        trace_dir: cfg.trace_dir.clone(),
        dumped: false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tracing_subscriber::Registry;

    fn recorded(capacity: usize, body: impl FnOnce()) -> SpanRecorder {
        let rec = SpanRecorder::new(capacity);
        let sub = Registry::default().with(rec.layer());
        tracing::subscriber::with_default(sub, body);
        rec
    }

    #[test]
    fn records_nesting_times_and_integer_fields() {
        let rec = recorded(16, || {
            let _stage = tracing::info_span!("perception").entered();
            {
                let _b = tracing::trace_span!("backbone").entered();
            }
            for layer in 0..2u64 {
                let _l = tracing::trace_span!("decoder_layer", layer).entered();
                let _d = tracing::trace_span!("deformable_aggregation").entered();
            }
        });
        let r = rec.records();
        let names: Vec<_> = r.iter().map(|s| s.name).collect();
        assert_eq!(
            names,
            [
                "backbone",
                "deformable_aggregation",
                "decoder_layer",
                "deformable_aggregation",
                "decoder_layer",
                "perception"
            ]
        );
        let root = r[5];
        assert_eq!(root.parent, 0);
        for s in &r[..5] {
            assert!(s.start_ns >= root.start_ns && s.end_ns <= root.end_ns);
            assert!(s.end_ns >= s.start_ns);
            assert_eq!(s.tid, root.tid);
        }
        assert_eq!(r[0].parent, root.id);
        assert_eq!(r[1].parent, r[2].id);
        assert_eq!((r[2].arg_name, r[2].arg), ("layer", 0));
        assert_eq!((r[4].arg_name, r[4].arg), ("layer", 1));
        assert_eq!(r[0].arg_name, "");
        assert_eq!(rec.dropped(), 0);
    }

    #[test]
    fn full_buffer_counts_drops() {
        let rec = recorded(3, || {
            for _ in 0..5 {
                let _s = tracing::trace_span!("s").entered();
            }
        });
        assert_eq!((rec.records().len(), rec.dropped()), (3, 2));
    }

    #[test]
    fn dump_round_trips() {
        let rec = recorded(8, || {
            let _a = tracing::info_span!("a", index = 7u64).entered();
            let _b = tracing::info_span!("b").entered();
        });
        let dir = tempfile::tempdir().unwrap();
        let path = rec.dump(dir.path(), "drive_path").unwrap();
        assert_eq!(path.file_name().unwrap(), "drive_path.spans.jsonl");
        let back = read_spans(&path).unwrap();
        assert_eq!(back, rec.process_spans("drive_path"));
        assert_eq!(back.stage, Some(Stage::DrivePath));
        assert_eq!(back.spans[1].arg, Some(("index".into(), 7)));
        assert_eq!(read_trace_dir(dir.path()).unwrap().len(), 1);
        std::fs::write(&path, "{\"format\":\"other\"}\n").unwrap();
        assert!(read_spans(&path).is_err());
    }
}
