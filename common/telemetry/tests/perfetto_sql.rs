//! Loads exported traces into Perfetto's own trace processor (the WebAssembly build of
//! Perfetto v52, run under Node by `tests/perfetto/query.mjs`; helpers and checks in
//! `aligndrive_telemetry::perfetto`) and checks them by SQL:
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

use std::collections::BTreeMap;

use aligndrive_contracts::{FrameHeader, STAGES, Stage};
use aligndrive_telemetry::perfetto::{self, Expected, int};
use aligndrive_telemetry::{FrameRecord, ProcessSpans, SpanEvent, write_chrome_trace};

/// The engine, or `None` (skip) without node.
fn engine() -> Option<&'static std::path::Path> {
    perfetto::engine().expect("Perfetto engine")
}

fn query(
    engine: &std::path::Path,
    trace: &std::path::Path,
    sqls: &[&str],
) -> Vec<Vec<perfetto::Row>> {
    perfetto::query(engine, trace, sqls).expect("query")
}

fn check_trace(engine: &std::path::Path, trace: &std::path::Path, want: &Expected) -> Vec<String> {
    perfetto::check_trace(engine, trace, want).expect("check")
}

/// What the trace of `frames` must contain, ts relative to `t0`.
fn expected_from_frames(frames: &[FrameRecord], t0: u64, spans: usize) -> Expected {
    let mut slices = BTreeMap::new();
    for f in frames {
        for s in Stage::ALL {
            let (a, b) = (f.stage_start_ns[s.index()], f.stage_end_ns[s.index()]);
            if a != 0 && b != 0 {
                slices.insert((f.frame_id as i64, s), (a as i64, b as i64 - a as i64));
            }
        }
    }
    Expected {
        slices,
        origin: Some(t0 as i64),
        spans: Some(spans),
    }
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
    let want = expected_from_frames(&frames, t0, total_spans);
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
    let want = Expected {
        slices,
        origin: Some(0),
        spans: Some(1),
    };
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
