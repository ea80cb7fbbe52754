//! Reading a recording back: its configuration, its counters and its raw messages in the
//! order they were recorded, each split into the header and the payload.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use aligndrive_contracts::{FrameHeader, Topic};

use crate::schema::{MESSAGE_ENCODING, topic_of_channel};
use crate::{RecordError, metadata};

/// Counters per topic key: counter name (`received`, `written`, ...) to value.
pub type TopicCounts = BTreeMap<String, BTreeMap<String, u64>>;

/// An open recording (memory-mapped).
pub struct Recording {
    path: PathBuf,
    map: memmap2::Mmap,
}

impl std::fmt::Debug for Recording {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recording")
            .field("path", &self.path)
            .finish()
    }
}

/// One raw message.
#[derive(Debug, Clone)]
pub struct RecordedMessage<'a> {
    /// Its topic.
    pub topic: Topic,
    /// MCAP log time (ns).
    pub log_time: u64,
    /// The message header.
    pub header: FrameHeader,
    /// The payload bytes as published.
    pub payload: Cow<'a, [u8]>,
}

impl RecordedMessage<'_> {
    /// The payload as 4-byte words (a tensor topic's `[f32]`), copied to aligned memory.
    pub fn words(&self) -> Vec<f32> {
        self.payload
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    }

    /// The payload as a fixed message `T`, `None` if the size differs.
    pub fn fixed<T: bytemuck::Pod>(&self) -> Option<T> {
        (self.payload.len() == size_of::<T>()).then(|| bytemuck::pod_read_unaligned(&self.payload))
    }
}

impl Recording {
    /// Opens `path`.
    pub fn open(path: &Path) -> Result<Self, RecordError> {
        let io = |e: std::io::Error| RecordError::Io {
            path: path.to_path_buf(),
            detail: e.to_string(),
        };
        let file = std::fs::File::open(path).map_err(io)?;
        // SAFETY: the file is only read; a recording being written concurrently is refused by
        // the summary check below rather than read torn.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(io)?;
        let r = Self {
            path: path.to_path_buf(),
            map,
        };
        r.summary()?;
        Ok(r)
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn format(&self, detail: impl std::fmt::Display) -> RecordError {
        RecordError::Format {
            path: self.path.clone(),
            detail: detail.to_string(),
        }
    }

    fn summary(&self) -> Result<mcap::Summary, RecordError> {
        mcap::Summary::read(&self.map)
            .map_err(|e| self.format(format!("not a readable MCAP file ({e})")))?
            .ok_or_else(|| {
                self.format(
                    "the MCAP file has no summary: the recording was not closed (still running, \
                     or the recorder was killed)",
                )
            })
    }

    /// Every metadata record called `name` (merged; later keys win).
    pub fn metadata(&self, name: &str) -> Result<BTreeMap<String, String>, RecordError> {
        let s = self.summary()?;
        let mut out = BTreeMap::new();
        for idx in s.metadata_indexes.iter().filter(|i| i.name == name) {
            let m = mcap::read::metadata(&self.map, idx).map_err(|e| self.format(e))?;
            out.extend(m.metadata);
        }
        if out.is_empty() {
            return Err(self.format(format!(
                "no `{name}` metadata: not a recording of `aligndrive record`"
            )));
        }
        Ok(out)
    }

    /// The configuration's TOML text the pipeline ran with, and its file (if any).
    pub fn config(&self) -> Result<(String, Option<PathBuf>), RecordError> {
        let m = self.metadata(metadata::CONFIG)?;
        let toml = m
            .get("toml")
            .cloned()
            .ok_or_else(|| self.format("the config metadata has no `toml`"))?;
        let path = m.get("path").filter(|p| !p.is_empty()).map(PathBuf::from);
        Ok((toml, path))
    }

    /// The recorder's counters per topic key (`received`, `written`, `dropped_queue`,
    /// `dropped_limit`, `frame_gaps`), the part number and whether the recording is complete.
    pub fn counts(&self) -> Result<(TopicCounts, usize, bool), RecordError> {
        let m = self.metadata(metadata::COUNTS)?;
        let mut topics = BTreeMap::new();
        for (k, v) in &m {
            if k == "part" || k == "complete" {
                continue;
            }
            let mut fields = BTreeMap::new();
            for kv in v.split_whitespace() {
                if let Some((a, b)) = kv.split_once('=') {
                    fields.insert(
                        a.to_string(),
                        b.parse()
                            .map_err(|e| self.format(format!("counter {k}.{a}: {e}")))?,
                    );
                }
            }
            topics.insert(k.clone(), fields);
        }
        let part = m.get("part").and_then(|p| p.parse().ok()).unwrap_or(0);
        let complete = m.get("complete").is_some_and(|c| c == "true");
        Ok((topics, part, complete))
    }

    /// The frame scenes (one per plan), in recorded order.
    pub fn frame_scenes(&self) -> Result<Vec<crate::scene::FrameScene>, RecordError> {
        let stream = mcap::MessageStream::new(&self.map).map_err(|e| self.format(e))?;
        let mut out = Vec::new();
        for m in stream {
            let m = m.map_err(|e| self.format(e))?;
            if m.channel.topic == crate::scene::FRAME_SCENE_TOPIC {
                out.push(serde_json::from_slice(&m.data).map_err(|e| {
                    self.format(format!(
                        "a frame scene does not parse ({e}): recorded by another build?"
                    ))
                })?);
            }
        }
        Ok(out)
    }

    /// The raw messages in recorded order (other channels, such as the scene, are skipped).
    pub fn messages(&self) -> Result<Vec<RecordedMessage<'_>>, RecordError> {
        let stream = mcap::MessageStream::new(&self.map).map_err(|e| self.format(e))?;
        let hb = size_of::<FrameHeader>();
        let mut out = Vec::new();
        for m in stream {
            let m = m.map_err(|e| self.format(e))?;
            if m.channel.message_encoding != MESSAGE_ENCODING {
                continue;
            }
            let Some(topic) = topic_of_channel(&m.channel.topic) else {
                continue;
            };
            if m.data.len() < hb {
                return Err(self.format(format!(
                    "a message of {} holds {} bytes, less than its {hb}-byte header",
                    m.channel.topic,
                    m.data.len()
                )));
            }
            let header: FrameHeader = bytemuck::pod_read_unaligned(&m.data[..hb]);
            let payload = match m.data {
                Cow::Borrowed(b) => Cow::Borrowed(&b[hb..]),
                Cow::Owned(v) => Cow::Owned(v[hb..].to_vec()),
            };
            out.push(RecordedMessage {
                topic,
                log_time: m.log_time,
                header,
                payload,
            });
        }
        Ok(out)
    }
}
