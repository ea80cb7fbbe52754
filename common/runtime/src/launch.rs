//! The launcher's supervisor: one declarative process table, ordered start with readiness,
//! restart policy, clean stop (SIGTERM, grace, SIGKILL), the process-table topic and the
//! latency summary.

use std::collections::HashMap;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use aligndrive_config::Config;
use aligndrive_config::runtime::{ProcessPolicy, RestartPolicy};
use aligndrive_contracts::layout::plan as plan_names;
use aligndrive_contracts::messages::{
    ControlCommand, ProcState, ProcessRow, ProcessTable, StageHealth, VehicleState,
};
use aligndrive_contracts::{FrameHeader, PipelineId, STAGES, Stage, Topic};
use aligndrive_ipc::{FixedPublisher, FixedSubscriber, Ipc, TensorSubscriber};

use crate::clock::monotonic_ns;
use crate::drive::{DriveLog, FrameLight, FrameProgress};
use crate::pipeline_lock::{PipelineLock, PipelineLockError};
use crate::process::{ProcessError, startup_checks, stop_flag};
use crate::traffic_light::LightState;

/// One entry of the process table.
#[derive(Debug, Clone, Copy)]
pub struct ProcessEntry {
    /// The stage.
    pub stage: Stage,
    /// Started only after every earlier entry reported ready.
    pub starts_last: bool,
}

/// The process table, in start order: consumers first, the frame source last (openpilot's
/// `process_config.py` habit: the table is data, the policy lives in the supervisor). Each
/// process's restart policy and OS settings (scheduling, niceness, CPUs, locked memory,
/// threads) come from `[runtime.processes]`; the child applies the latter itself
/// ([`crate::os`]).
pub const PROCESS_TABLE: [ProcessEntry; STAGES] = [
    ProcessEntry {
        stage: Stage::Vehicle,
        starts_last: false,
    },
    ProcessEntry {
        stage: Stage::Control,
        starts_last: false,
    },
    ProcessEntry {
        stage: Stage::Longitudinal,
        starts_last: false,
    },
    ProcessEntry {
        stage: Stage::DrivePath,
        starts_last: false,
    },
    ProcessEntry {
        stage: Stage::Perception,
        starts_last: false,
    },
    ProcessEntry {
        stage: Stage::Sensor,
        starts_last: true,
    },
];

/// Why the run failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LaunchError {
    /// Start-up or IPC failure.
    #[error(transparent)]
    Process(#[from] ProcessError),
    /// A binary could not be started.
    #[error("cannot start {binary}: {source}")]
    Spawn {
        /// The binary.
        binary: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Processes did not report ready in time.
    #[error("{0} did not report ready within runtime.ready_timeout_ms")]
    NotReady(String),
    /// Another pipeline already runs with the same prefixes on this machine.
    #[error(
        "a pipeline already runs with service prefix {prefix:?} on this machine ({holder}); \
         stop it first, or give this run another runtime.service_prefix and \
         runtime.iceoryx2_prefix"
    )]
    AlreadyRunning {
        /// The service prefix.
        prefix: String,
        /// The running launcher: its pid, its config and weights hashes, its config path.
        holder: String,
    },
    /// The lock file of the prefix could not be used.
    #[error(transparent)]
    Lock(PipelineLockError),
    /// A safety-path process died and is not restarted.
    #[error("{stage} exited ({status}) and is on the safety path: run stopped")]
    SafetyPathDied {
        /// The stage.
        stage: Stage,
        /// How it ended.
        status: String,
    },
}

/// Options of `aligndrive run`.
#[derive(Debug, Clone)]
pub struct LaunchOptions {
    /// The configuration file passed to every child (`None`: embedded default).
    pub config_path: Option<PathBuf>,
    /// Frames the sensor emits (`None`: until stopped).
    pub frames: Option<u64>,
    /// Directory of the stage binaries.
    pub bin_dir: PathBuf,
    /// Extra arguments per stage (indexed by stage), e.g. longitudinal's `--scenario`.
    pub stage_args: [Vec<String>; STAGES],
    /// Called once per planned frame, when control's command about it is out (the progress
    /// line of `aligndrive run`).
    pub progress: Option<fn(&FrameProgress)>,
}

