//! Test support (feature `perfetto`): load a Chrome trace into Perfetto's own trace processor
//! (the WebAssembly build of Perfetto v52, run under Node by `tests/perfetto/query.mjs`) and
//! check it by SQL against the header stamps it must show:
//!
//! * one process per pipeline process, named after its stage;
//! * one slice per stage per frame, in the process of that stage, with the start and duration
//!   of the header stamps to the nanosecond;
//! * flows linking each frame's stage slices in pipeline order, forward in time, and nothing
//!   else;
//! * the in-process spans nested inside the stage slices (same thread, contained in time);
//! * no negative durations and no `json_*` / `flow_*` (or error / data-loss) stats.
//!
//! Perfetto keeps negative durations and binds stray flow events to unrelated slices without a
//! word, so those checks are ours. Used by `common/telemetry/tests/perfetto_sql.rs` (synthetic
//! traces) and `services/tests/trace.rs` (a real multi-process run).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use aligndrive_contracts::Stage;
use serde_json::Value;

/// One result row: column → value.
pub type Row = serde_json::Map<String, Value>;

/// Why the trace processor could not answer.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PerfettoError {
    /// `tests/perfetto/setup.sh` failed.
    #[error("tests/perfetto/setup.sh failed: {0}")]
    Setup(String),
    /// `node` could not be started.
    #[error("cannot run node: {0}")]
    Node(#[source] std::io::Error),
    /// `query.mjs` failed (trace not loaded, failing query) or printed no JSON.
    #[error("query.mjs failed: {0}")]
    Query(String),
}

/// The repository root (this crate lives in `common/telemetry`).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The engine directory, once `setup.sh` ran (cached); `Ok(None)`, after a loud message on
/// stderr, when `node` is not installed.
pub fn engine() -> Result<Option<&'static Path>, PerfettoError> {
    static ENGINE: OnceLock<Result<Option<PathBuf>, String>> = OnceLock::new();
    let r = ENGINE.get_or_init(|| {
        if Command::new("node").arg("--version").output().is_err() {
            eprintln!(
                "\n\n!!!!! SKIPPING the Perfetto SQL checks: `node` is not installed !!!!!\n\n"
            );
            return Ok(None);
        }
        let out = Command::new("bash")
            .arg(repo_root().join("tests/perfetto/setup.sh"))
            .output()
            .map_err(|e| e.to_string())?;
        if !out.status.success() {
            return Err(String::from_utf8_lossy(&out.stderr).into_owned());
        }
        Ok(Some(PathBuf::from(
            String::from_utf8_lossy(&out.stdout).trim(),
        )))
    });
    match r {
        Ok(p) => Ok(p.as_deref()),
        Err(e) => Err(PerfettoError::Setup(e.clone())),
    }
}

/// Runs the queries on the trace; one row list per query.
pub fn query(engine: &Path, trace: &Path, sqls: &[&str]) -> Result<Vec<Vec<Row>>, PerfettoError> {
    let out = Command::new("node")
        .arg(repo_root().join("tests/perfetto/query.mjs"))
        .arg(trace)
        .args(sqls)
        .env("PERFETTO_ENGINE_DIR", engine)
        .output()
        .map_err(PerfettoError::Node)?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        return Err(PerfettoError::Query(format!(
            "{}:\n{stdout}\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        )));
    }
    let bad = |what: &str| PerfettoError::Query(format!("{what} in its output:\n{stdout}"));
    let v: Value = serde_json::from_str(&stdout).map_err(|_| bad("no JSON"))?;
    v["results"]
        .as_array()
        .ok_or_else(|| bad("no `results`"))?
        .iter()
        .map(|r| {
            r["rows"]
                .as_array()
                .ok_or_else(|| bad("no `rows`"))?
                .iter()
                .map(|row| {
                    row.as_object()
                        .cloned()
                        .ok_or_else(|| bad("a non-object row"))
                })
                .collect()
        })
        .collect()
}

/// An integer column.
pub fn int(r: &Row, k: &str) -> Option<i64> {
    r.get(k).and_then(Value::as_i64)
}

/// A text column ("" when absent).
pub fn text<'a>(r: &'a Row, k: &str) -> &'a str {
    r.get(k).and_then(Value::as_str).unwrap_or("")
}

