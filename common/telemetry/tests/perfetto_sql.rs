//! Loads exported traces into Perfetto's own trace processor (the WebAssembly build of
//! Perfetto v52, run under Node by `tests/perfetto/query.mjs`) and checks them by SQL:
//!
//! * one process per pipeline process, named after its stage;
//! * one slice per stage per frame, in the process of that stage, with the duration and start
//!   of the header stamps to the nanosecond;
//! * flows linking each frame's stage slices in pipeline order, and nothing else;
//! * the in-process spans nested inside the stage slices (same thread, contained in time);
//! * no negative durations and no `json_*` / `flow_*` (or error / data-loss) stats.
//!
//! Perfetto keeps negative durations and binds stray flow events to unrelated slices without a
//! word, so those checks are ours; `checker_catches_broken_traces` shows that they fire.
//!
//! Needs `node` (present in CI) and, the first time, `pip` access to PyPI for
//! `tests/perfetto/setup.sh`; without `node` the tests are skipped with a loud message.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use aligndrive_contracts::{FrameHeader, STAGES, Stage};
use aligndrive_telemetry::{FrameRecord, ProcessSpans, SpanEvent, write_chrome_trace};
use serde_json::Value;

type Row = serde_json::Map<String, Value>;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The engine directory, once `setup.sh` ran; `None` (after a loud message) without node.
fn engine() -> Option<&'static PathBuf> {
    static ENGINE: OnceLock<Option<PathBuf>> = OnceLock::new();
    ENGINE
        .get_or_init(|| {
            if Command::new("node").arg("--version").output().is_err() {
                eprintln!(
                    "\n\n!!!!! SKIPPING the Perfetto SQL checks: `node` is not installed !!!!!\n\n"
                );
                return None;
            }
            let out = Command::new("bash")
                .arg(repo_root().join("tests/perfetto/setup.sh"))
                .output()
                .expect("run tests/perfetto/setup.sh");
            assert!(
                out.status.success(),
                "setup.sh failed:\n{}",
                String::from_utf8_lossy(&out.stderr)
            );
            Some(PathBuf::from(String::from_utf8_lossy(&out.stdout).trim()))
        })
        .as_ref()
}

/// Runs the queries on the trace; one row list per query (panics on a failing query).
fn query(engine: &Path, trace: &Path, sqls: &[&str]) -> Vec<Vec<Row>> {
    let out = Command::new("node")
        .arg(repo_root().join("tests/perfetto/query.mjs"))
        .arg(trace)
        .args(sqls)
        .env("PERFETTO_ENGINE_DIR", engine)
        .output()
        .expect("run node");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "query.mjs failed ({}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_str(&stdout).expect("query.mjs prints JSON");
    v["results"]
        .as_array()
        .expect("results")
        .iter()
        .map(|r| {
            r["rows"]
                .as_array()
                .expect("rows")
                .iter()
                .map(|row| row.as_object().expect("row object").clone())
                .collect()
        })
        .collect()
}

fn int(r: &Row, k: &str) -> Option<i64> {
    r.get(k).and_then(Value::as_i64)
}

fn text<'a>(r: &'a Row, k: &str) -> &'a str {
    r.get(k).and_then(Value::as_str).unwrap_or("")
}

/// What a trace must contain.
struct Expected {
    /// (frame id, stage) → (start relative to the earliest stamp, duration), in ns.
    slices: BTreeMap<(i64, Stage), (i64, i64)>,
    /// In-process spans written.
    spans: usize,
}

impl Expected {
    fn from_frames(frames: &[FrameRecord], t0: u64, spans: usize) -> Self {
        let mut slices = BTreeMap::new();
        for f in frames {
            for s in Stage::ALL {
                let (a, b) = (f.stage_start_ns[s.index()], f.stage_end_ns[s.index()]);
                if a != 0 && b != 0 {
                    slices.insert(
                        (f.frame_id as i64, s),
                        ((a - t0) as i64, b as i64 - a as i64),
                    );
                }
            }
        }
        Self { slices, spans }
    }