/// How one process ended up.
#[derive(Debug, Clone, Default)]
pub struct ProcessReport {
    /// Restarts.
    pub restarts: u32,
    /// Exits seen, as text.
    pub exits: Vec<String>,
    /// Times supervision killed the process because its heartbeat stopped.
    pub supervision_kills: u32,
    /// The last health report.
    pub health: Option<StageHealth>,
}

/// What `aligndrive run` prints at the end.
#[derive(Debug, Clone, Default)]
pub struct Summary {
    /// Per stage.
    pub processes: HashMap<Stage, ProcessReport>,
    /// Why the run stopped.
    pub reason: String,
    /// Control's last latency statistics (p50/p99/max per stage), if it published any.
    pub stats: Option<aligndrive_telemetry::StatsTable>,
    /// What the vehicle did.
    pub drive: DriveLog,
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "run stopped: {}", self.reason)?;
        let mut t = aligndrive_table::TextTable::plain([
            "stage", "sent", "invalid", "skipped", "proc p50", "proc p99", "proc max", "e2e p50",
            "e2e p99", "restarts",
        ])
        .right_from(1);
        let mut exits = Vec::new();
        let kills: u32 = self.processes.values().map(|r| r.supervision_kills).sum();
        for e in PROCESS_TABLE.iter().rev() {
            let Some(r) = self.processes.get(&e.stage) else {
                continue;
            };
            let h = r.health.unwrap_or_default();
            // Tensor stages report input frames they skipped (newest-frame policy) in `extra`;
            // control reports its degraded commands there (shown as `invalid`).
            let skipped = if matches!(
                e.stage,
                Stage::Perception | Stage::DrivePath | Stage::Longitudinal
            ) {
                h.extra.to_string()
            } else {
                "-".into()
            };
            let ms = |us: f32| format!("{:.2}ms", us / 1000.0);
            t.row([
                e.stage.name().to_owned(),
                h.published.to_string(),
                h.published_invalid.to_string(),
                skipped,
                ms(h.process.p50_us),
                ms(h.process.p99_us),
                ms(h.process.max_us),
                ms(h.end_to_end.p50_us),
                ms(h.end_to_end.p99_us),
                r.restarts.to_string(),
            ]);
            exits.extend(
                r.exits
                    .iter()
                    .map(|x| format!("    {} {x}", e.stage.name())),
            );
        }
        write!(f, "{t}")?;
        for x in &exits {
            writeln!(f, "{x}")?;
        }
        if kills > 0 {
            writeln!(f, "supervision kills (heartbeat lost): {kills}")?;
        }
        if let Some(t) = &self.stats {
            write!(f, "{}", aligndrive_telemetry::render_table(t))?;
        }
        write!(f, "{}", self.drive)
    }
}

struct Slot {
    stage: Stage,
    /// When the current child was started.
    started: Instant,
    policy: ProcessPolicy,
    child: Option<Child>,
    restart_at: Option<Instant>,
    row: ProcessRow,
    report: ProcessReport,
    ready: bool,
    /// When the current child's last health report (its heartbeat) came.
    last_beat: Instant,
    /// Set when supervision killed the current child (its exit is described so).
    killed_silent_ms: Option<u64>,
}

fn describe(s: &ExitStatus) -> String {
    match (s.code(), s.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (_, Some(sig)) => format!("killed by signal {sig}"),
        _ => "unknown exit".into(),
    }
}