/// What a trace must contain.
#[derive(Debug, Clone, Default)]
pub struct Expected {
    /// (frame id, stage) → (start, duration) in ns, from the header stamps.
    pub slices: BTreeMap<(i64, Stage), (i64, i64)>,
    /// The time that the trace's ts 0 stands for (`None`: inferred as the earliest expected
    /// start minus the earliest stage slice's ts, i.e. only the starts relative to each other
    /// are checked).
    pub origin: Option<i64>,
    /// In-process spans written (`None`: not checked).
    pub spans: Option<usize>,
}

impl Expected {
    /// The stage that follows `stage` in frame `frame`.
    pub fn next_stage(&self, frame: i64, stage: Stage) -> Option<Stage> {
        Stage::ALL[stage.index() + 1..]
            .iter()
            .copied()
            .find(|s| self.slices.contains_key(&(frame, *s)))
    }

    /// Flow links the trace must hold: stage slices of a frame minus one, over the frames.
    pub fn flows(&self) -> usize {
        let frames: BTreeSet<i64> = self.slices.keys().map(|(f, _)| *f).collect();
        frames
            .iter()
            .map(|f| {
                self.slices
                    .keys()
                    .filter(|(g, _)| g == f)
                    .count()
                    .saturating_sub(1)
            })
            .sum()
    }
}

/// Processes and how often each name occurs.
pub const Q_PROCESSES: &str =
    "select name, count(*) as n from process where name is not null group by name";
/// Stage slices with their frame id and process.
pub const Q_STAGE_SLICES: &str = "select s.id, s.ts, s.dur, s.name, \
     extract_arg(s.arg_set_id, 'args.frame_id') as frame_id, \
     extract_arg(s.arg_set_id, 'args.queue_ns') as queue_ns, \
     extract_arg(s.arg_set_id, 'args.transport_ns') as transport_ns, p.name as process \
     from slice s join thread_track tt on s.track_id = tt.id join thread t using(utid) \
     left join process p using(upid) where s.category = 'stage'";
/// Slices with a negative duration.
pub const Q_NEGATIVE: &str = "select id, name, dur from slice where dur < 0";
/// Every flow with both ends.
pub const Q_FLOWS: &str = "select f.id, so.category as out_cat, si.category as in_cat, \
     so.name as out_name, si.name as in_name, so.ts as out_ts, si.ts as in_ts, \
     extract_arg(so.arg_set_id, 'args.frame_id') as out_frame, \
     extract_arg(si.arg_set_id, 'args.frame_id') as in_frame \
     from flow f left join slice so on so.id = f.slice_out left join slice si on si.id = f.slice_in";
/// Import problems.
pub const Q_STATS: &str = "select name, idx, severity, source, value from stats where value > 0 and \
     (name like 'json%' or name like 'flow%' or severity in ('error', 'data_loss'))";
/// Span slices.
pub const Q_SPANS: &str = "select count(*) as n from slice where category = 'span'";
/// Spans on a stage thread outside every stage slice.
pub const Q_UNNESTED: &str = "select s.id, s.name, s.ts from slice s \
     left join ancestor_slice(s.id) a on a.category = 'stage' \
     where s.category = 'span' \
     and s.track_id in (select track_id from slice where category = 'stage') \
     group by s.id having count(a.id) = 0";
/// Children sticking out of their parent.
pub const Q_UNCONTAINED: &str = "select c.id, c.name from slice c join slice p on c.parent_id = p.id \
     where c.ts < p.ts or c.ts + c.dur > p.ts + p.dur";

