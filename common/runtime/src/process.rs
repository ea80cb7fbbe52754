//! What every pipeline process does around its loop: signals, explicit iceoryx2
//! configuration, stale cleanup, the node, and the health report.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use aligndrive_config::Config;
use aligndrive_contracts::messages::{FaultNote, ProcState, StageHealth};
use aligndrive_contracts::{FrameHeader, Stage, Topic};
use aligndrive_ipc::prefault::SharedMemory;
use aligndrive_ipc::startup::{self, StartupError};
use aligndrive_ipc::{FixedPublisher, Ipc, OpenError, PortError, SendError};

use crate::clock::{Clock, MonotonicClock};
use crate::faults::{FaultArgs, FaultSetupError, injector_for};
use crate::pipeline_lock::{PipelineLockError, check_join};
use crate::telemetry::{FRAME_LOG_CAPACITY, FrameLog};

/// Why a process could not start or had to stop.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ProcessError {
    /// Start-up checks failed.
    #[error(transparent)]
    Startup(#[from] StartupError),
    /// The node could not be created.
    #[error(transparent)]
    Open(#[from] OpenError),
    /// A port could not be created.
    #[error(transparent)]
    Port(#[from] PortError),
    /// A send failed.
    #[error(transparent)]
    Send(#[from] SendError),
    /// Receiving failed.
    #[error(transparent)]
    Receive(#[from] aligndrive_ipc::ReceiveError),
    /// Loaning failed.
    #[error(transparent)]
    Loan(#[from] aligndrive_ipc::LoanError),
    /// Waiting failed.
    #[error(transparent)]
    Wait(#[from] aligndrive_ipc::WaitError),
    /// The signal handler could not be installed.
    #[error("cannot install signal handlers: {0}")]
    Signals(std::io::Error),
    /// A layout could not be built.
    #[error(transparent)]
    Layout(#[from] aligndrive_contracts::LayoutError),
    /// The frame source failed.
    #[error(transparent)]
    Scene(#[from] crate::scene::SceneError),
    /// The fault plan could not be set up.
    #[error(transparent)]
    Faults(#[from] FaultSetupError),
    /// The process may not join the pipeline running on its prefixes.
    #[error(transparent)]
    Join(#[from] PipelineLockError),
    /// Shared memory could not be prepared.
    #[error(transparent)]
    Prefault(#[from] aligndrive_ipc::prefault::PrefaultError),
    /// The stage could not be built.
    #[error("stage {stage}: {detail}")]
    Stage {
        /// The stage.
        stage: Stage,
        /// Why.
        detail: String,
    },
}

/// The stop flag set by SIGINT / SIGTERM (signal-hook; iceoryx2's own handling is off).
pub fn stop_flag() -> Result<Arc<AtomicBool>, ProcessError> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).map_err(ProcessError::Signals)?;
    }
    Ok(stop)
}

/// Loads the iceoryx2 configuration (by path, or the embedded one), checks /dev/shm, cleans a crashed run's stale
/// resources; returns the iceoryx2 configuration.
pub fn startup_checks(cfg: &Config) -> Result<iceoryx2::config::Config, ProcessError> {
    let iox = startup::iceoryx2_config(cfg)?;
    startup::check_shm(cfg, std::path::Path::new("/dev/shm"))?;
    let n = startup::clean_stale(&iox);
    if n > 0 {
        tracing::info!(cleaned = n, "removed stale resources of dead nodes");
    }
    Ok(iox)
}

/// One pipeline process: configuration, node, stop flag, health publisher.
pub struct Process {
    /// The stage this process runs.
    pub stage: Stage,
    /// The configuration.
    pub cfg: Config,
    /// The node.
    pub ipc: Ipc,
    /// Set by SIGINT / SIGTERM.
    pub stop: Arc<AtomicBool>,
    /// The health report, updated by the loop and published at `health_hz`.
    pub health: StageHealth,
    /// Offset of this process's clock (ns): an injected `clock_skew`, else 0.
    pub clock_offset_ns: i64,
    health_pub: FixedPublisher<StageHealth>,
    health_period_ns: u64,
    last_health_ns: u64,
    /// An injected `slow_start`, carried out just before the first `Ready` report.
    startup_delay: Duration,
    /// Where the fault note goes (kept to report a slow start).
    fault_note: Option<std::rc::Rc<FixedPublisher<FaultNote>>>,
    /// The stamps of the frames sent, when tracing (`[telemetry] trace_dir`).
    frames: Option<FrameLog>,
    /// The shared-memory segments this process maps, populated before the first frame and
    /// whenever a new one appears (a producer connected or restarted).
    shm: SharedMemory,
}

impl std::fmt::Debug for Process {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Process")
            .field("stage", &self.stage)
            .finish()
    }
}

impl Process {
    /// Installs the signal handlers, runs the start-up checks and opens the node; fault plans
    /// come from the environment and the configuration only.
    pub fn start(stage: Stage, cfg: Config) -> Result<Self, ProcessError> {
        Self::start_with(stage, cfg, &FaultArgs::default())
    }

    /// As [`Process::start`], with the command line's fault plans: the process's plan (if
    /// any) is installed on its node, so its output publisher applies it.
    pub fn start_with(stage: Stage, cfg: Config, faults: &FaultArgs) -> Result<Self, ProcessError> {
        let injector = injector_for(stage, &cfg, faults)?;
        let stop = stop_flag()?;
        let iox = startup_checks(&cfg)?;
        let shm = SharedMemory::new(&iox);
        let ipc = Ipc::open(stage.name(), &cfg, &iox)?;
        // Before any port: a process of another configuration or weights must not take a
        // slot of a running pipeline (its headers would be rejected anyway).
        if let Some(h) = check_join(&cfg, &iox, stage.name(), ipc.identity())? {
            tracing::info!(launcher = h.pid, identity = %h.identity, "joining the pipeline");
        }
        let health_pub = FixedPublisher::new(&ipc, Topic::Health(stage))?;
        let clock_offset_ns = injector.clock_offset_ns();
        let startup_delay = injector.startup_delay();
        let mut fault_note = None;
        if injector.plan().is_some() {
            let output = Topic::DATA
                .into_iter()
                .find(|t| t.producer() == Some(stage))
                .unwrap_or(Topic::Frame);
            let note: std::rc::Rc<FixedPublisher<FaultNote>> =
                std::rc::Rc::new(FixedPublisher::new(&ipc, Topic::Fault(stage))?);
            let observer = {
                let note = std::rc::Rc::clone(&note);
                move |e: &aligndrive_ipc::faults::FaultEffect| {
                    publish_note(&note, stage, e.frame, e.corrupted as u32, e.time_ns);
                }
            };
            ipc.install_faults(aligndrive_ipc::faults::FaultHooks {
                output,
                injector,
                stop: Arc::clone(&stop),
                observer: Some(Box::new(observer)),
            });
            fault_note = Some(note);
        }
        let frames = cfg
            .telemetry
            .trace_dir
            .is_some()
            .then(|| FrameLog::new(FRAME_LOG_CAPACITY));
        let health = StageHealth {
            stage: stage as u32,
            pid: std::process::id(),
            state: ProcState::Starting as u32,
            ..StageHealth::default()
        };
        let health_period_ns = (1e9 / f64::from(cfg.runtime.health_hz)) as u64;
        let mut p = Self {
            stage,
            cfg,
            ipc,
            stop,
            health,
            clock_offset_ns,
            health_pub,
            health_period_ns,
            last_health_ns: 0,
            startup_delay,
            fault_note,
            frames,
            shm,
        };
        p.publish_health(MonotonicClock.now_ns())?;
        Ok(p)
    }

    /// Reports a lifecycle state at once. Before `Ready` every shared-memory segment mapped
    /// by now is populated ([`SharedMemory::refresh`]: every chunk of this process's
    /// publishers, the segments of the producers it is connected to). The first `Ready`
    /// comes after an injected `slow_start` (reported on the fault topic when it begins).
    pub fn set_state(&mut self, state: ProcState) -> Result<(), ProcessError> {
        if state == ProcState::Ready {
            let t = std::time::Instant::now();
            let s = self.shm.refresh()?;
            tracing::info!(
                segments = s.segments,
                mib = s.bytes.div_ceil(1 << 20),
                ms = t.elapsed().as_millis() as u64,
                "shared memory populated"
            );
        }
        if state == ProcState::Ready && !self.startup_delay.is_zero() {
            let d = std::mem::take(&mut self.startup_delay);
            if let Some(note) = &self.fault_note {
                publish_note(note, self.stage, 0, 0, MonotonicClock.now_ns());
            }
            tracing::warn!(ms = d.as_millis() as u64, "injected fault: slow start");
            let t = std::time::Instant::now();
            while t.elapsed() < d && !self.stopping() {
                std::thread::sleep(Duration::from_millis(20).min(d.saturating_sub(t.elapsed())));
            }
        }
        self.health.state = state as u32;
        self.publish_health(MonotonicClock.now_ns())
    }

    /// Publishes the health report if its period passed; at the same rate, populates any
    /// shared-memory segment mapped since the last time (a subscriber maps its producer's
    /// segment when it connects, which may follow start-up or a restart of the producer).
    pub fn maybe_publish_health(&mut self, now_ns: u64) -> Result<(), ProcessError> {
        if now_ns.saturating_sub(self.last_health_ns) >= self.health_period_ns {
            let s = self.shm.refresh()?;
            if s.segments > 0 {
                tracing::debug!(
                    segments = s.segments,
                    mib = s.bytes.div_ceil(1 << 20),
                    "shared memory populated (new mappings)"
                );
            }
            self.publish_health(now_ns)?;
        }
        Ok(())
    }

    fn publish_health(&mut self, now_ns: u64) -> Result<(), ProcessError> {
        self.last_health_ns = now_ns;
        let mut h = FrameHeader::new(self.stage, 0, now_ns);
        h.publish_time_ns = now_ns;
        self.health.heap_allocations = aligndrive_telemetry::heap::allocations() as u64;
        self.health_pub.publish(&h, self.health)?;
        Ok(())
    }

    /// Whether a stop was requested.
    pub fn stopping(&self) -> bool {
        self.stop.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// This process's notion of now (ns): CLOCK_MONOTONIC plus an injected clock skew, so its
    /// own age checks see the skewed clock too.
    pub fn now_ns(&self) -> u64 {
        MonotonicClock
            .now_ns()
            .saturating_add_signed(self.clock_offset_ns)
    }

    /// Records the header of a sample just sent (for the trace; no allocation).
    pub fn sent(&mut self, header: &FrameHeader) {
        if let Some(log) = &mut self.frames {
            log.record(header);
        }
    }

    /// Dumps the frame log to the trace directory (when tracing); later calls do nothing.
    pub fn finish(&mut self) {
        if let (Some(log), Some(dir)) = (self.frames.take(), &self.cfg.telemetry.trace_dir) {
            match log.dump(dir, self.stage.name()) {
                Ok(p) => {
                    tracing::info!(path = %p.display(), frames = log.records().len(), "frame log written")
                }
                Err(e) => tracing::warn!(error = %e, "frame log not written"),
            }
        }
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        self.finish();
    }
}

fn publish_note(
    note: &FixedPublisher<FaultNote>,
    stage: Stage,
    frame: u64,
    corrupted: u32,
    t: u64,
) {
    let mut h = FrameHeader::new(stage, frame, t);
    h.publish_time_ns = t;
    let n = FaultNote {
        stage: stage as u32,
        corrupted,
        frame,
        time_ns: t,
    };
    if let Err(e) = note.publish(&h, n) {
        tracing::warn!(error = %e, "cannot publish the fault note");
    }
}