/// Starts `stage`'s binary, through `[runtime.processes] runner` when one is set (e.g.
/// `qemu-aarch64`); a restart gets `--no-faults`, so an injected fault happens on the first
/// start only (its `--fault`, the environment and the file are all ignored).
fn spawn(
    opts: &LaunchOptions,
    runner: &[String],
    stage: Stage,
    restart: bool,
) -> Result<Child, LaunchError> {
    let bin = opts.bin_dir.join(stage.binary());
    let mut cmd = match runner.split_first() {
        Some((program, args)) => {
            let mut c = Command::new(program);
            c.args(args).arg(&bin);
            c
        }
        None => Command::new(&bin),
    };
    if restart {
        cmd.arg("--no-faults");
    }
    if let Some(c) = &opts.config_path {
        cmd.arg("--config").arg(c);
    }
    if let (Stage::Sensor, Some(n)) = (stage, opts.frames) {
        cmd.arg("--frames").arg(n.to_string());
    }
    cmd.args(&opts.stage_args[stage.index()]);
    for v in crate::notify::SYSTEMD_ENV {
        cmd.env_remove(v);
    }
    // SAFETY: prctl is async-signal-safe; it only asks the kernel to SIGTERM the child when
    // the launcher dies (no child outlives a killed launcher).
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    cmd.spawn().map_err(|source| LaunchError::Spawn {
        binary: runner.first().map_or(bin, PathBuf::from),
        source,
    })
}

