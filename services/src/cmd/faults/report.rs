//! The JSON record of a real matrix run: the commit, the date, the machine, the configuration,
//! the wall time and every cell's result.

use aligndrive_faults::CellResult;

use super::MatrixOptions;

/// The report of a real run: the commit (`-dirty` with uncommitted changes), the date, the
/// machine, the configuration, the wall time and every cell's result (retries included).
pub fn report_json(opts: &MatrixOptions, results: &[CellResult], wall_s: f64) -> serde_json::Value {
    serde_json::json!({
        "commit": commit(),
        "date_utc": utc_now(),
        "machine": machine(),
        "config": opts.config_path.as_ref().map(|p| p.display().to_string()),
        "parallel": opts.parallel,
        "wall_s": wall_s.round(),
        "cells": results,
    })
}

/// Now as `YYYY-MM-DDTHH:MM:SSZ` (for the report).
fn utc_now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// The machine the matrix ran on: host name, CPU model and count, memory.
fn machine() -> String {
    let read = |p: &str| std::fs::read_to_string(p).unwrap_or_default();
    let host = read("/proc/sys/kernel/hostname").trim().to_string();
    let cpuinfo = read("/proc/cpuinfo");
    let model = cpuinfo
        .lines()
        .find_map(|l| l.strip_prefix("model name"))
        .and_then(|l| l.split(':').nth(1))
        .map_or("unknown CPU", str::trim)
        .to_string();
    let cpus = std::thread::available_parallelism().map_or(0, |n| n.get());
    let mem_kb: u64 = read("/proc/meminfo")
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))
        .and_then(|l| l.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(0);
    format!(
        "{host}: {cpus} x {model}, {:.0} GiB",
        mem_kb as f64 / (1024.0 * 1024.0)
    )
}

/// The commit of the working directory (`git rev-parse HEAD`, `unknown` outside a checkout),
/// with `-dirty` when it has uncommitted changes.
fn commit() -> String {
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match git(&["rev-parse", "HEAD"]) {
        Some(h) => {
            let dirty = git(&["status", "--porcelain", "--untracked-files=no"])
                .is_some_and(|s| !s.is_empty());
            if dirty { format!("{h}-dirty") } else { h }
        }
        None => "unknown".into(),
    }
}