    /// The stage that follows `stage` in frame `frame`.
    fn next_stage(&self, frame: i64, stage: Stage) -> Option<Stage> {
        Stage::ALL[stage.index() + 1..]
            .iter()
            .copied()
            .find(|s| self.slices.contains_key(&(frame, *s)))
    }

    fn flows(&self) -> usize {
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

const Q_PROCESSES: &str =
    "select name, count(*) as n from process where name is not null group by name";
const Q_STAGE_SLICES: &str = "select s.id, s.ts, s.dur, s.name, \
     extract_arg(s.arg_set_id, 'args.frame_id') as frame_id, p.name as process \
     from slice s join thread_track tt on s.track_id = tt.id join thread t using(utid) \
     left join process p using(upid) where s.category = 'stage'";
const Q_NEGATIVE: &str = "select id, name, dur from slice where dur < 0";
const Q_FLOWS: &str = "select f.id, so.category as out_cat, si.category as in_cat, \
     so.name as out_name, si.name as in_name, so.ts as out_ts, si.ts as in_ts, \
     extract_arg(so.arg_set_id, 'args.frame_id') as out_frame, \
     extract_arg(si.arg_set_id, 'args.frame_id') as in_frame \
     from flow f left join slice so on so.id = f.slice_out left join slice si on si.id = f.slice_in";
const Q_STATS: &str = "select name, idx, severity, source, value from stats where value > 0 and \
     (name like 'json%' or name like 'flow%' or severity in ('error', 'data_loss'))";
const Q_SPANS: &str = "select count(*) as n from slice where category = 'span'";
const Q_UNNESTED: &str = "select s.id, s.name, s.ts from slice s \
     left join ancestor_slice(s.id) a on a.category = 'stage' \
     where s.category = 'span' \
     and s.track_id in (select track_id from slice where category = 'stage') \
     group by s.id having count(a.id) = 0";
const Q_UNCONTAINED: &str = "select c.id, c.name from slice c join slice p on c.parent_id = p.id \
     where c.ts < p.ts or c.ts + c.dur > p.ts + p.dur";

/// Every problem of the trace against the expectation (empty: the trace is right).
fn check_trace(engine: &Path, trace: &Path, want: &Expected) -> Vec<String> {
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
    );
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
            Some(&w) if w == got => {}
            Some(&w) => problems.push(format!(
                "frame {frame} {name}: (ts, dur) = {got:?} ns, header stamps say {w:?}"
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
    if spans != want.spans as i64 {
        problems.push(format!("{spans} span slices, want {}", want.spans));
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
    problems
}

/// A small deterministic generator (no dependency needed).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self, lo: u64, hi: u64) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        lo + (self.0 >> 33) % (hi - lo)
    }
}

const FRAMES: u64 = 24;
/// A realistic CLOCK_MONOTONIC origin (~58 days of uptime), so that precision is tested.
const BASE_NS: u64 = 5_000_000_000_123_457;
/// Frame 5 never reached the vehicle (the run ended first).
const PARTIAL_FRAME: u64 = 5;

/// Headers as the processes would produce them: each stage inherits its upstream header,
/// stamps its start and end, publishes.
fn synthetic_frames() -> Vec<FrameRecord> {
    let mut rng = Lcg(7);
    let mut frames = Vec::new();
    for fid in 0..FRAMES {
        let sensor_time = BASE_NS + fid * 100_000_000 + rng.next(0, 999);
        let mut t = sensor_time + rng.next(1_000, 9_999);
        let mut up: Option<FrameHeader> = None;
        let mut headers = Vec::new();
        for s in Stage::ALL {
            if fid == PARTIAL_FRAME && s == Stage::Vehicle {
                break;
            }
            let mut h = FrameHeader::new(s, fid, sensor_time);
            if let Some(u) = &up {
                h.inherit(u);
            }
            let compute = match s {
                Stage::Perception => rng.next(20_000_000, 45_000_000),
                Stage::DrivePath | Stage::Longitudinal => rng.next(2_000_000, 9_000_000),
                _ => rng.next(50_000, 900_000),
            };
            h.stage_start_ns[s.index()] = t;
            h.stage_end_ns[s.index()] = t + compute;
            h.publish_time_ns = t + compute + rng.next(3_000, 60_000);
            t = h.publish_time_ns + rng.next(10_000, 300_000);
            up = Some(h);
            headers.push(h);
        }
        let last = headers.last().copied().unwrap_or_default();
        let mut rec = FrameRecord::from_header(&last);
        for h in &headers {
            assert!(rec.merge(h));
        }
        frames.push(rec);
    }
    frames
}

/// Spans each process would record: a root span per stage run with its parts nested inside,
/// on the main thread (tid = OS pid), and a worker-thread span in perception.
fn synthetic_spans(frames: &[FrameRecord]) -> Vec<ProcessSpans> {
    let parts: [&[&str]; STAGES] = [
        &["render"],
        &[
            "backbone",
            "fpn",
            "decoder_layer",
            "decoder_layer",
            "decoder_layer",
        ],
        &["drive_path_block", "drive_path_block"],
        &["longitudinal_block", "longitudinal_block", "selection"],
        &["safe_stop", "pid"],
        &["bicycle_step"],
    ];
    Stage::ALL
        .into_iter()
        .map(|s| {
            let pid = 4100 + s.index() as u32;
            let mut spans = Vec::new();
            let mut id = 0;
            let mut push = |spans: &mut Vec<SpanEvent>,
                            parent: u64,
                            name: &str,
                            a: u64,
                            b: u64,
                            tid: u32,
                            arg: Option<i64>| {
                id += 1;
                spans.push(SpanEvent {
                    id,
                    parent,
                    name: name.into(),
                    target: format!("aligndrive_{}", s.name()),
                    start_ns: a,
                    end_ns: b,
                    tid,
                    arg: arg.map(|v| ("layer".to_owned(), v)),
                });
                id
            };
            for f in frames {
                if !f.ran(s) {
                    continue;
                }
                let (a, b) = (f.stage_start_ns[s.index()], f.stage_end_ns[s.index()]);
                // The root span starts exactly with the stage stamp (equal-start nesting).
                let root = push(&mut spans, 0, s.name(), a, b - 1_000, pid, None);
                let n = parts[s.index()].len() as u64;
                let step = (b - 1_000 - a) / n;
                let mut layer = 0;
                for (k, part) in parts[s.index()].iter().enumerate() {
                    let (pa, pb) = (a + k as u64 * step + 1, a + (k as u64 + 1) * step);
                    let arg = (*part == "decoder_layer").then(|| {
                        layer += 1;
                        layer - 1
                    });
                    let p = push(&mut spans, root, part, pa, pb, pid, arg);
                    if *part == "decoder_layer" {
                        push(
                            &mut spans,
                            p,
                            "deformable_aggregation",
                            pa + 10,
                            pb - 10,
                            pid,
                            None,
                        );
                    }
                }
                if s == Stage::Perception {
                    push(
                        &mut spans,
                        0,
                        "gemm_worker",
                        a + 50,
                        a + 5_000,
                        pid + 1,
                        None,
                    );
                }
            }
            ProcessSpans {
                process: s.name().to_owned(),
                stage: Some(s),
                pid,
                dropped: 0,
                spans,
            }
        })
        .collect()
}

#[test]
fn exported_trace_passes_perfetto_sql_checks() {
    let Some(engine) = engine() else { return };
    let frames = synthetic_frames();
    let spans = synthetic_spans(&frames);
    let dir = tempfile::tempdir().expect("tempdir");
    let trace = dir.path().join("run.trace.json");
    let summary = write_chrome_trace(&trace, &frames, &spans).expect("write trace");
    assert_eq!(summary.stage_slices, FRAMES as usize * STAGES - 1);
    assert_eq!(summary.spans_unnested + summary.inverted_spans, 0);
    let total_spans: usize = spans.iter().map(|p| p.spans.len()).sum();
    assert_eq!(summary.spans, total_spans);

    let t0 = frames.iter().map(|f| f.sensor_time_ns).min().unwrap_or(0);
    let want = Expected::from_frames(&frames, t0, total_spans);
    assert_eq!(summary.flow_links, want.flows());
    let problems = check_trace(engine, &trace, &want);
    assert!(
        problems.is_empty(),
        "Perfetto disagrees:\n{}",
        problems.join("\n")
    );

    // Spans carry their integer field, and nest to the expected depth.
    let r = query(
        engine,
        &trace,
        &[
            "select extract_arg(arg_set_id, 'args.layer') as layer, depth, count(*) as n \
             from slice where name = 'decoder_layer' group by layer, depth order by layer",
            "select max(depth) as d from slice where name = 'deformable_aggregation'",
        ],
    );
    let layers: Vec<(Option<i64>, Option<i64>, Option<i64>)> = r[0]
        .iter()
        .map(|row| (int(row, "layer"), int(row, "depth"), int(row, "n")))
        .collect();
    let per = Some(FRAMES as i64);
    assert_eq!(
        layers,
        [
            (Some(0), Some(2), per),
            (Some(1), Some(2), per),
            (Some(2), Some(2), per)
        ]
    );
    assert_eq!(int(&r[1][0], "d"), Some(3));
}

#[test]
fn checker_catches_broken_traces() {
    let Some(engine) = engine() else { return };
    // Frame 1 through sensor, perception and drive path, with three defects:
    // perception's duration is negative (its backbone then nests in nothing), a legacy flow
    // starts and ends outside any slice (Perfetto binds it to unrelated slices silently), and
    // drive path has a flow_in without a flow_out upstream.
    let trace_json = r#"{"traceEvents":[
{"ph":"M","name":"process_name","pid":1,"tid":1,"args":{"name":"sensor"}},
{"ph":"M","name":"process_name","pid":2,"tid":2,"args":{"name":"perception"}},
{"ph":"M","name":"process_name","pid":3,"tid":3,"args":{"name":"drive_path"}},
{"ph":"M","name":"process_name","pid":4,"tid":4,"args":{"name":"longitudinal"}},
{"ph":"M","name":"process_name","pid":5,"tid":5,"args":{"name":"control"}},
{"ph":"M","name":"process_name","pid":6,"tid":6,"args":{"name":"vehicle"}},
{"ph":"X","cat":"stage","name":"sensor","pid":1,"tid":1,"ts":0.000,"dur":10.000,"args":{"frame_id":1}},
{"ph":"X","cat":"stage","name":"perception","pid":2,"tid":2,"ts":20.000,"dur":-5.000,"args":{"frame_id":1}},
{"ph":"X","cat":"span","name":"backbone","pid":2,"tid":2,"ts":21.000,"dur":2.000,"args":{}},
{"ph":"s","cat":"frame","name":"frame","pid":1,"tid":1,"id":7,"ts":100.000},
{"ph":"f","bp":"e","cat":"frame","name":"frame","pid":2,"tid":2,"id":7,"ts":200.000},
{"ph":"X","cat":"stage","name":"drive_path","pid":3,"tid":3,"ts":40.000,"dur":10.000,"args":{"frame_id":1},"bind_id":"0x5","flow_in":true}
]}"#;
    let dir = tempfile::tempdir().expect("tempdir");
    let trace = dir.path().join("broken.json");
    std::fs::write(&trace, trace_json).expect("write");
    let mut slices = BTreeMap::new();
    slices.insert((1, Stage::Sensor), (0, 10_000));
    slices.insert((1, Stage::Perception), (20_000, 5_000));
    slices.insert((1, Stage::DrivePath), (40_000, 10_000));
    let want = Expected { slices, spans: 1 };
    let problems = check_trace(engine, &trace, &want).join("\n");
    for needle in [
        "negative duration: slice",
        "frame 1 perception: (ts, dur) = (20000, -5000)",
        "outside the frame chain",
        "stat flow_end_without_start",
        "\"backbone\" at 21000 on a stage thread is not inside any stage slice",
        "1 flows, want 2",
    ] {
        assert!(
            problems.contains(needle),
            "the checker missed {needle:?}; it reported:\n{problems}"
        );
    }
}
