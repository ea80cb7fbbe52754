//! The recorder: subscribes to every recorded topic like any consumer, copies each sample
//! into the bounded queue at once (so its subscriber queues never fill) and lets a writer
//! thread put them into MCAP. It never publishes and is never waited for: a slow disk drops
//! recorded samples (counted per topic), the pipeline's deadlines are untouched.

use std::ops::ControlFlow;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use aligndrive_config::Config;
use aligndrive_contracts::messages::{ControlCommand, VehicleState};
use aligndrive_contracts::{FrameHeader, Topic};
use aligndrive_ipc::{EventLoop, FixedSubscriber, Input, Ipc, TensorSubscriber, Wake};

use crate::RecordError;
use crate::queue::{QueueTx, TopicCounters, bounded};
use crate::schema::{recorded_topics, schema_json};
use crate::writer::{LimitAction, McapSink, SinkOptions};

/// How a recording is made.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    /// The first MCAP file.
    pub output: std::path::PathBuf,
    /// Also record the (large) features topic.
    pub features: bool,
    /// Most bytes per file (None: no limit).
    pub max_bytes: Option<u64>,
    /// At the limit: rotate or stop.
    pub on_limit: LimitAction,
    /// Most bytes of samples waiting for the disk; more are dropped and counted.
    pub queue_bytes: usize,
    /// Most bytes per second written (None: no limit). A diagnostic knob: it simulates a
    /// slow disk.
    pub write_rate: Option<u64>,
    /// The configuration's TOML text (stored in every file).
    pub config_toml: String,
    /// The configuration file (None: the embedded default).
    pub config_path: Option<std::path::PathBuf>,
}

/// Counters of one recorded topic at the end.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicSummary {
    /// The topic.
    pub topic: Topic,
    /// Samples received.
    pub received: u64,
    /// Samples written.
    pub written: u64,
    /// Dropped: the writer was behind.
    pub dropped_queue: u64,
    /// Dropped: the size limit stopped the recording.
    pub dropped_limit: u64,
    /// Frames skipped between received samples.
    pub frame_gaps: u64,
}

/// What a recording wrote.
#[derive(Debug, Clone)]
pub struct RecordSummary {
    /// The files, first to last.
    pub files: Vec<std::path::PathBuf>,
    /// Per topic counters.
    pub topics: Vec<TopicSummary>,
}

impl std::fmt::Display for RecordSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let files: Vec<String> = self.files.iter().map(|p| p.display().to_string()).collect();
        writeln!(f, "recorded {}", files.join(", "))?;
        for t in &self.topics {
            writeln!(
                f,
                "  {:<22} received {:>6}  written {:>6}  dropped (writer behind) {:>4}  dropped (size limit) {:>4}  frame gaps {:>4}",
                t.topic.key(),
                t.received,
                t.written,
                t.dropped_queue,
                t.dropped_limit,
                t.frame_gaps
            )?;
        }
        Ok(())
    }
}

/// One subscriber of any recorded topic.
enum Sub {
    Tensor(TensorSubscriber),
    Command(FixedSubscriber<ControlCommand>),
    Vehicle(FixedSubscriber<VehicleState>),
}

impl Sub {
    fn new(ipc: &Ipc, topic: Topic) -> Result<Self, RecordError> {
        let e = |e: aligndrive_ipc::PortError| RecordError::Ipc(e.to_string());
        Ok(match topic {
            Topic::Command => Sub::Command(FixedSubscriber::new(ipc, topic).map_err(e)?),
            Topic::VehicleState => Sub::Vehicle(FixedSubscriber::new(ipc, topic).map_err(e)?),
            t if t.layout(ipc.app()).is_some() => {
                Sub::Tensor(TensorSubscriber::new(ipc, t).map_err(e)?)
            }
            other => return Err(RecordError::NotRecordable(other.key())),
        })
    }

    fn input(&self) -> &dyn Input {
        match self {
            Sub::Tensor(s) => s,
            Sub::Command(s) => s,
            Sub::Vehicle(s) => s,
        }
    }

    /// Queues every waiting sample; counts what was received and dropped.
    fn drain(
        &self,
        k: usize,
        q: &mut QueueTx,
        c: &TopicCounters,
        last_frame: &mut Option<u64>,
        frame_topic: bool,
    ) -> Result<(), RecordError> {
        let e = |e: aligndrive_ipc::ReceiveError| RecordError::Ipc(e.to_string());
        loop {
            let (h, ok) = match self {
                Sub::Tensor(s) => match s.receive().map_err(e)? {
                    Some(smp) => {
                        let h = *smp.user_header();
                        let payload: &[u8] = bytemuck::cast_slice(smp.payload());
                        (h, push(q, k, &h, payload))
                    }
                    None => return Ok(()),
                },
                Sub::Command(s) => match s.receive().map_err(e)? {
                    Some(smp) => {
                        let h = *smp.user_header();
                        (h, push(q, k, &h, bytemuck::bytes_of(smp.payload())))
                    }
                    None => return Ok(()),
                },
                Sub::Vehicle(s) => match s.receive().map_err(e)? {
                    Some(smp) => {
                        let h = *smp.user_header();
                        (h, push(q, k, &h, bytemuck::bytes_of(smp.payload())))
                    }
                    None => return Ok(()),
                },
            };
            c.received.fetch_add(1, Ordering::Relaxed);
            if !ok {
                c.dropped_queue.fetch_add(1, Ordering::Relaxed);
            }
            if frame_topic {
                if let Some(prev) = *last_frame
                    && h.frame_id > prev + 1
                {
                    c.frame_gaps
                        .fetch_add(h.frame_id - prev - 1, Ordering::Relaxed);
                }
                *last_frame = Some(h.frame_id);
            }
        }
    }
}