/// Every problem of the trace against the expectation (empty: the trace is right).
pub fn check_trace(
    engine: &Path,
    trace: &Path,
    want: &Expected,
) -> Result<Vec<String>, PerfettoError> {
    let r = query(
        engine,
        trace,
        &[
            Q_PROCESSES,
            Q_STAGE_SLICES,
            Q_NEGATIVE,
            Q_FLOWS,
            Q_STATS,
            Q_SPANS,
            Q_UNNESTED,
            Q_UNCONTAINED,
        ],
    )?;
    let mut problems = Vec::new();

    // One process per pipeline process.
    let procs: BTreeMap<&str, i64> = r[0]
        .iter()
        .map(|row| (text(row, "name"), int(row, "n").unwrap_or(0)))
        .collect();
    for s in Stage::ALL {
        match procs.get(s.name()) {
            Some(1) => {}
            n => problems.push(format!(
                "process {}: found {n:?} times, want once",
                s.name()
            )),
        }
    }

    // One slice per stage per frame, in its process, with the header's start and duration.
    let origin = want.origin.unwrap_or_else(|| {
        let first_want = want.slices.values().map(|(a, _)| *a).min().unwrap_or(0);
        let first_got = r[1]
            .iter()
            .filter_map(|row| int(row, "ts"))
            .min()
            .unwrap_or(0);
        first_want - first_got
    });
    let mut seen = BTreeSet::new();
    for row in &r[1] {
        let name = text(row, "name");
        let Some(stage) = Stage::from_name(name) else {
            problems.push(format!("stage slice with unknown name {name:?}"));
            continue;
        };
        if text(row, "process") != name {
            problems.push(format!(
                "slice {name} in process {:?}",
                text(row, "process")
            ));
        }
        let Some(frame) = int(row, "frame_id") else {
            problems.push(format!("stage slice {name} without frame_id"));
            continue;
        };
        if !seen.insert((frame, stage)) {
            problems.push(format!("frame {frame} has two {name} slices"));
        }
        let got = (int(row, "ts").unwrap_or(-1), int(row, "dur").unwrap_or(-1));
        match want.slices.get(&(frame, stage)) {
            Some(&(a, d)) if (a - origin, d) == got => {}
            Some(&(a, d)) => problems.push(format!(
                "frame {frame} {name}: (ts, dur) = {got:?} ns, header stamps say {:?}",
                (a - origin, d)
            )),
            None => problems.push(format!("frame {frame} {name}: unexpected slice")),
        }
    }
    for key in want.slices.keys() {
        if !seen.contains(key) {
            problems.push(format!("frame {} {}: slice missing", key.0, key.1));
        }
    }

    for row in &r[2] {
        problems.push(format!(
            "negative duration: slice {} {:?} dur {}",
            int(row, "id").unwrap_or(-1),
            text(row, "name"),
            int(row, "dur").unwrap_or(0)
        ));
    }

    // Flows: stage k → next stage of the same frame, forward in time, nothing else.
    let mut links = BTreeSet::new();
    for row in &r[3] {
        let (oc, ic) = (text(row, "out_cat"), text(row, "in_cat"));
        let (on, inn) = (text(row, "out_name"), text(row, "in_name"));
        let (of, inf) = (int(row, "out_frame"), int(row, "in_frame"));
        let ok = oc == "stage"
            && ic == "stage"
            && of.is_some()
            && of == inf
            && Stage::from_name(on)
                .zip(of)
                .and_then(|(s, f)| want.next_stage(f, s))
                == Stage::from_name(inn)
            && int(row, "in_ts") >= int(row, "out_ts");
        if !ok {
            problems.push(format!(
                "flow {} outside the frame chain: {oc}:{on} (frame {of:?}) -> {ic}:{inn} (frame {inf:?})",
                int(row, "id").unwrap_or(-1)
            ));
        } else if !links.insert((of, on.to_owned())) {
            problems.push(format!("frame {of:?}: two flows out of {on}"));
        }
    }
    if r[3].len() != want.flows() {
        problems.push(format!("{} flows, want {}", r[3].len(), want.flows()));
    }

    for row in &r[4] {
        problems.push(format!(
            "stat {} = {} ({}, {})",
            text(row, "name"),
            int(row, "value").unwrap_or(0),
            text(row, "severity"),
            text(row, "source")
        ));
    }

    let spans = r[5].first().and_then(|row| int(row, "n")).unwrap_or(-1);
    if let Some(w) = want.spans
        && spans != w as i64
    {
        problems.push(format!("{spans} span slices, want {w}"));
    }
    for row in &r[6] {
        problems.push(format!(
            "span {:?} at {} on a stage thread is not inside any stage slice",
            text(row, "name"),
            int(row, "ts").unwrap_or(-1)
        ));
    }
    for row in &r[7] {
        problems.push(format!(
            "slice {:?} sticks out of its parent",
            text(row, "name")
        ));
    }
    Ok(problems)
}
