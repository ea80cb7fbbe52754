//! Text renderings of the statistics: the end-of-run table and the live `aligndrive top` view.

use aligndrive_table::{Align, TextTable};

use aligndrive_contracts::messages::{MAX_INPUTS, ProcState, ProcessRow, StageHealth};
use aligndrive_contracts::{STAGES, Stage};

use crate::{Metric, StageStats, StatsTable};

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

/// p50, p99 and max of `s` (ms), or three `-` when empty.
fn cells(s: &StageStats) -> [String; 3] {
    if s.count == 0 {
        ["-", "-", "-"].map(str::to_owned)
    } else {
        [s.p50_ns, s.p99_ns, s.max_ns].map(|v| format!("{:.3}", ms(v)))
    }
}

/// The end-to-end table: per stage, p50/p99/max (ms) of queueing, compute and transport, and
/// the end-to-end latency.
pub fn render_table(stats: &StatsTable) -> String {
    let mut t = TextTable::plain([
        "stage",
        "queue p50",
        "p99",
        "max",
        "compute p50",
        "p99",
        "max",
        "transport p50",
        "p99",
        "max",
        "n",
    ])
    .right_from(1);
    for stage in Stage::ALL {
        let mut row = vec![stage.name().to_owned()];
        for m in [Metric::Queue, Metric::Compute, Metric::Transport] {
            row.extend(cells(stats.get(m, stage)));
        }
        row.push(stats.get(Metric::Compute, stage).count.to_string());
        t.row(row);
    }
    let mut row = vec![
        "end-to-end".to_owned(),
        String::new(),
        String::new(),
        String::new(),
    ];
    row.extend(cells(&stats.end_to_end));
    row.extend([String::new(), String::new(), String::new()]);
    row.push(stats.end_to_end.count.to_string());
    t.row(row);
    format!(
        "latency over the last {} of {} frames (ms)\n{t}",
        stats.window.min(stats.frames),
        stats.frames
    )
}

fn stats_value(s: &StageStats) -> serde_json::Value {
    serde_json::json!({
        "p50_ns": s.p50_ns,
        "p99_ns": s.p99_ns,
        "max_ns": s.max_ns,
        "count": s.count,
    })
}

/// The table as JSON (`aligndrive run --stats-json`): `frames`, `window`, `end_to_end` and per
/// stage name `queue` / `compute` / `transport`, each `{p50_ns, p99_ns, max_ns, count}`.
pub fn stats_json(stats: &StatsTable) -> serde_json::Value {
    let stages: serde_json::Map<String, serde_json::Value> = Stage::ALL
        .into_iter()
        .map(|s| {
            (
                s.name().to_owned(),
                serde_json::json!({
                    "queue": stats_value(stats.get(Metric::Queue, s)),
                    "compute": stats_value(stats.get(Metric::Compute, s)),
                    "transport": stats_value(stats.get(Metric::Transport, s)),
                }),
            )
        })
        .collect();
    serde_json::json!({
        "frames": stats.frames,
        "window": stats.window,
        "end_to_end": stats_value(&stats.end_to_end),
        "stages": stages,
    })
}

fn opt_ms(s: &StageStats, v: u64) -> String {
    if s.count == 0 {
        "-".to_owned()
    } else {
        format!("{:.3}", ms(v))
    }
}

/// How long ago `t_ns` was, compactly (`-` for never).
fn ago(now_ns: u64, t_ns: u64) -> String {
    if t_ns == 0 {
        return "-".to_owned();
    }
    let s = now_ns.saturating_sub(t_ns) as f64 / 1e9;
    if s < 100.0 {
        format!("{s:.1}s")
    } else {
        format!("{:.0}m", s / 60.0)
    }
}

/// The inputs of one stage: `producer:up|DOWN rate ok|bad` each.
fn inputs_cell(h: &StageHealth) -> String {
    let n = (h.n_inputs as usize).min(MAX_INPUTS);
    let cells: Vec<String> = h.inputs[..n]
        .iter()
        .map(|i| {
            format!(
                "{}:{} {:.1}Hz {}",
                Stage::from_index(i.producer as usize).map_or("?", Stage::name),
                if i.alive == 1 { "up" } else { "DOWN" },
                i.rate_hz,
                if i.valid == 1 { "ok" } else { "bad" }
            )
        })
        .collect();
    if cells.is_empty() {
        "-".to_owned()
    } else {
        cells.join(", ")
    }
}

