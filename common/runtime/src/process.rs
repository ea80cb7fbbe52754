//! What every pipeline process does around its loop: signals, explicit iceoryx2
//! configuration, stale cleanup, the node, and the health report.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use aligndrive_config::Config;
use aligndrive_contracts::messages::{ProcState, StageHealth};
use aligndrive_contracts::{FrameHeader, Stage, Topic};
use aligndrive_ipc::startup::{self, StartupError};
use aligndrive_ipc::{FixedPublisher, Ipc, OpenError, PortError, SendError};

use crate::clock::{Clock, MonotonicClock};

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

/// Loads the iceoryx2 configuration by path, checks /dev/shm, cleans a crashed run's stale
/// resources; returns the iceoryx2 configuration.
pub fn startup_checks(cfg: &Config) -> Result<iceoryx2::config::Config, ProcessError> {
    let path = startup::locate_iceoryx2_config(cfg);
    let iox = startup::load_iceoryx2_config(&path, cfg)?;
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
    health_pub: FixedPublisher<StageHealth>,
    health_period_ns: u64,
    last_health_ns: u64,
}

impl std::fmt::Debug for Process {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Process")
            .field("stage", &self.stage)
            .finish()
    }
}

impl Process {
    /// Installs the signal handlers, runs the start-up checks and opens the node.
    pub fn start(stage: Stage, cfg: Config) -> Result<Self, ProcessError> {
        let stop = stop_flag()?;
        let iox = startup_checks(&cfg)?;
        let ipc = Ipc::open(stage.name(), &cfg, &iox)?;
        let health_pub = FixedPublisher::new(&ipc, Topic::Health(stage))?;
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
            health_pub,
            health_period_ns,
            last_health_ns: 0,
        };
        p.publish_health(MonotonicClock.now_ns())?;
        Ok(p)
    }

    /// Reports a lifecycle state at once.
    pub fn set_state(&mut self, state: ProcState) -> Result<(), ProcessError> {
        self.health.state = state as u32;
        self.publish_health(MonotonicClock.now_ns())
    }

    /// Publishes the health report if its period passed.
    pub fn maybe_publish_health(&mut self, now_ns: u64) -> Result<(), ProcessError> {
        if now_ns.saturating_sub(self.last_health_ns) >= self.health_period_ns {
            self.publish_health(now_ns)?;
        }
        Ok(())
    }

    fn publish_health(&mut self, now_ns: u64) -> Result<(), ProcessError> {
        self.last_health_ns = now_ns;
        let mut h = FrameHeader::new(self.stage, 0, now_ns);
        h.publish_time_ns = now_ns;
        self.health_pub.publish(&h, self.health)?;
        Ok(())
    }

    /// Whether a stop was requested.
    pub fn stopping(&self) -> bool {
        self.stop.load(std::sync::atomic::Ordering::Relaxed)
    }
}
