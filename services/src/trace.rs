//! `aligndrive run --trace FILE`: the children record spans and frame stamps into a parts
//! directory next to FILE; at exit the launcher merges the frame logs by frame id and writes
//! one Chrome trace (Perfetto) with every process's spans.

use std::path::{Path, PathBuf};

use aligndrive_telemetry::{TraceSummary, read_trace_dir, write_chrome_trace};

/// The parts directory of a trace file (`run.trace.json` → `run.trace.json.parts`).
pub fn parts_dir(trace: &Path) -> PathBuf {
    let mut name = trace.as_os_str().to_owned();
    name.push(".parts");
    PathBuf::from(name)
}

/// Creates an empty parts directory (the dumps of an earlier run are removed).
pub fn prepare(dir: &Path) -> anyhow::Result<()> {
    if dir.exists() {
        for e in std::fs::read_dir(dir)? {
            let p = e?.path();
            let ours = p
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.ends_with(".spans.jsonl") || n.ends_with(".frames.jsonl"));
            if ours {
                std::fs::remove_file(p)?;
            }
        }
    }
    std::fs::create_dir_all(dir)?;
    Ok(())
}

/// Merges the dumps of `dir` and writes the trace to `trace`.
pub fn write(trace: &Path, dir: &Path) -> anyhow::Result<TraceSummary> {
    let frames = aligndrive_runtime::telemetry::read_frame_logs(dir)?;
    let spans = read_trace_dir(dir)?;
    Ok(write_chrome_trace(trace, &frames, &spans)?)
}