/// The live view (`aligndrive top`): per stage, the launcher's process-table row (pid, state,
/// restarts, last exit), the last deadline miss the process reported (how long ago), the
/// compute p50/p99/max and queueing/transport p99 of control's statistics, the samples in the
/// window and each input's liveness (alive, measured rate, valid) from the stage's health;
/// then the end-to-end line. `rows` are the launcher's rows (any order; rows of unknown stages
/// are skipped), `health` the stages' last health reports (indexed by stage), `now_ns`
/// CLOCK_MONOTONIC.
pub fn render_top(
    rows: &[ProcessRow],
    health: &[Option<StageHealth>; STAGES],
    stats: &StatsTable,
    now_ns: u64,
) -> String {
    let mut by_stage: [Option<&ProcessRow>; STAGES] = [None; STAGES];
    for r in rows {
        if let Some(s) = Stage::from_index(r.stage as usize) {
            by_stage[s.index()] = Some(r);
        }
    }
    let mut t = TextTable::plain([
        "STAGE", "PID", "STATE", "RST", "EXIT", "MISS", "p50", "p99", "max", "q.p99", "t.p99", "n",
        "INPUTS",
    ])
    .right_from(1);
    t.set_align(2, Align::Left);
    t.set_align(12, Align::Left);
    for stage in Stage::ALL {
        let h = health[stage.index()].as_ref();
        let (pid, state, restarts, exit, miss) = match by_stage[stage.index()] {
            Some(r) => (
                if r.pid == 0 {
                    "-".to_owned()
                } else {
                    r.pid.to_string()
                },
                ProcState::from_code(r.state).name(),
                r.restarts.to_string(),
                match (r.exit_code, r.exit_signal) {
                    (_, sig) if sig != 0 => format!("s{sig}"),
                    (-1, _) => "-".to_owned(),
                    (c, _) => c.to_string(),
                },
                ago(
                    now_ns,
                    r.last_deadline_miss_ns
                        .max(h.map_or(0, |h| h.last_deadline_miss_ns)),
                ),
            ),
            None => (
                "-".into(),
                "unknown",
                "-".into(),
                "-".into(),
                ago(now_ns, h.map_or(0, |h| h.last_deadline_miss_ns)),
            ),
        };
        let c = stats.get(Metric::Compute, stage);
        let q = stats.get(Metric::Queue, stage);
        let tr = stats.get(Metric::Transport, stage);
        t.row([
            stage.name().to_owned(),
            pid,
            state.to_owned(),
            restarts,
            exit,
            miss,
            opt_ms(c, c.p50_ns),
            opt_ms(c, c.p99_ns),
            opt_ms(c, c.max_ns),
            opt_ms(q, q.p99_ns),
            opt_ms(tr, tr.p99_ns),
            c.count.to_string(),
            h.map_or_else(|| "-".to_owned(), inputs_cell),
        ]);
    }
    let e = &stats.end_to_end;
    t.row([
        "end-to-end".to_owned(),
        String::new(),
        String::new(),
        String::new(),
        String::new(),
        String::new(),
        opt_ms(e, e.p50_ns),
        opt_ms(e, e.p99_ns),
        opt_ms(e, e.max_ns),
        String::new(),
        String::new(),
        e.count.to_string(),
    ]);
    format!(
        "aligndrive top: {} frames, window {} (ms; q/t: queue/transport p99; MISS: last deadline miss)\n{t}",
        stats.frames, stats.window
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::StatsWindow;

    #[test]
    fn table_and_top_show_every_stage() {
        let mut w = StatsWindow::new(4);
        w.record(Metric::Compute, Stage::Perception, 12_345_678);
        w.record(Metric::Queue, Stage::Perception, 500_000);
        w.record_end_to_end(40_000_000);
        let t = w.table();
        let table = render_table(&t);
        for s in Stage::ALL {
            assert!(table.contains(s.name()));
        }
        assert!(table.contains("12.346"), "{table}");
        assert!(table.contains("40.000"));
        let rows = [ProcessRow {
            stage: Stage::Perception as u32,
            pid: 4242,
            state: ProcState::Ready as u32,
            restarts: 1,
            exit_code: -1,
            ..ProcessRow::default()
        }];
        let mut health: [Option<StageHealth>; STAGES] = [None; STAGES];
        let mut h = StageHealth {
            n_inputs: 1,
            last_deadline_miss_ns: 7_000_000_000,
            ..StageHealth::default()
        };
        h.inputs[0].producer = Stage::Sensor as u32;
        h.inputs[0].alive = 1;
        h.inputs[0].valid = 1;
        h.inputs[0].rate_hz = 5.0;
        health[Stage::Perception.index()] = Some(h);
        let top = render_top(&rows, &health, &t, 9_500_000_000);
        let line = top.lines().find(|l| l.starts_with("perception")).unwrap();
        assert!(line.contains("4242") && line.contains("ready") && line.contains("12.346"));
        assert!(line.contains("0.500"), "{line}");
        assert!(line.contains(" 2.5s "), "{line}");
        assert!(line.contains("sensor:up 5.0Hz ok"), "{line}");
        let vehicle = top.lines().find(|l| l.starts_with("vehicle")).unwrap();
        assert!(vehicle.contains("unknown"));
        let j = stats_json(&t);
        assert_eq!(j["stages"]["perception"]["compute"]["p50_ns"], 12_345_678);
        assert_eq!(j["stages"]["perception"]["queue"]["count"], 1);
        assert_eq!(j["end_to_end"]["max_ns"], 40_000_000);
    }
}
