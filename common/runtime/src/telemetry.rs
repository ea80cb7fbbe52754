//! The process side of latency tracing: the frame log (the stamps of every frame this process
//! sent, dumped next to its spans for `aligndrive run --trace`) and the merge of the logs of
//! every process into one [`FrameRecord`] per frame.
//!
//! The log is allocated once, when tracing is on; recording a frame is a copy into it.

use std::collections::BTreeMap;
use std::io::{BufRead, BufWriter, Write};
use std::path::{Path, PathBuf};

use aligndrive_config::Config;
use aligndrive_contracts::{FrameHeader, STAGES, Stage, Topic};
use aligndrive_ipc::{FixedPublisher, Ipc, PortError, SendError};
use aligndrive_telemetry::{FrameRecord, StatsTable, StatsWindow};

/// Frames one process logs at most (≈ 27 min at 10 Hz; ≈ 170 bytes each). Later frames are
/// counted as dropped.
pub const FRAME_LOG_CAPACITY: usize = 16_384;

/// Why a frame log could not be written or read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FrameLogError {
    /// File system error.
    #[error("frame log {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A line is not a frame record.
    #[error("frame log {path}, line {line}: {detail}")]
    Format {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        detail: String,
    },
}

/// The dump file of `process`'s frame log in the trace directory.
pub fn frames_file_name(process: &str) -> String {
    format!("{process}.frames.jsonl")
}

/// The stamps of the frames one process sent, one record per frame id (repeats of the same
/// frame, as control's and the vehicle's periodic outputs carry, keep the first).
#[derive(Debug)]
pub struct FrameLog {
    records: Vec<FrameRecord>,
    last_frame: Option<u64>,
    dropped: u64,
}

impl FrameLog {
    /// A log of at most `capacity` frames (allocated now).
    pub fn new(capacity: usize) -> Self {
        Self {
            records: Vec::with_capacity(capacity),
            last_frame: None,
            dropped: 0,
        }
    }

    /// Records the header of a sent sample (no allocation).
    pub fn record(&mut self, h: &FrameHeader) {
        if self.last_frame == Some(h.frame_id) {
            return;
        }
        self.last_frame = Some(h.frame_id);
        if self.records.len() < self.records.capacity() {
            self.records.push(FrameRecord::from_header(h));
        } else {
            self.dropped += 1;
        }
    }

    /// Frames recorded.
    pub fn records(&self) -> &[FrameRecord] {
        &self.records
    }

