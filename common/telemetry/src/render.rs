//! Text renderings of the statistics: the end-of-run table and the live `aligndrive top` view.

use std::fmt::Write as _;

use aligndrive_contracts::messages::{ProcState, ProcessRow};
use aligndrive_contracts::{STAGES, Stage};

use crate::{Metric, StageStats, StatsTable};

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

fn cell(s: &StageStats) -> String {
    if s.count == 0 {
        format!("{:>26}", "-")
    } else {
        format!(
            "{:>8.3} {:>8.3} {:>8.3}",
            ms(s.p50_ns),
            ms(s.p99_ns),
            ms(s.max_ns)
        )
    }
}

/// The end-of-run table: per stage, p50/p99/max (ms) of queueing, compute and transport, and
/// the end-to-end latency.
pub fn render_table(stats: &StatsTable) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "latency over the last {} of {} frames (ms: p50 p99 max)",
        stats.window.min(stats.frames),
        stats.frames
    );
    let _ = writeln!(
        out,
        "{:<13} {:>26} {:>26} {:>26} {:>7}",
        "stage", "queue", "compute", "transport", "n"
    );
    for stage in Stage::ALL {
        let _ = writeln!(
            out,
            "{:<13} {} {} {} {:>7}",
            stage.name(),
            cell(stats.get(Metric::Queue, stage)),
            cell(stats.get(Metric::Compute, stage)),
            cell(stats.get(Metric::Transport, stage)),
            stats.get(Metric::Compute, stage).count
        );
    }
    let _ = writeln!(
        out,
        "{:<13} {:>26} {} {:>26} {:>7}",
        "end-to-end",
        "",
        cell(&stats.end_to_end),
        "",
        stats.end_to_end.count
    );
    out
}

/// The live view (`aligndrive top`): the process table (pid, state, restarts, last exit)
/// beside each stage's compute and queueing tails, then the end-to-end line. `rows` are the
/// launcher's process-table rows (any order; rows of unknown stages are skipped).
pub fn render_top(rows: &[ProcessRow], stats: &StatsTable) -> String {
    let mut by_stage: [Option<&ProcessRow>; STAGES] = [None; STAGES];
    for r in rows {
        if let Some(s) = Stage::from_index(r.stage as usize) {
            by_stage[s.index()] = Some(r);
        }
    }
    let mut out = String::new();
    let _ = writeln!(
        out,
        "aligndrive top: {} frames, window {} (ms)",
        stats.frames, stats.window
    );
    let _ = writeln!(
        out,
        "{:<13} {:>7} {:<10} {:>3} {:>5} {:>8} {:>8} {:>8} {:>8} {:>7}",
        "STAGE", "PID", "STATE", "RST", "EXIT", "p50", "p99", "max", "q.p99", "n"
    );
    for stage in Stage::ALL {
        let (pid, state, restarts, exit) = match by_stage[stage.index()] {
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
            ),
            None => ("-".into(), "unknown", "-".into(), "-".into()),
        };
        let c = stats.get(Metric::Compute, stage);
        let q = stats.get(Metric::Queue, stage);
        let opt = |count: u64, v: u64| {
            if count == 0 {
                "-".to_owned()
            } else {
                format!("{:.3}", ms(v))
            }
        };
        let _ = writeln!(
            out,
            "{:<13} {:>7} {:<10} {:>3} {:>5} {:>8} {:>8} {:>8} {:>8} {:>7}",
            stage.name(),
            pid,
            state,
            restarts,
            exit,
            opt(c.count, c.p50_ns),
            opt(c.count, c.p99_ns),
            opt(c.count, c.max_ns),
            opt(q.count, q.p99_ns),
            c.count
        );
    }
    let e = &stats.end_to_end;
    let _ = writeln!(
        out,
        "{:<13} {:>7} {:<10} {:>3} {:>5} {:>8} {:>8} {:>8} {:>8} {:>7}",
        "end-to-end",
        "",
        "",
        "",
        "",
        if e.count == 0 {
            "-".into()
        } else {
            format!("{:.3}", ms(e.p50_ns))
        },
        if e.count == 0 {
            "-".into()
        } else {
            format!("{:.3}", ms(e.p99_ns))
        },
        if e.count == 0 {
            "-".into()
        } else {
            format!("{:.3}", ms(e.max_ns))
        },
        "",
        e.count
    );
    out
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
        let top = render_top(&rows, &t);
        let line = top.lines().find(|l| l.starts_with("perception")).unwrap();
        assert!(line.contains("4242") && line.contains("ready") && line.contains("12.346"));
        assert!(line.contains("0.500"), "{line}");
        let vehicle = top.lines().find(|l| l.starts_with("vehicle")).unwrap();
        assert!(vehicle.contains("unknown"));
    }
}
