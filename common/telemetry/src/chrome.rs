//! Export to Chrome trace-event JSON, as loaded by Perfetto (ui.perfetto.dev) and
//! chrome://tracing.
//!
//! Layout of the trace:
//!
//! * one process per pipeline stage, `pid` = stage index + 1, named by `process_name`
//!   metadata and sorted in pipeline order; processes that run no stage (the launcher) follow
//!   from `pid` 101;
//! * one complete event (`"ph":"X"`, category `stage`) per stage per frame on the process's
//!   main thread (`tid` = the OS pid of its span dump, else the synthetic pid), with the
//!   header stamps as start and duration, and the frame id, queueing and transport as args;
//! * the process's spans as complete events (category `span`) on their own thread: those of
//!   the main thread nest inside the stage slices they fall in. A span that would cross a
//!   stage slice's boundary, or that lies outside every stage slice of its thread (work
//!   between frames, e.g. control's periodic re-sends), goes with its descendants to a
//!   companion thread `<tid> | 1<<30` named `unnested`, so that it never corrupts the nesting;
//! * one flow per frame (v2 flow events: the same `bind_id` on every stage slice of the frame,
//!   `flow_out` on all but the last, `flow_in` on all but the first), which Perfetto draws as
//!   arrows sensor → perception → drive path → longitudinal → control → vehicle.
//!
//! Timestamps are µs relative to the earliest stamp, written from integer nanoseconds with
//! three decimals, so Perfetto reads back the exact nanoseconds of the headers.

use std::collections::{HashMap, HashSet};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use aligndrive_contracts::Stage;

use crate::{FrameRecord, ProcessSpans, TelemetryError};

/// What [`write_chrome_trace`] wrote.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct TraceSummary {
    /// Frames given.
    pub frames: usize,
    /// Stage slices written.
    pub stage_slices: usize,
    /// Flow arrows (stage-to-stage links) written.
    pub flow_links: usize,
    /// Spans written.
    pub spans: usize,
    /// Spans moved to an `unnested` thread because they crossed a stage slice's boundary or,
    /// on a thread with stage slices, lay outside all of them.
    pub spans_unnested: usize,
    /// Stages skipped because their end stamp precedes their start stamp.
    pub inverted_stages: usize,
    /// Spans skipped because their end precedes their start.
    pub inverted_spans: usize,
}

const UNNESTED: u32 = 1 << 30;

struct Event {
    pid: u32,
    tid: u32,
    ts: u64,
    dur: u64,
    /// 0: stage slice, 1: span (a stage slice comes before a span of the same extent).
    rank: u8,
    json: String,
}

/// Writes µs with three decimals from integer ns (exact).
fn us(ns: u64) -> String {
    format!("{}.{:03}", ns / 1000, ns % 1000)
}

fn json_str(s: &str) -> String {
    // Serialising a string cannot fail.
    serde_json::to_string(s).unwrap_or_else(|_| "\"?\"".to_owned())
}

/// Writes the trace of `frames` and the processes' spans to `path`.
pub fn write_chrome_trace(
    path: &Path,
    frames: &[FrameRecord],
    spans_per_process: &[ProcessSpans],
) -> Result<TraceSummary, TelemetryError> {
    let file = File::create(path).map_err(|e| TelemetryError::io(path, e))?;
    let mut w = BufWriter::new(file);
    let summary = write_chrome_trace_to(&mut w, frames, spans_per_process)
        .and_then(|s| w.flush().map(|()| s))
        .map_err(|e| TelemetryError::io(path, e))?;
    Ok(summary)
}