    /// Frames that did not fit.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Writes the log to `<dir>/<process>.frames.jsonl` (one JSON object per frame).
    pub fn dump(&self, dir: &Path, process: &str) -> Result<PathBuf, FrameLogError> {
        let path = dir.join(frames_file_name(process));
        let io = |source| FrameLogError::Io {
            path: path.clone(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(io)?;
        let mut w = BufWriter::new(std::fs::File::create(&path).map_err(io)?);
        for r in &self.records {
            let v = serde_json::json!({
                "frame_id": r.frame_id,
                "sensor_time_ns": r.sensor_time_ns,
                "stage_start_ns": r.stage_start_ns,
                "stage_end_ns": r.stage_end_ns,
                "publish_ns": r.publish_ns,
                "validity": r.validity,
            });
            writeln!(w, "{v}").map_err(io)?;
        }
        w.flush().map_err(io)?;
        Ok(path)
    }
}

fn parse_line(line: &str) -> Result<FrameRecord, String> {
    let v: serde_json::Value = serde_json::from_str(line).map_err(|e| e.to_string())?;
    let int = |k: &str| v[k].as_u64().ok_or_else(|| format!("`{k}` missing"));
    let arr = |k: &str| -> Result<[u64; STAGES], String> {
        let a = v[k].as_array().ok_or_else(|| format!("`{k}` missing"))?;
        if a.len() != STAGES {
            return Err(format!("`{k}` has {} entries, want {STAGES}", a.len()));
        }
        let mut out = [0u64; STAGES];
        for (o, x) in out.iter_mut().zip(a) {
            *o = x
                .as_u64()
                .ok_or_else(|| format!("`{k}` holds a non-integer"))?;
        }
        Ok(out)
    };
    Ok(FrameRecord {
        frame_id: int("frame_id")?,
        sensor_time_ns: int("sensor_time_ns")?,
        stage_start_ns: arr("stage_start_ns")?,
        stage_end_ns: arr("stage_end_ns")?,
        publish_ns: arr("publish_ns")?,
        validity: int("validity")? as u32,
    })
}

/// Reads one frame log.
pub fn read_frame_log(path: &Path) -> Result<Vec<FrameRecord>, FrameLogError> {
    let f = std::fs::File::open(path).map_err(|source| FrameLogError::Io {
        path: path.to_owned(),
        source,
    })?;
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line.map_err(|source| FrameLogError::Io {
            path: path.to_owned(),
            source,
        })?;
        if line.trim().is_empty() {
            continue;
        }
        out.push(parse_line(&line).map_err(|detail| FrameLogError::Format {
            path: path.to_owned(),
            line: i + 1,
            detail,
        })?);
    }
    Ok(out)
}

/// Makes `from`'s stamps and publish time of `stage` authoritative in `into`: a process's own
/// log is the truth about its own stage (a downstream copy may come from a repeat, e.g. a
/// vehicle step under one of control's periodic re-sends).
pub fn take_own_stamps(into: &mut FrameRecord, from: &FrameRecord, stage: Stage) {
    let i = stage.index();
    if from.stage_end_ns[i] != 0 {
        into.stage_start_ns[i] = from.stage_start_ns[i];
        into.stage_end_ns[i] = from.stage_end_ns[i];
    }
    if from.publish_ns[i] != 0 {
        into.publish_ns[i] = from.publish_ns[i];
    }
}

/// Reads every `*.frames.jsonl` of `dir` and merges them by frame id, in frame order; each
/// stage's stamps come from its own process's log when it has them.
pub fn read_frame_logs(dir: &Path) -> Result<Vec<FrameRecord>, FrameLogError> {
    let entries = std::fs::read_dir(dir).map_err(|source| FrameLogError::Io {
        path: dir.to_owned(),
        source,
    })?;
    let mut by_frame: BTreeMap<u64, FrameRecord> = BTreeMap::new();
    for e in entries {
        let path = e
            .map_err(|source| FrameLogError::Io {
                path: dir.to_owned(),
                source,
            })?
            .path();
        let is_log = path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.ends_with(".frames.jsonl") && !n.starts_with('.'));
        if !is_log {
            continue;
        }
        let own = path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_suffix(".frames.jsonl"))
            .and_then(stage_of);
        for r in read_frame_log(&path)? {
            let m = by_frame
                .entry(r.frame_id)
                .and_modify(|m| m.absorb(&r))
                .or_insert(r);
            if let Some(s) = own {
                take_own_stamps(m, &r, s);
            }
        }
    }
    Ok(by_frame.into_values().collect())
}

/// Control's live statistics: a [`StatsWindow`] fed with one [`FrameRecord`] per fresh plan
/// (the plan header carries every upstream stamp and publish time; the command header adds
/// control's own), so queueing, compute and transport are known for every stage up to control,
/// published as a [`StatsTable`] on [`Topic::Stats`] at the health rate.
pub struct LiveStats {
    window: StatsWindow,
    publisher: FixedPublisher<StatsTable>,
    period_ns: u64,
    last_ns: u64,
}

impl std::fmt::Debug for LiveStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveStats").finish_non_exhaustive()
    }
}

impl LiveStats {
    /// The window (`[telemetry] stats_window` frames) and its publisher.
    pub fn new(ipc: &Ipc, cfg: &Config) -> Result<Self, PortError> {
        Ok(Self {
            window: StatsWindow::new(cfg.telemetry.stats_window),
            publisher: FixedPublisher::new(ipc, Topic::Stats)?,
            period_ns: (1e9 / f64::from(cfg.runtime.health_hz)) as u64,
            last_ns: 0,
        })
    }

