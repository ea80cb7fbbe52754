//! The recorder: subscribes to every recorded topic like any consumer, copies each sample
//! into the bounded queue at once (so its subscriber queues never fill) and lets a writer
//! thread put them into MCAP. It never publishes and is never waited for: a slow disk drops
//! recorded samples (counted per topic), the pipeline's deadlines are untouched.

use std::ops::ControlFlow;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use aligndrive_config::Config;
use aligndrive_contracts::messages::{ControlCommand, VehicleState};
use aligndrive_contracts::{FrameHeader, TensorLayout, Topic};
use aligndrive_ipc::{EventLoop, FixedSubscriber, Input, Ipc, TensorSubscriber, Wake};

use crate::RecordError;
use crate::queue::{QueueTx, TopicCounters, bounded};
use crate::scene::{
    Agent, FOXGLOVE_SCHEMA, FOXGLOVE_TOPIC, FRAME_SCENE_TOPIC, FrameScene, MapLine,
    foxglove_schema, frame_scene_schema,
};
use crate::schema::{
    MESSAGE_ENCODING, SCHEMA_ENCODING, channel_topic, recorded_topics, schema_json, schema_name,
};
use crate::writer::{ChannelSpec, LimitAction, McapSink, SinkOptions};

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
    /// The channel's key (a topic's, or `frame_scene`, `scene`).
    pub name: String,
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
        let mut table = aligndrive_table::TextTable::plain([
            "topic",
            "received",
            "written",
            "dropped (writer behind)",
            "dropped (size limit)",
            "frame gaps",
        ])
        .right_from(1);
        for t in &self.topics {
            table.row([
                t.name.to_string(),
                t.received.to_string(),
                t.written.to_string(),
                t.dropped_queue.to_string(),
                t.dropped_limit.to_string(),
                t.frame_gaps.to_string(),
            ]);
        }
        write!(f, "{table}")
    }
}

/// One subscriber of any recorded topic.
enum Sub {
    Tensor(TensorSubscriber),
    Command(FixedSubscriber<ControlCommand>),
    Vehicle(FixedSubscriber<VehicleState>),
}

/// One received sample, borrowed from shared memory.
struct Received<'a> {
    header: FrameHeader,
    bytes: &'a [u8],
    words: Option<&'a [f32]>,
    command: Option<ControlCommand>,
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

    /// Hands every waiting sample to `f`, in order.
    fn drain(&self, mut f: impl FnMut(Received<'_>)) -> Result<(), RecordError> {
        let e = |e: aligndrive_ipc::ReceiveError| RecordError::Ipc(e.to_string());
        loop {
            match self {
                Sub::Tensor(s) => match s.receive().map_err(e)? {
                    Some(smp) => f(Received {
                        header: *smp.user_header(),
                        bytes: bytemuck::cast_slice(smp.payload()),
                        words: Some(smp.payload()),
                        command: None,
                    }),
                    None => return Ok(()),
                },
                Sub::Command(s) => match s.receive().map_err(e)? {
                    Some(smp) => f(Received {
                        header: *smp.user_header(),
                        bytes: bytemuck::bytes_of(smp.payload()),
                        words: None,
                        command: Some(*smp.payload()),
                    }),
                    None => return Ok(()),
                },
                Sub::Vehicle(s) => match s.receive().map_err(e)? {
                    Some(smp) => f(Received {
                        header: *smp.user_header(),
                        bytes: bytemuck::bytes_of(smp.payload()),
                        words: None,
                        command: None,
                    }),
                    None => return Ok(()),
                },
            }
        }
    }
}

/// Where the recorder puts what it receives: the raw channels, and the scene of every plan
/// once the command that followed it arrived.
struct Router {
    topics: Vec<Topic>,
    /// Channel of each topic's raw messages (`None`: received for the scene only).
    raw: Vec<Option<usize>>,
    /// Channels of the frame scene and the Foxglove scene.
    scene: [usize; 2],
    last_frame: Vec<Option<u64>>,
    scenes: SceneState,
}

/// The parts of the current frame's scene, as they arrive.
struct SceneState {
    features: TensorLayout,
    paths: TensorLayout,
    plan: TensorLayout,
    step_s: f32,
    perceived: Option<(u64, Vec<Agent>, Vec<MapLine>)>,
    paths_words: Option<(u64, Vec<f32>)>,
    pending: Option<FrameScene>,
}

impl Router {
    fn on_sample(
        &mut self,
        k: usize,
        r: &Received<'_>,
        q: &mut QueueTx,
        counters: &[TopicCounters],
    ) {
        let topic = self.topics[k];
        let h = &r.header;
        if let Some(c) = self.raw[k] {
            let ok = q.push(
                c,
                h.publish_time_ns,
                h.publish_time_ns,
                &[bytemuck::bytes_of(h), r.bytes],
            );
            let ctr = &counters[c];
            ctr.received.fetch_add(1, Ordering::Relaxed);
            if !ok {
                ctr.dropped_queue.fetch_add(1, Ordering::Relaxed);
            }
            if r.words.is_some() {
                if let Some(prev) = self.last_frame[k]
                    && h.frame_id > prev + 1
                {
                    ctr.frame_gaps
                        .fetch_add(h.frame_id - prev - 1, Ordering::Relaxed);
                }
                self.last_frame[k] = Some(h.frame_id);
            }
        }
        let channels = self.scene;
        let s = &mut self.scenes;
        match (topic, r.words, r.command) {
            (Topic::Features, Some(w), _) => {
                if let Ok((a, m)) = crate::scene::perceived(&s.features, w) {
                    s.perceived = Some((h.frame_id, a, m));
                }
            }
            (Topic::Paths, Some(w), _) => s.paths_words = Some((h.frame_id, w.to_vec())),
            (Topic::Plan, Some(w), _) => {
                // A plan whose command never came is written without one.
                if let Some(prev) = s.pending.take() {
                    emit(channels, prev, q, counters);
                }
                let Some((_, pw)) = s.paths_words.as_ref().filter(|(f, _)| *f == h.frame_id) else {
                    return;
                };
                let perceived = s
                    .perceived
                    .as_ref()
                    .filter(|(f, _, _)| *f == h.frame_id)
                    .map(|(_, a, m)| (a.clone(), m.clone()));
                match FrameScene::build(
                    h.frame_id,
                    h.publish_time_ns,
                    h.ego,
                    perceived,
                    (&s.paths, pw),
                    (&s.plan, w),
                    s.step_s,
                    None,
                ) {
                    Ok(scene) => s.pending = Some(scene),
                    Err(e) => {
                        tracing::warn!(frame = h.frame_id, error = %e, "no scene for this plan")
                    }
                }
            }
            (Topic::Command, _, Some(c)) => {
                if let Some(mut scene) = s.pending.take() {
                    if c.plan_frame_id >= scene.frame_id {
                        scene.set_command(&c);
                        emit(channels, scene, q, counters);
                    } else {
                        s.pending = Some(scene);
                    }
                }
            }
            _ => {}
        }
    }

