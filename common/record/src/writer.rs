//! The MCAP side of the recorder: one channel per topic with its contract schema, the
//! configuration and the counters as metadata, a size limit that rotates to the next file or
//! stops, and an optional write-rate limit (a slow disk on purpose: the recorder's tests show
//! that the pipeline does not notice).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::queue::TopicCounters;
use crate::{RecordError, metadata};

/// One channel of a recording.
#[derive(Debug, Clone)]
pub struct ChannelSpec {
    /// The key the counters use (`longitudinal/plan`, `scene`).
    pub key: String,
    /// MCAP topic.
    pub topic: String,
    /// Schema name.
    pub schema_name: String,
    /// Schema encoding.
    pub schema_encoding: String,
    /// Schema data.
    pub schema: String,
    /// Message encoding.
    pub message_encoding: String,
}

/// What the recorder does when a file reaches the size limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LimitAction {
    /// Close the file and go on in the next one (`run.1.mcap`, `run.2.mcap`, ...).
    Rotate,
    /// Close the file and drop (and count) every later sample.
    Stop,
}

/// Bytes a file holds besides the messages' data: schemas, channels, metadata and the
/// summary section (kept free under the limit).
const FIXED_RESERVE: u64 = 256 * 1024;
/// Bytes of record and index overhead per message (a message record and its index entry).
const PER_MESSAGE: u64 = 64;

/// A file writer that holds its throughput at or below `rate` bytes per second.
#[derive(Debug)]
pub struct RateLimited<W> {
    inner: W,
    rate: Option<u64>,
    start: Instant,
    written: u64,
}

impl<W> RateLimited<W> {
    /// Wraps `inner`; `rate` None: no limit.
    pub fn new(inner: W, rate: Option<u64>) -> Self {
        Self {
            inner,
            rate,
            start: Instant::now(),
            written: 0,
        }
    }
}

impl<W: Write> Write for RateLimited<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.written += n as u64;
        if let Some(r) = self.rate.filter(|r| *r > 0) {
            let due = Duration::from_secs_f64(self.written as f64 / r as f64);
            if let Some(wait) = due.checked_sub(self.start.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl<W: Seek> Seek for RateLimited<W> {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(pos)
    }
}

type Mcap = mcap::Writer<BufWriter<RateLimited<File>>>;

/// Options of the file side.
#[derive(Debug, Clone)]
pub struct SinkOptions {
    /// The first file.
    pub path: PathBuf,
    /// Most bytes per file (None: no limit).
    pub max_bytes: Option<u64>,
    /// What happens at the limit.
    pub on_limit: LimitAction,
    /// Most bytes per second written (None: as fast as the disk goes).
    pub write_rate: Option<u64>,
    /// The configuration's TOML text and where it came from (stored as metadata).
    pub config_toml: String,
    /// The configuration file (None: the embedded default).
    pub config_path: Option<PathBuf>,
}

/// The MCAP files of one recording.
pub struct McapSink {
    opts: SinkOptions,
    topics: Vec<ChannelSpec>,
    counters: Arc<Vec<TopicCounters>>,
    writer: Option<Mcap>,
    channel_ids: Vec<u16>,
    sequence: Vec<u32>,
    file_bytes: u64,
    files: Vec<PathBuf>,
    stopped: bool,
}

impl std::fmt::Debug for McapSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapSink")
            .field("files", &self.files)
            .field("stopped", &self.stopped)
            .finish()
    }
}

/// The path of part `index` of a recording at `first` (`run.mcap`, `run.1.mcap`, ...).
pub fn part_path(first: &Path, index: usize) -> PathBuf {
    if index == 0 {
        return first.to_path_buf();
    }
    let stem = first.file_stem().map(|s| s.to_string_lossy().into_owned());
    let ext = first.extension().map(|s| s.to_string_lossy().into_owned());
    let name = format!(
        "{}.{index}.{}",
        stem.unwrap_or_else(|| "recording".into()),
        ext.unwrap_or_else(|| "mcap".into())
    );
    first.with_file_name(name)
}

impl McapSink {
    /// Opens the first file; `topics` are the recorded topics with their schema documents.
    pub fn create(
        opts: SinkOptions,
        topics: Vec<ChannelSpec>,
        counters: Arc<Vec<TopicCounters>>,
    ) -> Result<Self, RecordError> {
        if let Some(m) = opts.max_bytes {
            let schemas: u64 = topics.iter().map(|c| c.schema.len() as u64).sum();
            if m < 2 * FIXED_RESERVE + schemas {
                return Err(RecordError::Limit(format!(
                    "--max-bytes {m} is too small: a file needs at least {} bytes for its \
                     schemas, metadata and summary",
                    2 * FIXED_RESERVE + schemas
                )));
            }
        }
        let n = topics.len();
        let mut s = Self {
            opts,
            topics,
            counters,
            writer: None,
            channel_ids: vec![0; n],
            sequence: vec![0; n],
            file_bytes: 0,
            files: Vec::new(),
            stopped: false,
        };
        s.open_next()?;
        Ok(s)
    }