fn push(q: &mut QueueTx, k: usize, h: &FrameHeader, payload: &[u8]) -> bool {
    q.push(
        k,
        h.publish_time_ns,
        h.publish_time_ns,
        &[bytemuck::bytes_of(h), payload],
    )
}

/// Records until `stop` is set: opens the subscribers (then calls `ready`), receives, writes,
/// and on stop drains what the subscribers still hold, closes the file and returns the
/// counters.
pub fn record(
    cfg: &Config,
    iox: &iceoryx2::config::Config,
    opts: &RecordOptions,
    stop: &AtomicBool,
    ready: impl FnOnce(),
) -> Result<RecordSummary, RecordError> {
    let topics = recorded_topics(opts.features);
    let schemas = topics
        .iter()
        .map(|t| Ok((*t, schema_json(*t, cfg)?.to_string())))
        .collect::<Result<Vec<_>, RecordError>>()?;
    let counters: Arc<Vec<TopicCounters>> =
        Arc::new(topics.iter().map(|_| TopicCounters::default()).collect());
    let sink = McapSink::create(
        SinkOptions {
            path: opts.output.clone(),
            max_bytes: opts.max_bytes,
            on_limit: opts.on_limit,
            write_rate: opts.write_rate,
            config_toml: opts.config_toml.clone(),
            config_path: opts.config_path.clone(),
        },
        schemas,
        Arc::clone(&counters),
    )?;
    let ipc = Ipc::open("record", cfg, iox).map_err(|e| RecordError::Ipc(e.to_string()))?;
    let subs = topics
        .iter()
        .map(|t| Sub::new(&ipc, *t))
        .collect::<Result<Vec<_>, _>>()?;
    let (mut tx, rx) = bounded(opts.queue_bytes, 4096);
    let writer_counters = Arc::clone(&counters);
    let writer = std::thread::Builder::new()
        .name("record-writer".into())
        .spawn(move || -> Result<Vec<std::path::PathBuf>, RecordError> {
            let mut sink = sink;
            while let Ok(q) = rx.rx.recv() {
                let c = &writer_counters[q.topic];
                match sink.write(q.topic, q.log_time, q.publish_time, &q.bytes) {
                    Ok(true) => {
                        c.written.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(false) => {
                        c.dropped_limit.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(e) => {
                        // Keep counting what the receiving loop queues, then report.
                        c.dropped_limit.fetch_add(1, Ordering::Relaxed);
                        while let Ok(q) = rx.rx.recv() {
                            writer_counters[q.topic]
                                .dropped_limit
                                .fetch_add(1, Ordering::Relaxed);
                            rx.recycle(q);
                        }
                        return Err(e);
                    }
                }
                rx.recycle(q);
            }
            sink.finish()
        })
        .map_err(|e| RecordError::Io {
            path: opts.output.clone(),
            detail: format!("cannot start the writer thread: {e}"),
        })?;
    ready();
    let frame_topic: Vec<bool> = topics
        .iter()
        .map(|t| !matches!(t, Topic::Command | Topic::VehicleState))
        .collect();
    let mut last_frame: Vec<Option<u64>> = vec![None; topics.len()];
    let inputs: Vec<&dyn Input> = subs.iter().map(Sub::input).collect();
    let mut failure = None;
    let looped = EventLoop::run(&inputs, None, stop, |wake| {
        if let Wake::Data(k) = wake
            && let Err(e) =
                subs[k].drain(k, &mut tx, &counters[k], &mut last_frame[k], frame_topic[k])
        {
            failure = Some(e);
            return ControlFlow::Break(());
        }
        ControlFlow::Continue(())
    });
    // What the subscribers still hold is recorded too.
    for (k, s) in subs.iter().enumerate() {
        s.drain(k, &mut tx, &counters[k], &mut last_frame[k], frame_topic[k])?;
    }
    drop(tx);
    let files = writer
        .join()
        .map_err(|_| RecordError::Ipc("the writer thread panicked".into()))??;
    looped.map_err(|e| RecordError::Ipc(e.to_string()))?;
    if let Some(e) = failure {
        return Err(e);
    }
    Ok(RecordSummary {
        files,
        topics: topics
            .iter()
            .zip(counters.iter())
            .map(|(t, c)| {
                let [received, written, dropped_queue, dropped_limit, frame_gaps] = c.snapshot();
                TopicSummary {
                    topic: *t,
                    received,
                    written,
                    dropped_queue,
                    dropped_limit,
                    frame_gaps,
                }
            })
            .collect(),
    })
}

/// The stop flag of a stand-alone recorder (SIGINT / SIGTERM).
pub fn stop_flag() -> Result<Arc<AtomicBool>, RecordError> {
    aligndrive_runtime::process::stop_flag().map_err(|e| RecordError::Ipc(e.to_string()))
}