    fn flush(&mut self, q: &mut QueueTx, counters: &[TopicCounters]) {
        if let Some(s) = self.scenes.pending.take() {
            emit(self.scene, s, q, counters);
        }
    }
}

/// Queues a scene on the frame-scene and the Foxglove channels.
fn emit(channels: [usize; 2], scene: FrameScene, q: &mut QueueTx, counters: &[TopicCounters]) {
    let t = scene.time_ns;
    let docs = [
        serde_json::to_vec(&scene).unwrap_or_default(),
        serde_json::to_vec(&scene.to_foxglove()).unwrap_or_default(),
    ];
    for (c, d) in channels.iter().zip(docs) {
        let ctr = &counters[*c];
        ctr.received.fetch_add(1, Ordering::Relaxed);
        if !q.push(*c, t, t, &[&d]) {
            ctr.dropped_queue.fetch_add(1, Ordering::Relaxed);
        }
    }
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
    // Every data topic is received (the scene needs the features' agents and map); the
    // features are written only when asked.
    let topics = recorded_topics(true);
    let mut channels = Vec::new();
    let mut raw = Vec::new();
    for t in &topics {
        if opts.features || *t != Topic::Features {
            raw.push(Some(channels.len()));
            channels.push(ChannelSpec {
                key: t.key().to_string(),
                topic: channel_topic(*t),
                schema_name: schema_name(*t),
                schema_encoding: SCHEMA_ENCODING.into(),
                schema: schema_json(*t, cfg)?.to_string(),
                message_encoding: MESSAGE_ENCODING.into(),
            });
        } else {
            raw.push(None);
        }
    }
    let scene = [channels.len(), channels.len() + 1];
    channels.push(ChannelSpec {
        key: "frame_scene".into(),
        topic: FRAME_SCENE_TOPIC.into(),
        schema_name: "aligndrive.FrameScene".into(),
        schema_encoding: "jsonschema".into(),
        schema: frame_scene_schema().to_string(),
        message_encoding: "json".into(),
    });
    channels.push(ChannelSpec {
        key: "scene".into(),
        topic: FOXGLOVE_TOPIC.into(),
        schema_name: FOXGLOVE_SCHEMA.into(),
        schema_encoding: "jsonschema".into(),
        schema: foxglove_schema().to_string(),
        message_encoding: "json".into(),
    });
    let layout = |t: Topic| {
        t.layout(cfg)
            .and_then(Result::ok)
            .ok_or(RecordError::Layout {
                topic: t.key(),
                detail: "the configuration gives no layout".into(),
            })
    };
    let mut router = Router {
        topics: topics.clone(),
        raw,
        scene,
        last_frame: vec![None; topics.len()],
        scenes: SceneState {
            features: layout(Topic::Features)?,
            paths: layout(Topic::Paths)?,
            plan: layout(Topic::Plan)?,
            step_s: cfg.longitudinal.step_dt as f32,
            perceived: None,
            paths_words: None,
            pending: None,
        },
    };
    let names: Vec<String> = channels.iter().map(|c| c.key.clone()).collect();
    let counters: Arc<Vec<TopicCounters>> =
        Arc::new(channels.iter().map(|_| TopicCounters::default()).collect());
    let sink = McapSink::create(
        SinkOptions {
            path: opts.output.clone(),
            max_bytes: opts.max_bytes,
            on_limit: opts.on_limit,
            write_rate: opts.write_rate,
            config_toml: opts.config_toml.clone(),
            config_path: opts.config_path.clone(),
        },
        channels,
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
    let inputs: Vec<&dyn Input> = subs.iter().map(Sub::input).collect();
    let mut failure = None;
    let looped = EventLoop::run(&inputs, None, stop, |wake| {
        if let Wake::Data(k) = wake
            && let Err(e) = subs[k].drain(|r| router.on_sample(k, &r, &mut tx, &counters))
        {
            failure = Some(e);
            return ControlFlow::Break(());
        }
        ControlFlow::Continue(())
    });
    // What the subscribers still hold is recorded too.
    for (k, s) in subs.iter().enumerate() {
        s.drain(|r| router.on_sample(k, &r, &mut tx, &counters))?;
    }
    router.flush(&mut tx, &counters);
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
        topics: names
            .into_iter()
            .zip(counters.iter())
            .map(|(name, c)| {
                let [received, written, dropped_queue, dropped_limit, frame_gaps] = c.snapshot();
                TopicSummary {
                    name,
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