    fn io(path: &Path, e: impl std::fmt::Display) -> RecordError {
        RecordError::Io {
            path: path.to_path_buf(),
            detail: e.to_string(),
        }
    }

    fn open_next(&mut self) -> Result<(), RecordError> {
        let index = self.files.len();
        let path = part_path(&self.opts.path, index);
        let file = File::create(&path).map_err(|e| Self::io(&path, e))?;
        let w = BufWriter::with_capacity(1 << 20, RateLimited::new(file, self.opts.write_rate));
        let mut m = mcap::WriteOptions::new()
            .compression(None)
            .profile("aligndrive")
            .create(w)
            .map_err(|e| Self::io(&path, e))?;
        let mut bytes = 0u64;
        for (k, c) in self.topics.iter().enumerate() {
            let sid = m
                .add_schema(&c.schema_name, &c.schema_encoding, c.schema.as_bytes())
                .map_err(|e| Self::io(&path, e))?;
            let mut meta = BTreeMap::new();
            meta.insert("aligndrive.topic".to_string(), c.key.clone());
            self.channel_ids[k] = m
                .add_channel(sid, &c.topic, &c.message_encoding, &meta)
                .map_err(|e| Self::io(&path, e))?;
            bytes += c.schema.len() as u64;
        }
        let mut cfg = BTreeMap::new();
        cfg.insert("toml".to_string(), self.opts.config_toml.clone());
        cfg.insert(
            "path".to_string(),
            self.opts
                .config_path
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
        );
        cfg.insert("part".to_string(), index.to_string());
        m.write_metadata(&mcap::records::Metadata {
            name: metadata::CONFIG.to_string(),
            metadata: cfg,
        })
        .map_err(|e| Self::io(&path, e))?;
        bytes += self.opts.config_toml.len() as u64;
        self.writer = Some(m);
        self.file_bytes = bytes;
        self.files.push(path);
        self.sequence.iter_mut().for_each(|s| *s = 0);
        Ok(())
    }

    fn close(&mut self) -> Result<(), RecordError> {
        let Some(mut m) = self.writer.take() else {
            return Ok(());
        };
        let path = self.files.last().cloned().unwrap_or_default();
        let mut counts = BTreeMap::new();
        for (spec, c) in self.topics.iter().zip(self.counters.iter()) {
            let [received, written, dq, dl, gaps] = c.snapshot();
            counts.insert(
                spec.key.clone(),
                format!(
                    "received={received} written={written} dropped_queue={dq} \
                     dropped_limit={dl} frame_gaps={gaps}"
                ),
            );
        }
        counts.insert("part".to_string(), (self.files.len() - 1).to_string());
        counts.insert("complete".to_string(), (!self.stopped).to_string());
        m.write_metadata(&mcap::records::Metadata {
            name: metadata::COUNTS.to_string(),
            metadata: counts,
        })
        .map_err(|e| Self::io(&path, e))?;
        m.finish().map_err(|e| Self::io(&path, e))?;
        let mut w = m.into_inner();
        w.flush().map_err(|e| Self::io(&path, e))?;
        Ok(())
    }

    /// Writes one message of topic `k` (header and payload bytes), rotating or stopping at
    /// the size limit first. Returns false when it was dropped (the recording stopped).
    pub fn write(
        &mut self,
        k: usize,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<bool, RecordError> {
        let need = data.len() as u64 + PER_MESSAGE;
        if let Some(max) = self.opts.max_bytes
            && self.file_bytes + need + FIXED_RESERVE > max
            && !self.stopped
        {
            match self.opts.on_limit {
                LimitAction::Rotate => {
                    self.close()?;
                    self.open_next()?;
                    if self.file_bytes + need + FIXED_RESERVE > max {
                        return Err(RecordError::Limit(format!(
                            "a {}-byte message of {} does not fit in a {max}-byte file",
                            data.len(),
                            self.topics[k].key
                        )));
                    }
                }
                LimitAction::Stop => {
                    self.stopped = true;
                    self.close()?;
                    tracing::warn!(
                        files = self.files.len(),
                        max_bytes = max,
                        "recording stopped at the size limit; later samples are dropped"
                    );
                }
            }
        }
        let Some(m) = self.writer.as_mut() else {
            return Ok(false);
        };
        self.sequence[k] = self.sequence[k].wrapping_add(1);
        m.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: self.channel_ids[k],
                sequence: self.sequence[k],
                log_time,
                publish_time,
            },
            data,
        )
        .map_err(|e| Self::io(self.files.last().map_or(Path::new(""), |p| p), e))?;
        self.file_bytes += need;
        Ok(true)
    }

    /// Closes the current file (with the final counters) and returns every file written.
    pub fn finish(mut self) -> Result<Vec<PathBuf>, RecordError> {
        self.close()?;
        Ok(std::mem::take(&mut self.files))
    }
}