    /// Records the frame of `plan` as commanded by `command` (no allocation).
    pub fn record(&mut self, plan: &FrameHeader, command: &FrameHeader) {
        let mut r = FrameRecord::from_header(plan);
        r.merge(command);
        self.window.record_frame(&r);
    }

    /// Publishes the table if its period passed (`force`: now).
    pub fn maybe_publish(&mut self, now_ns: u64, force: bool) -> Result<(), SendError> {
        if !force && now_ns.saturating_sub(self.last_ns) < self.period_ns {
            return Ok(());
        }
        self.last_ns = now_ns;
        let mut h = FrameHeader::new(Stage::Control, 0, now_ns);
        h.publish_time_ns = now_ns;
        self.publisher.publish(&h, self.window.table())?;
        Ok(())
    }
}

/// The stage whose stamps a process writes, from its dump name (`perception`), if any.
pub fn stage_of(process: &str) -> Option<Stage> {
    Stage::from_name(process)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stats_topic_carries_a_stats_table() {
        assert_eq!(
            size_of::<StatsTable>(),
            aligndrive_contracts::messages::STATS_TABLE_BYTES
        );
    }

    #[test]
    fn logs_keep_one_record_per_frame_and_merge_across_processes() {
        let dir = std::env::temp_dir().join(format!("aligndrive-framelog-{}", std::process::id()));
        let mut sensor = FrameLog::new(4);
        let mut control = FrameLog::new(4);
        for f in 0..3u64 {
            let mut h = FrameHeader::new(Stage::Sensor, f, 1000 + f);
            h.stage_start_ns[0] = 1000 + f;
            h.stage_end_ns[0] = 1010 + f;
            h.publish_time_ns = 1011 + f;
            sensor.record(&h);
            let mut c = FrameHeader::new(Stage::Control, 0, 0);
            c.inherit(&h);
            c.stage_start_ns[4] = 2000 + f;
            c.stage_end_ns[4] = 2005 + f;
            c.publish_time_ns = 2006 + f;
            control.record(&c);
            control.record(&c); // a periodic repeat of the same frame
        }
        assert_eq!(control.records().len(), 3);
        sensor.dump(&dir, "sensor").unwrap();
        control.dump(&dir, "control").unwrap();
        let merged = read_frame_logs(&dir).unwrap();
        assert_eq!(merged.len(), 3);
        let r = merged[1];
        assert_eq!(
            (r.frame_id, r.publish_ns[0], r.publish_ns[4]),
            (1, 1012, 2007)
        );
        assert_eq!(r.compute_ns(Stage::Control), Some(5));
        assert_eq!(r.breakdown().stages[4].transport_ns, Some(1));
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn a_stage_s_own_log_wins_over_downstream_copies() {
        let dir =
            std::env::temp_dir().join(format!("aligndrive-framelog-own-{}", std::process::id()));
        let mut c = FrameHeader::new(Stage::Control, 4, 100);
        c.stage_start_ns[4] = 2000;
        c.stage_end_ns[4] = 2005;
        c.publish_time_ns = 2006;
        // The vehicle followed a later re-send of frame 4: other control stamps.
        let mut resend = c;
        resend.stage_start_ns[4] = 2500;
        resend.stage_end_ns[4] = 2501;
        resend.publish_time_ns = 2502;
        let mut v = FrameHeader::new(Stage::Vehicle, 0, 0);
        v.inherit(&resend);
        v.stage_start_ns[5] = 2600;
        v.stage_end_ns[5] = 2601;
        v.publish_time_ns = 2602;
        for (name, h) in [("vehicle", v), ("control", c)] {
            let mut log = FrameLog::new(1);
            log.record(&h);
            log.dump(&dir, name).unwrap();
        }
        let r = read_frame_logs(&dir).unwrap()[0];
        assert_eq!(
            (r.stage_start_ns[4], r.stage_end_ns[4], r.publish_ns[4]),
            (2000, 2005, 2006)
        );
        assert_eq!(r.stage_end_ns[5], 2601);
        let _ = std::fs::remove_dir_all(dir);
    }
}