fn terminate(slots: &mut [Slot], grace: Duration) {
    // The frame source first, then downstream: nothing is left waiting on a dead producer.
    for s in slots.iter_mut().rev() {
        if let Some(c) = &s.child {
            // SAFETY: kill(2) on our own child's pid.
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        }
    }
    let deadline = Instant::now() + grace;
    loop {
        let mut alive = false;
        for s in slots.iter_mut() {
            if let Some(c) = &mut s.child {
                match c.try_wait() {
                    Ok(Some(st)) => {
                        s.report.exits.push(format!("stopped: {}", describe(&st)));
                        s.child = None;
                        s.row.pid = 0;
                        s.row.state = ProcState::Exited as u32;
                    }
                    _ => alive = true,
                }
            }
        }
        if !alive {
            return;
        }
        if Instant::now() >= deadline {
            for s in slots.iter_mut() {
                if let Some(mut c) = s.child.take() {
                    tracing::warn!(stage = %s.stage, "did not stop in time: SIGKILL");
                    let _ = c.kill();
                    let _ = c.wait();
                    s.report.exits.push("killed after the grace period".into());
                }
            }
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// A plan the launcher has seen and not yet matched with control's command about it.
#[derive(Debug, Clone, Copy)]
struct PendingPlan {
    frame: u64,
    sensor_ns: u64,
    sim_ns: u64,
    selection: Option<(u32, u32)>,
    light: Option<FrameLight>,
}

/// The launcher's view of the run: the plans (selected path and candidate, light), control's
/// commands and the vehicle's states, for the progress line and the drive summary.
struct RunWatch {
    plans: TensorSubscriber,
    commands: FixedSubscriber<ControlCommand>,
    states: FixedSubscriber<VehicleState>,
    frames: Option<u64>,
    progress: Option<fn(&FrameProgress)>,
    /// The newest plan not reported yet: frame id, sensor time, simulation time, selection, light.
    pending: Option<PendingPlan>,
    /// The first plan's time on the pipeline clock (the header's `sim_time_ns`).
    first_sim_ns: Option<u64>,
    state: VehicleState,
    /// Whether the pipeline runs in lockstep: the drive's clock is then the vehicle's
    /// simulation time, not the wall clock the commands are published on.
    lockstep: bool,
    /// The newest vehicle state's time on the pipeline clock (`sim_time_ns`).
    vehicle_ns: Option<u64>,
}

impl RunWatch {
    fn open(ipc: &Ipc, opts: &LaunchOptions, lockstep: bool) -> Result<Self, ProcessError> {
        Ok(Self {
            plans: TensorSubscriber::new(ipc, Topic::Plan)?,
            commands: FixedSubscriber::new(ipc, Topic::Command)?,
            states: FixedSubscriber::new(ipc, Topic::VehicleState)?,
            frames: opts.frames,
            progress: opts.progress,
            pending: None,
            first_sim_ns: None,
            state: VehicleState::default(),
            lockstep,
            vehicle_ns: None,
        })
    }

    fn poll(&mut self, drive: &mut DriveLog) {
        while let Ok(Some(s)) = self.states.receive() {
            let (h, v) = (*s.user_header(), *s.payload());
            // The drive on the pipeline's clock: the simulation time under lockstep.
            drive.on_state(h.sim_time_ns, &v);
            self.vehicle_ns = Some(h.sim_time_ns);
            if v.speed.is_finite() && v.odometer.is_finite() {
                self.state = v;
            }
        }
        if let Ok(Some(p)) = self.plans.receive_latest() {
            let h = *p.user_header();
            let l = self.plans.layout();
            let one = |name| {
                l.tensor(p.payload(), name)
                    .ok()
                    .and_then(|t| t.first().copied())
                    .filter(|x| x.is_finite())
            };
            let sel = one(plan_names::MODE)
                .zip(one(plan_names::CANDIDATE))
                .map(|(m, c)| (m.max(0.0) as u32, c.max(0.0) as u32));
            let state = |x: f32| LightState::from_code(x as u8).filter(|_| x.fract() == 0.0);
            let truth = l
                .tensor(p.payload(), plan_names::SCENE_LIGHT)
                .ok()
                .and_then(|t| Some((state(*t.first()?)?, *t.get(1)?)))
                .filter(|(_, d)| d.is_finite());
            let light = truth.zip(one(plan_names::LIGHT_STATE).and_then(state)).map(
                |((truth, distance_m), perceived)| FrameLight {
                    truth,
                    distance_m,
                    perceived,
                },
            );
            self.first_sim_ns.get_or_insert(h.sim_time_ns);
            self.pending = Some(PendingPlan {
                frame: h.frame_id,
                sensor_ns: h.sensor_time_ns,
                sim_ns: h.sim_time_ns,
                selection: sel,
                light,
            });
        }
        while let Ok(Some(s)) = self.commands.receive() {
            let (h, c) = (*s.user_header(), *s.payload());
            // Time in each mode and the manoeuvres' times on the drive's clock: under lockstep
            // the simulation time of the vehicle state the command answers (the wall clock
            // there runs at the compute's pace, not the vehicle's).
            let at_ns = match (self.lockstep, self.vehicle_ns) {
                (true, Some(t)) => t,
                _ => h.publish_time_ns,
            };
            drive.on_command(at_ns, &c);
            let Some(PendingPlan {
                frame,
                sensor_ns,
                sim_ns,
                selection: sel,
                light,
            }) = self.pending
            else {
                continue;
            };
            if c.plan_frame_id != frame || h.sensor_time_ns != sensor_ns {
                continue;
            }
            self.pending = None;
            if let Some(l) = &light {
                drive.on_light(l);
            }
            if let Some(report) = self.progress {
                let t0 = self.first_sim_ns.unwrap_or(sim_ns);
                report(&FrameProgress {
                    frame,
                    frames: self.frames,
                    sim_time_s: sim_ns.saturating_sub(t0) as f64 * 1e-9,
                    e2e_ms: h.publish_time_ns.saturating_sub(sensor_ns) as f64 * 1e-6,
                    selection: sel,
                    command: c,
                    speed: self.state.speed,
                    distance_m: drive.distance_m(),
                    light,
                });
            }
        }
    }
}

/// Supervision: a ready process whose health heartbeat has not come for `timeout` (stopped,
/// wedged, or stuck in a computation far beyond its budget) is killed with SIGKILL; its exit
/// then goes through the same restart policy as a crash. Logged and counted.
fn supervise(slots: &mut [Slot], timeout: Duration) {
    for s in slots.iter_mut() {
        let Some(c) = &mut s.child else { continue };
        if !s.ready || s.killed_silent_ms.is_some() || s.last_beat.elapsed() <= timeout {
            continue;
        }
        let ms = s.last_beat.elapsed().as_millis() as u64;
        tracing::warn!(
            stage = %s.stage,
            pid = c.id(),
            silent_ms = ms,
            timeout_ms = timeout.as_millis() as u64,
            "supervision: no heartbeat within runtime.heartbeat_timeout_ms: killing"
        );
        // SIGKILL also ends a stopped (SIGSTOP) process.
        if let Err(e) = c.kill() {
            tracing::error!(stage = %s.stage, error = %e, "supervision: kill failed");
            continue;
        }
        s.killed_silent_ms = Some(ms);
        s.report.supervision_kills += 1;
        s.row.supervision_kills = s.report.supervision_kills;
    }
}

/// Runs the pipeline until the sensor finished its frames (plus `drain_ms`), a signal, or a
/// safety-path death.
pub fn run(cfg: &Config, opts: &LaunchOptions) -> Result<Summary, LaunchError> {
    let identity = PipelineId::of(cfg)
        .map_err(|e| ProcessError::Open(aligndrive_ipc::OpenError::Identity(e)))?;
    let iox = aligndrive_ipc::startup::iceoryx2_config(cfg).map_err(ProcessError::from)?;
    let _lock = PipelineLock::acquire(cfg, &iox, identity, opts.config_path.as_deref()).map_err(
        |e| match e {
            PipelineLockError::Held { holder, prefix, .. } => {
                LaunchError::AlreadyRunning { prefix, holder }
            }
            e => LaunchError::Lock(e),
        },
    )?;
    let stop = stop_flag()?;
    let mut systemd = crate::notify::Notifier::from_env();
    let iox = startup_checks(cfg)?;
    let ipc = Ipc::open("launcher", cfg, &iox).map_err(ProcessError::from)?;
    let health: Vec<FixedSubscriber<StageHealth>> = Stage::ALL
        .iter()
        .map(|s| FixedSubscriber::new(&ipc, Topic::Health(*s)))
        .collect::<Result<_, _>>()
        .map_err(ProcessError::from)?;
    let table_pub: FixedPublisher<ProcessTable> =
        FixedPublisher::new(&ipc, Topic::Processes).map_err(ProcessError::from)?;
    let policies = cfg.runtime.process_policies();
    let runner = &cfg.runtime.processes.runner;
    let mut slots: Vec<Slot> = PROCESS_TABLE
        .iter()
        .filter(|e| policies[e.stage.index()].enabled)
        .map(|e| Slot {
            stage: e.stage,
            policy: policies[e.stage.index()],
            child: None,
            restart_at: None,
            row: ProcessRow {
                stage: e.stage as u32,
                exit_code: -1,
                ..ProcessRow::default()
            },
            report: ProcessReport::default(),
            ready: false,
            started: Instant::now(),
            last_beat: Instant::now(),
            killed_silent_ms: None,
        })
        .collect();
    let grace = Duration::from_millis(cfg.runtime.stop_grace_ms);
    let ready_timeout = Duration::from_millis(cfg.runtime.ready_timeout_ms);
    let ready_deadline = Duration::from_millis(cfg.runtime.ready_deadline_ms);
    let drain = Duration::from_millis(cfg.runtime.drain_ms);
    let heartbeat_timeout = Duration::from_millis(cfg.runtime.heartbeat_timeout_ms);
    // A fatal exit stops the run after the drain time: the survivors (control's safe stop,
    // the vehicle's own watchdog) act before the tear-down.
    let mut pending_fatal: Option<(LaunchError, Instant)> = None;
    let stats_sub: FixedSubscriber<aligndrive_telemetry::StatsTable> =
        FixedSubscriber::new(&ipc, Topic::Stats).map_err(ProcessError::from)?;
    let mut summary = Summary::default();
    let lockstep = cfg.runtime.clock == aligndrive_config::runtime::ClockMode::Lockstep;
    let mut watch = RunWatch::open(&ipc, opts, lockstep)?;
    let mut last_table = Instant::now() - Duration::from_secs(1);
    let mut sensor_done: Option<Instant> = None;
    let mut last_planned: Option<Instant> = None;
    let settle = Duration::from_secs_f64(
        2.0 / f64::from(cfg.runtime.control_hz) + 1.0 / f64::from(cfg.runtime.health_hz),
    );
    let mut outcome: Result<(), LaunchError> = Ok(());

    let publish_table = |slots: &[Slot]| {
        let mut t = ProcessTable {
            n: STAGES as u32,
            all_ready: u32::from(slots.iter().all(|s| s.ready)),
            ..ProcessTable::default()
        };
        for s in slots {
            t.rows[s.stage.index()] = s.row;
        }
        let now = monotonic_ns();
        let mut h = FrameHeader::new(Stage::Sensor, 0, now);
        h.publish_time_ns = now;
        if let Err(e) = table_pub.publish(&h, t) {
            tracing::warn!(error = %e, "cannot publish the process table");
        }
    };
    let poll_health = |slots: &mut [Slot]| {
        for s in slots.iter_mut() {
            if let Ok(Some((_, h))) = health[s.stage.index()].latest() {
                if s.child.as_ref().is_some_and(|c| c.id() == h.pid) {
                    s.last_beat = Instant::now();
                    let st = ProcState::from_code(h.state);
                    s.ready |= st == ProcState::Ready;
                    s.row.state = h.state;
                    s.row.last_deadline_miss_ns = h.last_deadline_miss_ns;
                }
                s.report.health = Some(h);
            }
        }
    };

    // Start in table order; the frame source waits for everyone else to be ready.
    let t0 = Instant::now();
    for phase in [false, true] {
        for s in slots.iter_mut().filter(|s| {
            PROCESS_TABLE
                .iter()
                .any(|e| e.stage == s.stage && e.starts_last == phase)
        }) {
            let c = spawn(opts, runner, s.stage, false)?;
            s.started = Instant::now();
            tracing::info!(stage = %s.stage, pid = c.id(), "started");
            s.row.pid = c.id();
            s.row.state = ProcState::Starting as u32;
            s.child = Some(c);
        }
        loop {
            poll_health(&mut slots);
            let waiting: Vec<_> = slots
                .iter()
                .filter(|s| !s.ready && s.child.is_some())
                .filter(|s| {
                    PROCESS_TABLE
                        .iter()
                        .any(|e| e.stage == s.stage && (e.starts_last == phase || !phase))
                })
                .map(|s| s.stage.name())
                .collect();
            if waiting.is_empty() {
                break;
            }
            for s in slots.iter_mut() {
                if !s.ready
                    && s.child.is_some()
                    && s.row.late_start_ns == 0
                    && s.started.elapsed() > ready_deadline
                {
                    s.row.late_start_ns = monotonic_ns();
                    tracing::warn!(stage = %s.stage, ms = ready_deadline.as_millis() as u64, "not ready within runtime.ready_deadline_ms");
                    publish_table(&slots);
                    break;
                }
            }
            let mut died = None;
            for s in slots.iter_mut() {
                if let Some(c) = &mut s.child
                    && let Ok(Some(st)) = c.try_wait()
                {
                    died = Some(format!("{} (it exited: {})", s.stage, describe(&st)));
                    s.child = None;
                }
            }
            if let Some(d) = died {
                terminate(&mut slots, grace);
                return Err(LaunchError::NotReady(d));
            }
            if stop.load(Ordering::Relaxed) || t0.elapsed() > ready_timeout {
                let w = waiting.join(", ");
                terminate(&mut slots, grace);
                if stop.load(Ordering::Relaxed) {
                    summary.reason = "signal during start-up".into();
                    return Ok(summary);
                }
                return Err(LaunchError::NotReady(w));
            }
            if last_table.elapsed() > Duration::from_millis(100) {
                publish_table(&slots);
                last_table = Instant::now();
            }
            systemd.pet();
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    publish_table(&slots);
    tracing::info!(ms = t0.elapsed().as_millis() as u64, "all processes ready");
    systemd.ready(&format!(
        "{} processes ready in {} ms",
        slots.len(),
        t0.elapsed().as_millis()
    ));

    loop {
        if stop.load(Ordering::Relaxed) {
            summary.reason = "signal".into();
            break;
        }
        if sensor_done.is_some_and(|t| t.elapsed() >= drain) {
            summary.reason = "the sensor finished its frames (drain time over)".into();
            break;
        }
        // Drained early once the plan of the sensor's last frame is out and control had two
        // periods and one health report to act on it.
        if sensor_done.is_some() && last_planned.is_none() {
            let last = opts.frames.map(|n| n.saturating_sub(1) as u32);
            let planned = slots
                .iter()
                .find(|s| s.stage == Stage::Longitudinal)
                .and_then(|s| s.report.health)
                .is_some_and(|h| h.published > 0 && Some(h.extra_code) == last);
            if planned {
                last_planned = Some(Instant::now());
            }
        }
        if last_planned.is_some_and(|t| t.elapsed() >= settle) {
            summary.reason = "the sensor finished its frames and the last one was planned".into();
            break;
        }
        if pending_fatal
            .as_ref()
            .is_some_and(|(_, t)| t.elapsed() >= drain)
            && let Some((e, _)) = pending_fatal.take()
        {
            summary.reason = e.to_string();
            outcome = Err(e);
            break;
        }
        poll_health(&mut slots);
        if let Ok(Some((_, t))) = stats_sub.latest() {
            summary.stats = Some(t);
        }
        watch.poll(&mut summary.drive);
        supervise(&mut slots, heartbeat_timeout);
        systemd.pet();
        let mut fatal = None;
        for s in slots.iter_mut() {
            if let Some(c) = &mut s.child {
                let Ok(Some(st)) = c.try_wait() else { continue };
                let d = match s.killed_silent_ms.take() {
                    Some(ms) => format!("killed by supervision (no heartbeat for {ms} ms)"),
                    None => describe(&st),
                };
                s.child = None;
                s.ready = false;
                s.row.pid = 0;
                s.row.exit_code = st.code().unwrap_or(-1);
                s.row.exit_signal = st.signal().unwrap_or(0);
                s.row.state = ProcState::Exited as u32;
                s.report.exits.push(d.clone());
                if s.stage == Stage::Sensor && st.success() {
                    tracing::info!("sensor finished");
                    sensor_done = Some(Instant::now());
                    continue;
                }
                tracing::error!(stage = %s.stage, status = %d, "process exited");
                let may_restart = s.policy.restart == RestartPolicy::OnFailure
                    && s.report.restarts < s.policy.max_restarts;
                if may_restart {
                    if s.stage.is_safety_path() {
                        tracing::warn!(stage = %s.stage, "restarting a safety-path process (configured)");
                    }
                    s.restart_at =
                        Some(Instant::now() + Duration::from_millis(s.policy.backoff_ms));
                    s.row.state = ProcState::Restarting as u32;
                } else if s.stage.is_safety_path() || s.stage == Stage::Sensor {
                    fatal = Some(LaunchError::SafetyPathDied {
                        stage: s.stage,
                        status: d,
                    });
                } else {
                    tracing::error!(stage = %s.stage, "not restarted: control keeps the vehicle safe");
                }
            } else if s.restart_at.is_some_and(|t| Instant::now() >= t) {
                s.restart_at = None;
                s.started = Instant::now();
                match spawn(opts, runner, s.stage, true) {
                    Ok(c) => {
                        s.report.restarts += 1;
                        s.row.restarts = s.report.restarts;
                        s.row.pid = c.id();
                        s.row.state = ProcState::Starting as u32;
                        s.last_beat = Instant::now();
                        tracing::warn!(stage = %s.stage, pid = c.id(), restarts = s.report.restarts, "restarted");
                        s.child = Some(c);
                    }
                    Err(e) => tracing::error!(stage = %s.stage, error = %e, "restart failed"),
                }
            }
        }
        if let Some(e) = fatal
            && pending_fatal.is_none()
        {
            tracing::error!(error = %e, "stopping after the drain time");
            pending_fatal = Some((e, Instant::now()));
        }
        if last_table.elapsed() > Duration::from_millis(100) {
            publish_table(&slots);
            last_table = Instant::now();
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    poll_health(&mut slots);
    if let Ok(Some((_, t))) = stats_sub.latest() {
        summary.stats = Some(t);
    }
    systemd.stopping(&summary.reason);
    terminate(&mut slots, grace);
    // Every child publishes its final health (state `stopping`, full statistics) on exit.
    poll_health(&mut slots);
    publish_table(&slots);
    Ipc::cleanup_dead_nodes(&iox);
    for s in slots {
        summary.processes.insert(s.stage, s.report);
    }
    if let Err(e) = outcome {
        tracing::error!("{summary}");
        return Err(e);
    }
    Ok(summary)
}

/// The directory of the running executable (where the stage binaries are installed).
pub fn bin_dir() -> PathBuf {
    std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from("."))
}