/// Writes the trace to any writer (see the module documentation for its layout).
pub fn write_chrome_trace_to<W: Write>(
    mut w: W,
    frames: &[FrameRecord],
    spans_per_process: &[ProcessSpans],
) -> std::io::Result<TraceSummary> {
    let mut summary = TraceSummary {
        frames: frames.len(),
        ..TraceSummary::default()
    };
    // Processes: stages first (fixed pids), then the others.
    let stage_proc: HashMap<Stage, &ProcessSpans> = spans_per_process
        .iter()
        .filter_map(|p| p.stage.map(|s| (s, p)))
        .fold(HashMap::new(), |mut m, (s, p)| {
            m.entry(s).or_insert(p);
            m
        });
    let mut pids: Vec<(u32, String, u32)> = Vec::new(); // (pid, name, main tid)
    for s in Stage::ALL {
        let pid = s.index() as u32 + 1;
        let tid = stage_proc.get(&s).map_or(pid, |p| p.pid);
        pids.push((pid, s.name().to_owned(), tid));
    }
    let mut proc_pid: Vec<u32> = Vec::with_capacity(spans_per_process.len());
    let mut next_other = 101;
    for p in spans_per_process {
        match p.stage {
            Some(s) => proc_pid.push(s.index() as u32 + 1),
            None => {
                proc_pid.push(next_other);
                pids.push((next_other, p.process.clone(), p.pid));
                next_other += 1;
            }
        }
    }

    let t0 = frames
        .iter()
        .filter_map(FrameRecord::earliest_ns)
        .chain(
            spans_per_process
                .iter()
                .flat_map(|p| p.spans.iter())
                .filter(|s| s.end_ns >= s.start_ns)
                .map(|s| s.start_ns),
        )
        .min()
        .unwrap_or(0);
    let rel = |t: u64| t.saturating_sub(t0);

    let mut events: Vec<Event> = Vec::new();
    // Stage slices, and per (pid, tid) their intervals for the nesting check.
    let mut intervals: HashMap<(u32, u32), Vec<(u64, u64)>> = HashMap::new();
    for (fi, f) in frames.iter().enumerate() {
        let b = f.breakdown();
        let ran: Vec<Stage> = Stage::ALL
            .into_iter()
            .filter(|s| {
                let ok = f.compute_ns(*s).is_some();
                if f.ran(*s) && !ok {
                    summary.inverted_stages += 1;
                }
                ok
            })
            .collect();
        for (k, s) in ran.iter().enumerate() {
            let i = s.index();
            let (pid, _, tid) = pids[i];
            let start = f.stage_start_ns[i];
            let dur = f.stage_end_ns[i] - start;
            let mut args = format!("\"frame_id\":{},\"validity\":{}", f.frame_id, f.validity);
            if let Some(q) = b.stages[i].queue_ns {
                args.push_str(&format!(",\"queue_ns\":{q}"));
            }
            if let Some(t) = b.stages[i].transport_ns {
                args.push_str(&format!(",\"transport_ns\":{t}"));
            }
            let mut flow = String::new();
            if ran.len() > 1 {
                flow = format!(",\"bind_id\":\"0x{:x}\"", fi + 1);
                if k > 0 {
                    flow.push_str(",\"flow_in\":true");
                }
                if k + 1 < ran.len() {
                    flow.push_str(",\"flow_out\":true");
                    summary.flow_links += 1;
                }
            }
            events.push(Event {
                pid,
                tid,
                ts: rel(start),
                dur,
                rank: 0,
                json: format!(
                    "{{\"ph\":\"X\",\"cat\":\"stage\",\"name\":{},\"pid\":{pid},\"tid\":{tid},\"ts\":{},\"dur\":{},\"args\":{{{args}}}{flow}}}",
                    json_str(s.name()),
                    us(rel(start)),
                    us(dur)
                ),
            });
            intervals
                .entry((pid, tid))
                .or_default()
                .push((start, start + dur));
            summary.stage_slices += 1;
        }
    }
    for v in intervals.values_mut() {
        v.sort_unstable();
    }

    // Spans.
    let mut unnested_tids: HashSet<(u32, u32)> = HashSet::new();
    for (p, &pid) in spans_per_process.iter().zip(&proc_pid) {
        let crosses = |tid: u32, a: u64, b: u64| {
            let Some(iv) = intervals.get(&(pid, tid)) else {
                return false;
            };
            // Stage slices starting before the span ends; walk back while they may overlap.
            let upto = iv.partition_point(|(s, _)| *s < b);
            iv[..upto]
                .iter()
                .rev()
                .take_while(|(_, e)| *e > a)
                .any(|&(s, e)| {
                    let partial_left = s < a && a < e && e < b;
                    let partial_right = a < s && s < b && b < e;
                    partial_left || partial_right
                })
        };
        let by_id: HashMap<u64, usize> =
            p.spans.iter().enumerate().map(|(i, s)| (s.id, i)).collect();
        // On a thread with stage slices, a span outside all of them (control's periodic
        // re-sends between frames) would nest in nothing: it moves too.
        let outside = |tid: u32, a: u64, b: u64| {
            let Some(iv) = intervals.get(&(pid, tid)) else {
                return false;
            };
            let upto = iv.partition_point(|(s, _)| *s <= a);
            !iv[..upto].iter().rev().any(|&(_, e)| e >= b)
        };
        let direct: Vec<bool> = p
            .spans
            .iter()
            .map(|s| {
                s.end_ns >= s.start_ns
                    && (crosses(s.tid, s.start_ns, s.end_ns)
                        || outside(s.tid, s.start_ns, s.end_ns))
            })
            .collect();
        let moved = |mut i: usize| {
            // A span moves if it or any ancestor crosses (parents are bounded by the depth).
            for _ in 0..=crate::subscriber::MAX_DEPTH_PUB {
                if direct[i] {
                    return true;
                }
                match by_id.get(&p.spans[i].parent) {
                    Some(&j) if p.spans[i].parent != 0 => i = j,
                    _ => return false,
                }
            }
            false
        };
        for (i, s) in p.spans.iter().enumerate() {
            let Some(dur) = s.end_ns.checked_sub(s.start_ns) else {
                summary.inverted_spans += 1;
                continue;
            };
            let tid = if moved(i) {
                summary.spans_unnested += 1;
                unnested_tids.insert((pid, s.tid | UNNESTED));
                s.tid | UNNESTED
            } else {
                s.tid
            };
            let mut args = format!("\"target\":{},\"span_id\":{}", json_str(&s.target), s.id);
            if let Some((k, v)) = &s.arg {
                args.push_str(&format!(",{}:{v}", json_str(k)));
            }
            events.push(Event {
                pid,
                tid,
                ts: rel(s.start_ns),
                dur,
                rank: 1,
                json: format!(
                    "{{\"ph\":\"X\",\"cat\":\"span\",\"name\":{},\"pid\":{pid},\"tid\":{tid},\"ts\":{},\"dur\":{},\"args\":{{{args}}}}}",
                    json_str(&s.name),
                    us(rel(s.start_ns)),
                    us(dur)
                ),
            });
            summary.spans += 1;
        }
    }
    // Parents before children at equal start: longer first, stage slices before spans.
    events.sort_by(|a, b| {
        (a.pid, a.tid, a.ts, std::cmp::Reverse(a.dur), a.rank).cmp(&(
            b.pid,
            b.tid,
            b.ts,
            std::cmp::Reverse(b.dur),
            b.rank,
        ))
    });

    w.write_all(b"{\"traceEvents\":[\n")?;
    let mut first = true;
    let mut line = |w: &mut W, s: &str| -> std::io::Result<()> {
        if !first {
            w.write_all(b",\n")?;
        }
        first = false;
        w.write_all(s.as_bytes())
    };
    for (pid, name, tid) in &pids {
        line(
            &mut w,
            &format!(
                "{{\"ph\":\"M\",\"name\":\"process_name\",\"pid\":{pid},\"tid\":{tid},\"args\":{{\"name\":{}}}}}",
                json_str(name)
            ),
        )?;
        line(
            &mut w,
            &format!(
                "{{\"ph\":\"M\",\"name\":\"process_sort_index\",\"pid\":{pid},\"tid\":{tid},\"args\":{{\"sort_index\":{pid}}}}}"
            ),
        )?;
        line(
            &mut w,
            &format!(
                "{{\"ph\":\"M\",\"name\":\"thread_name\",\"pid\":{pid},\"tid\":{tid},\"args\":{{\"name\":{}}}}}",
                json_str(&format!("{name} main"))
            ),
        )?;
    }
    let mut unnested: Vec<_> = unnested_tids.into_iter().collect();
    unnested.sort_unstable();
    for (pid, tid) in unnested {
        line(
            &mut w,
            &format!(
                "{{\"ph\":\"M\",\"name\":\"thread_name\",\"pid\":{pid},\"tid\":{tid},\"args\":{{\"name\":\"{} unnested\"}}}}",
                tid & !UNNESTED
            ),
        )?;
    }
    for e in &events {
        line(&mut w, &e.json)?;
    }
    w.write_all(b"\n]}\n")?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SpanEvent;

    fn frame(id: u64, base: u64) -> FrameRecord {
        let mut f = FrameRecord {
            frame_id: id,
            sensor_time_ns: base,
            ..FrameRecord::default()
        };
        for s in Stage::ALL {
            let i = s.index() as u64;
            f.stage_start_ns[s.index()] = base + 1000 * i + 1;
            f.stage_end_ns[s.index()] = base + 1000 * i + 501;
            f.publish_ns[s.index()] = base + 1000 * i + 600;
        }
        f
    }

    fn span(id: u64, parent: u64, name: &str, start: u64, end: u64, tid: u32) -> SpanEvent {
        SpanEvent {
            id,
            parent,
            name: name.into(),
            target: "aligndrive_model".into(),
            start_ns: start,
            end_ns: end,
            tid,
            arg: None,
        }
    }

    #[test]
    fn layout_flows_and_unnested_spans() {
        let frames = [frame(1, 10_000), frame(2, 20_000)];
        let perception = ProcessSpans {
            process: "perception".into(),
            stage: Some(Stage::Perception),
            pid: 77,
            dropped: 0,
            spans: vec![
                span(1, 2, "backbone", 11_100, 11_200, 77),
                span(2, 0, "perception", 11_050, 11_400, 77),
                // Crosses the end of frame 2's perception slice (21_001..21_501), so it and
                // its child move to the unnested thread.
                span(3, 4, "child", 21_450, 21_460, 77),
                span(4, 0, "late", 21_400, 21_600, 77),
                span(5, 0, "inverted", 5, 4, 77),
                // Between frames 1 and 2 on the main thread: inside no stage slice.
                span(6, 0, "between", 15_000, 15_100, 77),
            ],
        };
        let launcher = ProcessSpans {
            process: "launcher".into(),
            stage: None,
            pid: 5,
            dropped: 0,
            spans: vec![span(1, 0, "merge", 30_000, 30_100, 5)],
        };
        let mut out = Vec::new();
        let s = write_chrome_trace_to(&mut out, &frames, &[perception, launcher]).unwrap();
        assert_eq!(
            s,
            TraceSummary {
                frames: 2,
                stage_slices: 12,
                flow_links: 10,
                spans: 6,
                spans_unnested: 3,
                inverted_stages: 0,
                inverted_spans: 1,
            }
        );
        let v: serde_json::Value = serde_json::from_slice(&out).unwrap();
        let ev = v["traceEvents"].as_array().unwrap();
        let stage = |name: &str| {
            ev.iter()
                .filter(|e| e["cat"] == "stage" && e["name"] == name)
                .collect::<Vec<_>>()
        };
        // Perception of frame 1: 10_000 + 1001 ns after t0 = 10_000.
        let p = stage("perception");
        assert_eq!(p[0]["ts"].as_f64().unwrap(), 1.001);
        assert_eq!(p[0]["dur"].as_f64().unwrap(), 0.5);
        assert_eq!(p[0]["tid"], 77);
        assert_eq!(p[0]["flow_in"], true);
        assert_eq!(p[0]["flow_out"], true);
        assert!(stage("sensor")[0].get("flow_in").is_none());
        assert!(stage("vehicle")[1].get("flow_out").is_none());
        assert_eq!(stage("vehicle")[1]["bind_id"], "0x2");
        let unnested: Vec<_> = ev
            .iter()
            .filter(|e| e["tid"] == (77 | UNNESTED) && e["ph"] == "X")
            .map(|e| e["name"].as_str().unwrap_or(""))
            .collect();
        assert_eq!(unnested.len(), 3, "{unnested:?}");
        assert!(ev.iter().any(|e| e["name"] == "process_name"
            && e["pid"] == 101
            && e["args"]["name"] == "launcher"));
    }

    #[test]
    fn inverted_stages_are_skipped() {
        let mut f = frame(1, 1000);
        f.stage_end_ns[2] = f.stage_start_ns[2] - 1;
        let mut out = Vec::new();
        let s = write_chrome_trace_to(&mut out, &[f], &[]).unwrap();
        assert_eq!((s.stage_slices, s.inverted_stages, s.flow_links), (5, 1, 4));
    }
}
