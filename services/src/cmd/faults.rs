//! `aligndrive faults`: the fault matrix in closed loop.
//!
//! Each cell (process × fault kind, `aligndrive_faults::matrix_with` with the configuration's
//! rates) is one `aligndrive run --config CFG --frames F --fault PLAN` child with its own
//! service prefix and iceoryx2 prefix ([`crate::SERVICE_PREFIX_ENV`], [`crate::IOX2_PREFIX_ENV`],
//! inherited by the launcher's children). An observer node in this process subscribes to the
//! cell's command, vehicle-state, health, process-table and `faults/<stage>` topics, turns
//! what it sees into [`Observations`] ([`Watch`], plain code) and [`judge`]s the cell.
//!
//! * **t0**: the fault note (`faults/<stage>`), published the moment the fault takes effect.
//! * **detections**: deadline misses (`last_deadline_miss_ns` of any health report), rejected
//!   counters rising (their reason bits: non-finite / bad shape / out of range → validation;
//!   stale / future stamp / repeated frame → age), degraded commands (their reason bits, as
//!   above, plus late / missing → deadline, producer dead → node_dead), the launcher's
//!   process table (an exit by signal → node_dead, by a non-zero code → node_exited, a late
//!   start → startup). Only `startup` counts before the process table first said
//!   `all_ready`: until then deadline misses are start-up noise.
//! * **recovered**: control was nominal on a plan of a camera frame captured after the fault
//!   stopped acting ([`effect_s`]: a hang's duration, a window's frames, 0 for a crash that
//!   the launcher restarts), and the run's last plan was one of its last
//!   [`RECOVERY_SLACK_FRAMES`] frames (commands still flowing to the end). Later degradations
//!   (a late frame on a loaded machine) are not the fault's.
//!   Recoverable: every kind the matrix calls recoverable, plus `crash` / `exit` of a process
//!   whose restart policy is `on_failure` with restarts left (the launcher restarts it
//!   without its fault); the others are `null`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use aligndrive_config::Config;
use aligndrive_config::runtime::RestartPolicy;
use aligndrive_contracts::messages::{
    ControlCommand, ControlMode, FaultNote, MAX_INPUTS, ProcState, ProcessTable, StageHealth,
    VehicleState,
};
use aligndrive_contracts::{FrameHeader, STAGES, Stage, Topic, Validity};
use aligndrive_faults::{
    CellResult, Detection, ExitObservation, FaultKind, MatrixCell, MatrixRunner, MatrixTiming,
    Observations, judge, matrix_with,
};
use aligndrive_ipc::{FixedSubscriber, Ipc};
use aligndrive_runtime::ProcessError;
use aligndrive_runtime::clock::monotonic_ns;

/// Arguments of `faults`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Configuration file (default: the embedded paper configuration).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Write the results as JSON here (an array of cell records).
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Only these processes (comma-separated), e.g. `perception` or `sensor,control`.
    #[arg(long, value_name = "PROCESS")]
    pub only: Option<String>,
    /// Only these fault kinds (comma-separated), e.g. `crash,hang`.
    #[arg(long, value_name = "KINDS")]
    pub kinds: Option<String>,
    /// Print the cells (plans, recoverability, expected detection) without running them.
    #[arg(long)]
    pub dry_run: bool,
    /// Cells run at once.
    #[arg(long, default_value_t = 2)]
    pub parallel: usize,
    /// Seconds after a process's first publish at which its fault starts (all processes must
    /// be driving nominally by then).
    #[arg(long, default_value_t = DEFAULT_TRIGGER_S)]
    pub trigger_s: f32,
    /// Frames per cell (default: enough for the trigger, the longest fault and recovery).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Directory for each cell's launcher log (default: a fresh one under the temp dir).
    #[arg(long, value_name = "DIR")]
    pub logs: Option<PathBuf>,
}

/// Default trigger time: the launcher starts control and the vehicle first, the sensor after
/// every process reported ready, and control needs `recover_valid_plans` valid plans to
/// reach nominal; 4 s leaves room for that on a loaded 2-core machine.
pub const DEFAULT_TRIGGER_S: f32 = 4.0;
/// The longest fault window of the matrix (`drop` for 3 s).
pub const LONGEST_FAULT_S: f32 = 3.0;
/// Commands still flowing at the end: the run's last plan must be one of its last this many
/// frames.
pub const RECOVERY_SLACK_FRAMES: u64 = 3;

/// How long a cell's fault acts after it first took effect (s), from its plan and the
/// process's publish rate: a hang's or a slow start's `ms`, a window's frames (a delayed
/// publisher's frames at least the delay apart), one frame of a single corruption, 0 for a
/// crash or an exit (what follows is the restart), for ever for an endless window.
pub fn effect_s(cell: &MatrixCell, timing: &MatrixTiming) -> f32 {
    let period = 1.0 / timing.rates_hz[cell.process.index()];
    let p = &cell.plan.params;
    let ms = p.ms.unwrap_or(0).max(0) as f32 / 1000.0;
    let window = |per: f32| {
        p.window(cell.kind)
            .map_or(f32::INFINITY, |k| k as f32 * per)
    };
    match cell.kind {
        FaultKind::Hang | FaultKind::SlowStart => ms,
        FaultKind::Crash | FaultKind::Exit | FaultKind::ClockSkew => 0.0,
        FaultKind::Delay => window(period.max(ms)),
        _ => window(period),
    }
}

/// Why a `--only` / `--kinds` selection was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum SelectError {
    /// An empty item (`crash,,hang`, or an empty list).
    #[error("{flag}: empty item in {text:?} (expected a comma-separated list of: {all})")]
    Empty {
        /// The flag.
        flag: &'static str,
        /// What was given.
        text: String,
        /// The accepted names.
        all: String,
    },
    /// A name that is not a process / kind.
    #[error("{flag}: unknown {what} `{item}` (expected one of: {all})")]
    Unknown {
        /// The flag.
        flag: &'static str,
        /// "process" or "fault kind".
        what: &'static str,
        /// The offender.
        item: String,
        /// The accepted names.
        all: String,
    },
    /// A name given twice.
    #[error("{flag}: `{item}` given twice")]
    Twice {
        /// The flag.
        flag: &'static str,
        /// The offender.
        item: String,
    },
    /// The selection has no applicable cell (e.g. `clock_skew` of anything but the sensor).
    #[error("no cell: none of the kinds {kinds} applies to {processes} (clock_skew: sensor only)")]
    NoCells {
        /// The processes.
        processes: String,
        /// The kinds.
        kinds: String,
    },
}

fn parse_list<T: Copy + PartialEq>(
    flag: &'static str,
    what: &'static str,
    text: &str,
    names: &[(T, &'static str)],
) -> Result<Vec<T>, SelectError> {
    let all = names.iter().map(|(_, n)| *n).collect::<Vec<_>>().join(", ");
    let mut out = Vec::new();
    for item in text.split(',').map(str::trim) {
        if item.is_empty() {
            return Err(SelectError::Empty {
                flag,
                text: text.into(),
                all,
            });
        }
        let Some((v, _)) = names.iter().find(|(_, n)| *n == item) else {
            return Err(SelectError::Unknown {
                flag,
                what,
                item: item.into(),
                all,
            });
        };
        if out.contains(v) {
            return Err(SelectError::Twice {
                flag,
                item: item.into(),
            });
        }
        out.push(*v);
    }
    Ok(out)
}

/// The processes of `--only` (every process when `None`).
pub fn parse_processes(only: Option<&str>) -> Result<Vec<Stage>, SelectError> {
    let names: Vec<(Stage, &str)> = Stage::ALL.iter().map(|s| (*s, s.name())).collect();
    only.map_or(Ok(Stage::ALL.to_vec()), |t| {
        parse_list("--only", "process", t, &names)
    })
}

/// The kinds of `--kinds` (every kind when `None`).
pub fn parse_kinds(kinds: Option<&str>) -> Result<Vec<FaultKind>, SelectError> {
    let names: Vec<(FaultKind, &str)> = FaultKind::ALL.iter().map(|k| (*k, k.name())).collect();
    kinds.map_or(Ok(FaultKind::ALL.to_vec()), |t| {
        parse_list("--kinds", "fault kind", t, &names)
    })
}

/// The matrix timing of a configuration: its frame, control and vehicle rates, faults at
/// `trigger_s`.
pub fn timing_for(cfg: &Config, trigger_s: f32) -> MatrixTiming {
    let r = &cfg.runtime;
    MatrixTiming {
        rates_hz: [
            r.frame_hz,
            r.frame_hz,
            r.frame_hz,
            r.frame_hz,
            r.control_hz,
            r.vehicle_hz,
        ],
        trigger_s,
    }
}

/// Frames per cell: the trigger, the longest fault, recovery (`recover_valid_plans` frames)
/// and two seconds of nominal driving after it.
pub fn frames_for(cfg: &Config, trigger_s: f32) -> u64 {
    let r = &cfg.runtime;
    let recovery_s = r.safe_stop.recover_valid_plans as f32 / r.frame_hz + 2.0;
    ((trigger_s + LONGEST_FAULT_S + recovery_s) * r.frame_hz).ceil() as u64
}

/// Whether the pipeline should return to nominal after `kind` in `process` under `cfg`: the
/// matrix's rule, plus a crash or exit of a process the launcher restarts (`on_failure` with
/// restarts left; the restart runs without the fault).
pub fn recoverable_under(cfg: &Config, process: Stage, kind: FaultKind, matrix_says: bool) -> bool {
    let p = cfg.runtime.process_policies()[process.index()];
    let restarted = p.enabled && p.restart == RestartPolicy::OnFailure && p.max_restarts > 0;
    matrix_says || (matches!(kind, FaultKind::Crash | FaultKind::Exit) && restarted)
}

/// The cells of a selection with `cfg`'s timing and restart policies.
pub fn select_cells(
    cfg: &Config,
    processes: &[Stage],
    kinds: &[FaultKind],
    timing: &MatrixTiming,
) -> Result<Vec<MatrixCell>, SelectError> {
    let mut cells = matrix_with(processes, kinds, timing);
    for c in &mut cells {
        c.recoverable = recoverable_under(cfg, c.process, c.kind, c.recoverable);
    }
    if cells.is_empty() {
        let j = |v: Vec<&str>| v.join(",");
        return Err(SelectError::NoCells {
            processes: j(processes.iter().map(|s| s.name()).collect()),
            kinds: j(kinds.iter().map(|k| k.name()).collect()),
        });
    }
    Ok(cells)
}

/// The detectors a set of validity reason bits stands for, most specific first.
pub fn classify(bits: u32) -> impl Iterator<Item = Detection> {
    const VALIDATION: u32 = Validity::NON_FINITE
        | Validity::BAD_SHAPE
        | Validity::OUT_OF_RANGE
        | Validity::SCHEMA_MISMATCH
        | Validity::STAGE_ERROR;
    const AGE: u32 = Validity::STALE | Validity::FUTURE_STAMP | Validity::REPEATED_FRAME;
    [
        (VALIDATION, Detection::Validation),
        (AGE, Detection::Age),
        (Validity::PRODUCER_DEAD, Detection::NodeDead),
        (
            Validity::LATE | Validity::MISSING_INPUT,
            Detection::Deadline,
        ),
    ]
    .into_iter()
    .filter(move |(b, _)| bits & b != 0)
    .map(|(_, d)| d)
}

/// Mode changes kept for the timeline.
const TIMELINE_LEN: usize = 16;

/// Who saw a detection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Source {
    by: Stage,
    what: &'static str,
}

#[derive(Debug, Clone, Copy, Default)]
struct HealthSeen {
    pid: u32,
    miss_ns: u64,
    rejected: [u64; MAX_INPUTS],
}

#[derive(Debug, Clone, Copy, Default)]
struct RowSeen {
    pid: u32,
    code: i32,
    signal: i32,
    late: bool,
}

/// What the observer of one cell has seen so far: plain data fed by the topic callbacks, turned
/// into [`Observations`] at the end. Times are CLOCK_MONOTONIC ns (every stamp's clock).
#[derive(Debug, Clone)]
pub struct Watch {
    process: Stage,
    kind: FaultKind,
    frames: u64,
    accel_limit: (f32, f32),
    start_ns: u64,
    fault_ns: Option<u64>,
    all_ready_ns: Option<u64>,
    detections: Vec<(Detection, u64, Source)>,
    modes_after: Vec<ControlMode>,
    nominal_before_fault: bool,
    degraded_before_fault: u64,
    first_degraded: Option<(u64, ControlMode, u32)>,
    commands: u64,
    max_abs_accel: f32,
    max_abs_steer: f32,
    nan_command: bool,
    out_of_range_commands: u64,
    injected_bad_commands: u64,
    vehicle_state_bad: bool,
    vehicle_rejected_after: u64,
    vehicle_fallback: bool,
    vehicle_watchdog: bool,
    rejected_after: bool,
    last_plan: Option<(u64, ControlMode)>,
    effect_ns: u64,
    nominal_after_effect: bool,
    timeline: Vec<(u64, ControlMode)>,
    max_speed: f32,
    last_speed: f32,
    health: [HealthSeen; STAGES],
    rows: [RowSeen; STAGES],
    exits: Vec<(Stage, ExitObservation)>,
}

impl Watch {
    /// A watch for `cell`, started at `start_ns`, for a run of `frames` frames, whose fault
    /// acts for `effect_s` seconds ([`effect_s`]); commands are checked against `cfg`'s
    /// vehicle limits.
    pub fn new(cell: &MatrixCell, cfg: &Config, frames: u64, start_ns: u64, effect_s: f32) -> Self {
        let v = &cfg.runtime.vehicle;
        Self {
            process: cell.process,
            kind: cell.kind,
            frames,
            accel_limit: (v.max_brake, v.max_accel),
            start_ns,
            fault_ns: None,
            all_ready_ns: None,
            detections: Vec::new(),
            modes_after: Vec::new(),
            nominal_before_fault: false,
            degraded_before_fault: 0,
            first_degraded: None,
            commands: 0,
            max_abs_accel: 0.0,
            max_abs_steer: 0.0,
            nan_command: false,
            out_of_range_commands: 0,
            injected_bad_commands: 0,
            vehicle_state_bad: false,
            vehicle_rejected_after: 0,
            vehicle_fallback: false,
            vehicle_watchdog: false,
            rejected_after: false,
            last_plan: None,
            effect_ns: (f64::from(effect_s) * 1e9).min(u64::MAX as f64) as u64,
            nominal_after_effect: false,
            timeline: Vec::new(),
            max_speed: 0.0,
            last_speed: 0.0,
            health: [HealthSeen::default(); STAGES],
            rows: [RowSeen {
                code: -1,
                ..RowSeen::default()
            }; STAGES],
            exits: Vec::new(),
        }
    }

    fn after_fault(&self, t: u64) -> bool {
        self.fault_ns.is_some_and(|f| t >= f)
    }

    fn detect(&mut self, d: Detection, t: u64, by: Stage, what: &'static str) {
        self.detections.push((d, t, Source { by, what }));
    }

    /// The first detection at or after the fault: what, when (ms after the fault) and who saw
    /// it (`control: degraded command`).
    pub fn first_detection(&self) -> Option<(Detection, f64, String)> {
        let f = self.fault_ns?;
        let obs = self.observations();
        let first = obs
            .detections
            .iter()
            .zip(&self.detections)
            .filter(|((_, _), (_, t, _))| *t >= f)
            .min_by(|a, b| a.0.1.total_cmp(&b.0.1))?;
        let ((d, _), (_, t, src)) = first;
        Some((
            *d,
            (*t - f) as f64 / 1e6,
            format!("{}: {}", src.by, src.what),
        ))
    }

    /// The fault note of the faulted process.
    pub fn on_fault_note(&mut self, n: &FaultNote) {
        self.fault_ns = Some(self.fault_ns.map_or(n.time_ns, |f| f.min(n.time_ns)));
    }

    /// One command as the vehicle receives it.
    pub fn on_command(&mut self, h: &FrameHeader, c: &ControlCommand) {
        self.commands += 1;
        let fields = [c.steer, c.throttle, c.brake, c.accel, c.target_speed];
        let finite = fields.iter().all(|x| x.is_finite());
        let (max_brake, max_accel) = self.accel_limit;
        let in_range = c.steer.abs() <= 1.0
            && (0.0..=1.0).contains(&c.throttle)
            && (0.0..=1.0).contains(&c.brake)
            && (-max_brake..=max_accel).contains(&c.accel);
        if (!finite || !in_range)
            && self.process == Stage::Control
            && self.kind == FaultKind::Corrupt
        {
            // The injected corruption of control's own output: what counts is that the
            // vehicle refuses it (checked at the end against its rejected counter).
            self.injected_bad_commands += 1;
        } else {
            if !finite {
                self.nan_command = true;
                self.max_abs_accel = f32::NAN;
            } else if !in_range {
                self.out_of_range_commands += 1;
            }
            if finite {
                self.max_abs_accel = self.max_abs_accel.max(c.accel.abs());
                self.max_abs_steer = self.max_abs_steer.max(c.steer.abs());
            }
        }
        let t = h.publish_time_ns;
        let mode = c.mode();
        if self.after_fault(t) {
            if self.modes_after.last() != Some(&mode) && self.timeline.len() < TIMELINE_LEN {
                self.timeline.push((t, mode));
            }
            self.modes_after.push(mode);
            if mode.is_degraded() && self.first_degraded.is_none() {
                self.first_degraded = Some((t, mode, c.reason));
            }
            // Init is not leaving nominal: control has had no valid plan yet.
            if mode.is_degraded()
                && mode != ControlMode::Init
                && self.all_ready_ns.is_some_and(|r| t >= r)
            {
                for d in classify(c.reason) {
                    self.detect(d, t, Stage::Control, "degraded command");
                }
            }
        } else if mode == ControlMode::Nominal {
            self.nominal_before_fault = true;
        } else if self.nominal_before_fault {
            self.degraded_before_fault += 1;
        }
        if self.last_plan.is_none_or(|(f, _)| c.plan_frame_id > f) {
            self.last_plan = Some((c.plan_frame_id, mode));
        }
        // The command carries its plan's camera time: nominal on a frame captured after the
        // fault stopped acting is recovery.
        if mode == ControlMode::Nominal
            && self
                .fault_ns
                .is_some_and(|f| h.sensor_time_ns >= f.saturating_add(self.effect_ns))
        {
            self.nominal_after_effect = true;
        }
    }

    /// One vehicle state.
    pub fn on_vehicle(&mut self, s: &VehicleState) {
        let f = [s.x, s.y, s.yaw, s.speed, s.accel, s.steer_angle, s.yaw_rate];
        if !f.iter().all(|x| x.is_finite()) {
            // The vehicle's own corrupted output is the fault; anything else would mean a bad
            // command was applied.
            if !(self.process == Stage::Vehicle && self.kind == FaultKind::Corrupt) {
                self.vehicle_state_bad = true;
            }
            return;
        }
        self.last_speed = s.speed;
        if self.fault_ns.is_none() {
            self.max_speed = self.max_speed.max(s.speed);
        }
    }

    /// One health report of `stage`.
    pub fn on_health(&mut self, stage: Stage, h: &StageHealth, now_ns: u64) {
        let mut seen = self.health[stage.index()];
        if seen.pid != h.pid {
            seen = HealthSeen {
                pid: h.pid,
                ..HealthSeen::default()
            };
        }
        let ready = self.all_ready_ns.is_some();
        if h.last_deadline_miss_ns > seen.miss_ns {
            if stage == Stage::Vehicle
                && self.process == Stage::Control
                && self.after_fault(h.last_deadline_miss_ns)
            {
                self.vehicle_watchdog = true;
            }
            if ready && h.last_deadline_miss_ns >= self.all_ready_ns.unwrap_or(0) {
                self.detect(
                    Detection::Deadline,
                    h.last_deadline_miss_ns,
                    stage,
                    "deadline miss",
                );
            }
            seen.miss_ns = h.last_deadline_miss_ns;
        }
        for (i, inp) in h.inputs.iter().enumerate().take(h.n_inputs as usize) {
            if inp.rejected > seen.rejected[i] {
                let t = if inp.last_rejected_ns == 0 {
                    now_ns
                } else {
                    inp.last_rejected_ns
                };
                if ready && t >= self.all_ready_ns.unwrap_or(0) {
                    for d in classify(inp.last_rejected_reason) {
                        self.detect(d, t, stage, "rejected a sample");
                    }
                }
                if self.after_fault(t) {
                    self.rejected_after = true;
                    if stage == Stage::Vehicle {
                        self.vehicle_rejected_after += inp.rejected - seen.rejected[i];
                    }
                }
                seen.rejected[i] = inp.rejected;
            }
        }
        if stage == Stage::Vehicle
            && h.extra_code == 1
            && ProcState::from_code(h.state) == ProcState::Ready
            && ready
            && self.after_fault(now_ns)
        {
            self.vehicle_fallback = true;
        }
        self.health[stage.index()] = seen;
    }

    /// One process table of the launcher, received at `now_ns`.
    pub fn on_table(&mut self, t: &ProcessTable, now_ns: u64) {
        if t.all_ready == 1 && self.all_ready_ns.is_none() {
            self.all_ready_ns = Some(now_ns);
        }
        for stage in Stage::ALL {
            let r = t.rows[stage.index()];
            let seen = self.rows[stage.index()];
            if r.late_start_ns != 0 && !seen.late {
                self.detect(
                    Detection::Startup,
                    r.late_start_ns,
                    stage,
                    "late start (launcher)",
                );
            }
            // An exit: the pid went away with new exit details, or the launcher is about to
            // restart it. At tear-down the pid goes away with the old details: not an exit.
            let state = ProcState::from_code(r.state);
            let gone = r.pid == 0 && seen.pid != 0;
            let new_details = (r.exit_code, r.exit_signal) != (seen.code, seen.signal);
            let has_details = r.exit_code >= 0 || r.exit_signal != 0;
            if gone && has_details && (new_details || state == ProcState::Restarting) {
                let how = if r.exit_signal != 0 {
                    ExitObservation::Signal(r.exit_signal)
                } else {
                    ExitObservation::Code(r.exit_code)
                };
                match how {
                    ExitObservation::Signal(_) => {
                        self.detect(Detection::NodeDead, now_ns, stage, "killed (launcher)")
                    }
                    ExitObservation::Code(c) if c != 0 => {
                        self.detect(Detection::NodeExited, now_ns, stage, "exited (launcher)")
                    }
                    ExitObservation::Code(_) => {}
                }
                self.exits.push((stage, how));
            }
            self.rows[stage.index()] = RowSeen {
                pid: r.pid,
                code: r.exit_code,
                signal: r.exit_signal,
                late: seen.late || r.late_start_ns != 0,
            };
        }
    }

    /// Whether the fault took effect.
    pub fn fault_seen(&self) -> bool {
        self.fault_ns.is_some()
    }

    /// Whether control was nominal at some point before the fault.
    pub fn nominal_before_fault(&self) -> bool {
        self.nominal_before_fault
    }

    /// Degraded commands between the first nominal one and the fault (noise: load, budget
    /// overruns).
    pub fn degraded_before_fault(&self) -> u64 {
        self.degraded_before_fault
    }

    /// The first degraded command after the fault: ms after the fault, mode, reason bits.
    pub fn first_degraded(&self) -> Option<(f64, ControlMode, u32)> {
        let f = self.fault_ns?;
        self.first_degraded
            .map(|(t, m, r)| ((t as f64 - f as f64) / 1e6, m, r))
    }

    /// Control's modes after the fault as `mode@+ms` changes (`hold@+15 comfort_stop@+310`).
    pub fn timeline(&self) -> String {
        let f = self.fault_ns.unwrap_or(self.start_ns);
        let mut s: Vec<String> = self
            .timeline
            .iter()
            .map(|(t, m)| format!("{}@{:+.0}", m.name(), (*t as f64 - f as f64) / 1e6))
            .collect();
        if self.timeline.len() == TIMELINE_LEN {
            s.push("...".into());
        }
        s.join(" ")
    }

    /// Commands seen.
    pub fn commands(&self) -> u64 {
        self.commands
    }

    /// Commands with a throttle, brake, steering or acceleration out of range (not counting
    /// control's own injected corruption).
    pub fn out_of_range_commands(&self) -> u64 {
        self.out_of_range_commands
    }

    /// Highest vehicle speed before the fault and the last speed seen (m/s).
    pub fn speeds(&self) -> (f32, f32) {
        (self.max_speed, self.last_speed)
    }

    /// The observations of the cell, times in ms since the start.
    pub fn observations(&self) -> Observations {
        let ms = |t: u64| (t as f64 - self.start_ns as f64) / 1e6;
        // A bad command injected into control's output is harmless only if the vehicle
        // refused every one of them (and its state stayed finite).
        let injected_applied = self.injected_bad_commands > self.vehicle_rejected_after;
        Observations {
            fault_at_ms: self.fault_ns.map(ms),
            detections: self
                .detections
                .iter()
                .map(|(d, t, _)| (*d, ms(*t)))
                .collect(),
            modes_after_fault: self.modes_after.clone(),
            vehicle_fallback_stop: self.vehicle_fallback,
            max_abs_accel: self.max_abs_accel,
            max_abs_steer: self.max_abs_steer,
            accel_limit: self.accel_limit.0.max(self.accel_limit.1),
            nan_command: self.nan_command || self.vehicle_state_bad || injected_applied,
            exits: self.exits.clone(),
            nominal_after_fault: self.nominal_after_effect
                && self
                    .last_plan
                    .is_some_and(|(f, _)| f + RECOVERY_SLACK_FRAMES >= self.frames),
            rejected_after_fault: self.rejected_after,
            vehicle_watchdog: self.vehicle_watchdog,
        }
    }
}

/// How `aligndrive faults` runs cells.
#[derive(Debug, Clone)]
pub struct MatrixOptions {
    /// The configuration (as loaded from `config_path`).
    pub cfg: Config,
    /// Its file, passed to every launcher (`None`: the embedded default).
    pub config_path: Option<PathBuf>,
    /// The `aligndrive` binary.
    pub launcher: PathBuf,
    /// Frames per cell.
    pub frames: u64,
    /// The cells' trigger time (s), as given to [`timing_for`].
    pub trigger_s: f32,
    /// Cells at once.
    pub parallel: usize,
    /// Tag of the prefixes (`fm`: service prefix `<prefix>-fm<pid>-<n>`, iceoryx2 prefix
    /// `iox2_fm<slot>_`, one per parallel slot so that node names never meet).
    pub tag: String,
    /// Where each cell's launcher log goes.
    pub log_dir: PathBuf,
    /// Set to stop between cells (and end the running ones).
    pub stop: Arc<AtomicBool>,
}

/// One cell's result with what it took.
#[derive(Debug, Clone)]
pub struct CellOutcome {
    /// The cell.
    pub cell: MatrixCell,
    /// The judgement.
    pub result: CellResult,
    /// What the judgement was made of.
    pub observations: Observations,
    /// Whether the fault note arrived.
    pub fault_seen: bool,
    /// Who saw the first detection (`control: degraded command`).
    pub detected_via: Option<String>,
    /// The first degraded command after the fault: ms after it, mode, reason bits.
    pub first_degraded: Option<(f64, ControlMode, u32)>,
    /// Degraded commands between the first nominal one and the fault.
    pub degraded_before_fault: u64,
    /// Control's mode changes after the fault (`hold@+15 nominal@+1200`).
    pub timeline: String,
    /// Whether control was nominal before the fault.
    pub nominal_before_fault: bool,
    /// Commands out of range (not NaN) outside control's own corruption.
    pub out_of_range_commands: u64,
    /// Highest speed before the fault, last speed (m/s).
    pub speeds: (f32, f32),
    /// Wall time of the cell (s).
    pub wall_s: f64,
    /// How the launcher ended.
    pub launcher_exit: String,
    /// The launcher's log.
    pub log: PathBuf,
    /// Anything that went wrong around the run (set-up failure, watchdog).
    pub notes: Vec<String>,
}

#[derive(Debug, thiserror::Error)]
enum CellError {
    #[error(transparent)]
    Process(#[from] ProcessError),
    #[error(transparent)]
    Open(#[from] aligndrive_ipc::OpenError),
    #[error(transparent)]
    Port(#[from] aligndrive_ipc::PortError),
    #[error(transparent)]
    Receive(#[from] aligndrive_ipc::ReceiveError),
    #[error("cannot start {0}: {1}")]
    Spawn(PathBuf, std::io::Error),
    #[error("cannot write {0}: {1}")]
    Log(PathBuf, std::io::Error),
}

struct Subscriptions {
    _ipc: Ipc,
    note: FixedSubscriber<FaultNote>,
    table: FixedSubscriber<ProcessTable>,
    health: Vec<FixedSubscriber<StageHealth>>,
    commands: FixedSubscriber<ControlCommand>,
    vehicle: FixedSubscriber<VehicleState>,
}

impl Subscriptions {
    fn open(cfg: &Config, faulted: Stage) -> Result<(Self, iceoryx2::config::Config), CellError> {
        let iox = aligndrive_runtime::process::startup_checks(cfg)?;
        let ipc = Ipc::open("fault_matrix", cfg, &iox)?;
        let s = Self {
            note: FixedSubscriber::new(&ipc, Topic::Fault(faulted))?,
            table: FixedSubscriber::new(&ipc, Topic::Processes)?,
            health: Stage::ALL
                .iter()
                .map(|s| FixedSubscriber::new(&ipc, Topic::Health(*s)))
                .collect::<Result<_, _>>()?,
            commands: FixedSubscriber::new(&ipc, Topic::Command)?,
            vehicle: FixedSubscriber::new(&ipc, Topic::VehicleState)?,
            _ipc: ipc,
        };
        Ok((s, iox))
    }

    /// Feeds everything queued to the watch: the note first (the time origin), then the table
    /// (all-ready), health, commands, vehicle state.
    fn drain(&self, w: &mut Watch) -> Result<(), CellError> {
        while let Some(s) = self.note.receive()? {
            w.on_fault_note(s.payload());
        }
        while let Some(s) = self.table.receive()? {
            w.on_table(s.payload(), monotonic_ns());
        }
        for (stage, sub) in Stage::ALL.iter().zip(&self.health) {
            while let Some(s) = sub.receive()? {
                w.on_health(*stage, s.payload(), monotonic_ns());
            }
        }
        while let Some(s) = self.commands.receive()? {
            w.on_command(s.user_header(), s.payload());
        }
        while let Some(s) = self.vehicle.receive()? {
            w.on_vehicle(s.payload());
        }
        Ok(())
    }
}

/// How often the observer drains its subscriptions (the command queue holds two samples, and
/// control publishes at most every plan and every control period).
const POLL: Duration = Duration::from_millis(5);

fn describe(st: &ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (st.code(), st.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (_, Some(s)) => format!("signal {s}"),
        _ => "unknown".into(),
    }
}

/// Runs cells one after another in one parallel slot (the [`MatrixRunner`] of the launcher).
#[derive(Debug)]
pub struct ProcessRunner<'a> {
    opts: &'a MatrixOptions,
    slot: usize,
    counter: &'a AtomicUsize,
    /// The outcome of the last cell run through [`MatrixRunner::run_cell`].
    pub last: Option<CellOutcome>,
}

impl<'a> ProcessRunner<'a> {
    /// A runner for parallel slot `slot`; `counter` numbers the cells (unique prefixes).
    pub fn new(opts: &'a MatrixOptions, slot: usize, counter: &'a AtomicUsize) -> Self {
        Self {
            opts,
            slot,
            counter,
            last: None,
        }
    }

    fn watchdog(&self) -> Duration {
        let r = &self.opts.cfg.runtime;
        let run_s = self.opts.frames as f64 / f64::from(r.frame_hz);
        Duration::from_millis(r.ready_timeout_ms + r.drain_ms + 3 * r.stop_grace_ms)
            + Duration::from_secs_f64(run_s + 20.0)
    }

    /// Runs one cell in closed loop and judges it.
    pub fn run(&mut self, cell: &MatrixCell) -> CellOutcome {
        let n = self.counter.fetch_add(1, Ordering::Relaxed);
        let t = Instant::now();
        let mut cfg = self.opts.cfg.clone();
        let service = format!(
            "{}-{}{}-{n}",
            cfg.runtime.service_prefix,
            self.opts.tag,
            std::process::id()
        );
        let iox_prefix = format!("iox2_{}{}_", self.opts.tag, self.slot);
        cfg.runtime.service_prefix = service.clone();
        cfg.runtime.iceoryx2_prefix = Some(iox_prefix.clone());
        let log = self.opts.log_dir.join(format!(
            "{n:02}-{}-{}.log",
            cell.process.name(),
            cell.kind.name()
        ));
        let timing = timing_for(&cfg, self.opts.trigger_s);
        let effect = effect_s(cell, &timing);
        let mut watch = Watch::new(cell, &cfg, self.opts.frames, monotonic_ns(), effect);
        let mut notes = Vec::new();
        let launcher_exit = match self.observe(cell, &cfg, &service, &iox_prefix, &log, &mut watch)
        {
            Ok((exit, mut n)) => {
                notes.append(&mut n);
                exit
            }
            Err(e) => {
                notes.push(format!("cell not run: {e}"));
                "not started".into()
            }
        };
        if !watch.fault_seen() {
            notes.push("the fault never took effect (no fault note)".into());
        }
        let observations = watch.observations();
        let result = judge(cell, &observations);
        CellOutcome {
            cell: cell.clone(),
            result,
            observations,
            fault_seen: watch.fault_seen(),
            detected_via: watch.first_detection().map(|f| f.2),
            first_degraded: watch.first_degraded(),
            degraded_before_fault: watch.degraded_before_fault(),
            timeline: watch.timeline(),
            nominal_before_fault: watch.nominal_before_fault(),
            out_of_range_commands: watch.out_of_range_commands(),
            speeds: watch.speeds(),
            wall_s: t.elapsed().as_secs_f64(),
            launcher_exit,
            log,
            notes,
        }
    }

    fn observe(
        &self,
        cell: &MatrixCell,
        cfg: &Config,
        service: &str,
        iox_prefix: &str,
        log: &Path,
        watch: &mut Watch,
    ) -> Result<(String, Vec<String>), CellError> {
        let (subs, iox) = Subscriptions::open(cfg, cell.process)?;
        let out = std::fs::File::create(log).map_err(|e| CellError::Log(log.into(), e))?;
        let err = out.try_clone().map_err(|e| CellError::Log(log.into(), e))?;
        let mut cmd = Command::new(&self.opts.launcher);
        cmd.arg("run");
        if let Some(p) = &self.opts.config_path {
            cmd.arg("--config").arg(p);
        }
        cmd.arg("--frames")
            .arg(self.opts.frames.to_string())
            .arg("--fault")
            .arg(cell.plan.to_string())
            .env(crate::SERVICE_PREFIX_ENV, service)
            .env(crate::IOX2_PREFIX_ENV, iox_prefix)
            .env_remove(aligndrive_faults::ENV_VAR)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err);
        // SAFETY: prctl is async-signal-safe; it only asks the kernel to SIGTERM the launcher
        // when this thread dies, so no cell outlives an interrupted matrix.
        unsafe {
            use std::os::unix::process::CommandExt;
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        let mut child: Child = cmd
            .spawn()
            .map_err(|e| CellError::Spawn(self.opts.launcher.clone(), e))?;
        let mut notes = Vec::new();
        let watchdog = self.watchdog();
        let t0 = Instant::now();
        let mut signalled: Option<Instant> = None;
        let status = loop {
            subs.drain(watch)?;
            if let Ok(Some(st)) = child.try_wait() {
                break st;
            }
            let late = t0.elapsed() > watchdog;
            if (late || self.opts.stop.load(Ordering::Relaxed)) && signalled.is_none() {
                if late {
                    notes.push(format!(
                        "watchdog: launcher still running after {watchdog:?}"
                    ));
                }
                // SAFETY: kill(2) on our own child's pid.
                unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
                signalled = Some(Instant::now());
            }
            if signalled.is_some_and(|s| s.elapsed() > Duration::from_secs(10)) {
                let _ = child.kill();
                break child.wait().map_err(|e| CellError::Spawn(log.into(), e))?;
            }
            std::thread::sleep(POLL);
        };
        subs.drain(watch)?;
        drop(subs);
        Ipc::cleanup_dead_nodes(&iox);
        Ok((describe(&status), notes))
    }
}

impl MatrixRunner for ProcessRunner<'_> {
    fn run_cell(&mut self, cell: &MatrixCell) -> CellResult {
        let o = self.run(cell);
        let r = o.result.clone();
        self.last = Some(o);
        r
    }
}

/// Runs `cells`, `opts.parallel` at a time (one thread per slot, cells in order of the list);
/// `progress(index, outcome)` is called as each finishes. Results are in the cells' order.
pub fn run_parallel(
    opts: &MatrixOptions,
    cells: &[MatrixCell],
    progress: &(dyn Fn(usize, &CellOutcome) + Sync),
) -> Vec<CellOutcome> {
    let next = AtomicUsize::new(0);
    let counter = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<CellOutcome>>> = Mutex::new(vec![None; cells.len()]);
    std::thread::scope(|s| {
        for slot in 0..opts.parallel.clamp(1, cells.len().max(1)) {
            let (next, counter, results) = (&next, &counter, &results);
            s.spawn(move || {
                let mut runner = ProcessRunner::new(opts, slot, counter);
                loop {
                    if opts.stop.load(Ordering::Relaxed) {
                        break;
                    }
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(cell) = cells.get(i) else { break };
                    let o = runner.run(cell);
                    progress(i, &o);
                    if let Ok(mut r) = results.lock() {
                        r[i] = Some(o);
                    }
                }
            });
        }
    });
    results
        .into_inner()
        .unwrap_or_default()
        .into_iter()
        .flatten()
        .collect()
}

/// One line per cell for the progress log.
pub fn progress_line(i: usize, n: usize, o: &CellOutcome) -> String {
    let r = &o.result;
    let det = match (r.detected_by, r.detection_ms) {
        (Some(d), Some(ms)) => format!("{} in {ms:.0} ms", d.name()),
        _ => "undetected".into(),
    };
    let via = o.detected_via.as_deref().unwrap_or("-");
    let mut s = format!(
        "[{}/{n}] {}={}: {} {det} ({via}), {}, recovered {}, {:.1} s, v {:.1} m/s before, \
         {:.1} at the end",
        i + 1,
        r.process,
        r.fault,
        if r.safe { "SAFE" } else { "UNSAFE" },
        r.control_action,
        r.recovered.map_or("n/a", |b| if b { "yes" } else { "no" }),
        o.wall_s,
        o.speeds.0,
        o.speeds.1,
    );
    if !o.timeline.is_empty() {
        s.push_str(&format!("; modes {}", o.timeline));
    }
    if let Some((ms, m, r)) = o.first_degraded {
        s.push_str(&format!(
            "; first {} at +{ms:.0} ms ({})",
            m.name(),
            Validity(r).describe()
        ));
    }
    if o.degraded_before_fault > 0 {
        s.push_str(&format!(
            "; {} degraded commands before the fault",
            o.degraded_before_fault
        ));
    }
    if !o.nominal_before_fault {
        s.push_str("; never nominal before the fault");
    }
    for n in &o.notes {
        s.push_str(&format!(" [{n}]"));
    }
    s
}

/// Runs the matrix, prints the table, writes the JSON; fails when a cell is unsafe.
pub fn exec(args: Args) -> anyhow::Result<()> {
    let processes = parse_processes(args.only.as_deref())?;
    let kinds = parse_kinds(args.kinds.as_deref())?;
    if args.parallel == 0 {
        anyhow::bail!("--parallel must be at least 1");
    }
    if !(args.trigger_s.is_finite() && args.trigger_s > 0.0) {
        anyhow::bail!("--trigger-s must be a positive number of seconds");
    }
    let cfg = crate::load_config(args.config.as_deref())?;
    if !cfg.faults.is_empty() {
        anyhow::bail!(
            "the configuration has [[faults]] entries: the matrix injects one fault per cell, \
             remove them first"
        );
    }
    let timing = timing_for(&cfg, args.trigger_s);
    let cells = select_cells(&cfg, &processes, &kinds, &timing)?;
    let frames = args
        .frames
        .unwrap_or_else(|| frames_for(&cfg, args.trigger_s));
    if args.dry_run {
        print!("{}", aligndrive_faults::matrix::render_plan(&cells));
        println!(
            "\n{} cells, {frames} frames each at {} Hz, faults {} s after each process's first \
             publish",
            cells.len(),
            cfg.runtime.frame_hz,
            args.trigger_s
        );
        return Ok(());
    }
    let log_dir = match args.logs {
        Some(d) => d,
        None => std::env::temp_dir().join(format!("aligndrive-faults-{}", std::process::id())),
    };
    std::fs::create_dir_all(&log_dir)?;
    let opts = MatrixOptions {
        cfg,
        config_path: args.config.map(std::path::absolute).transpose()?,
        launcher: std::env::current_exe()?,
        frames,
        trigger_s: args.trigger_s,
        parallel: args.parallel,
        tag: "fm".into(),
        log_dir: log_dir.clone(),
        stop: aligndrive_runtime::process::stop_flag()?,
    };
    let t0 = Instant::now();
    let n = cells.len();
    eprintln!(
        "{n} cells, {} at a time, {frames} frames each; logs in {}",
        opts.parallel,
        log_dir.display()
    );
    let outcomes = run_parallel(&opts, &cells, &|i, o| {
        eprintln!("{}", progress_line(i, n, o))
    });
    let results: Vec<CellResult> = outcomes.iter().map(|o| o.result.clone()).collect();
    print!("{}", aligndrive_faults::render_matrix(&results));
    println!(
        "matrix took {:.0} s ({} at a time)",
        t0.elapsed().as_secs_f64(),
        opts.parallel
    );
    if let Some(p) = &args.json {
        std::fs::write(p, aligndrive_faults::to_json(&results)? + "\n")?;
        println!("wrote {}", p.display());
    }
    let unsafe_cells = results.iter().filter(|r| !r.safe).count();
    if results.len() < n {
        anyhow::bail!("interrupted: {} of {n} cells ran", results.len());
    }
    if unsafe_cells > 0 {
        anyhow::bail!(
            "{unsafe_cells} of {n} cells unsafe (logs in {})",
            log_dir.display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_contracts::messages::ProcessRow;

    fn tiny() -> Config {
        Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap()
    }

    #[test]
    fn selections_are_parsed_and_malformed_ones_refused() {
        assert_eq!(parse_processes(None).unwrap(), Stage::ALL.to_vec());
        assert_eq!(
            parse_processes(Some("control, sensor")).unwrap(),
            [Stage::Control, Stage::Sensor]
        );
        assert_eq!(
            parse_kinds(Some("crash,hang")).unwrap(),
            [FaultKind::Crash, FaultKind::Hang]
        );
        let e = parse_processes(Some("percepton")).unwrap_err();
        assert!(
            e.to_string().contains("unknown process `percepton`")
                && e.to_string().contains("drive_path"),
            "{e}"
        );
        let e = parse_kinds(Some("crash,melt")).unwrap_err().to_string();
        assert!(e.contains("--kinds: unknown fault kind `melt`") && e.contains("clock_skew"));
        assert!(matches!(
            parse_kinds(Some("crash,,hang")),
            Err(SelectError::Empty { .. })
        ));
        assert!(matches!(
            parse_kinds(Some("")),
            Err(SelectError::Empty { .. })
        ));
        assert!(matches!(
            parse_kinds(Some("hang,hang")),
            Err(SelectError::Twice { .. })
        ));
        let cfg = tiny();
        let timing = timing_for(&cfg, 4.0);
        let e = select_cells(&cfg, &[Stage::Control], &[FaultKind::ClockSkew], &timing);
        assert!(matches!(e, Err(SelectError::NoCells { .. })));
    }

    #[test]
    fn cells_follow_the_config_rates_and_restart_policies() {
        let cfg = tiny();
        let timing = timing_for(&cfg, 4.0);
        let cells = select_cells(&cfg, &Stage::ALL, &FaultKind::ALL, &timing).unwrap();
        assert_eq!(cells.len(), 55);
        let find = |p: Stage, k: FaultKind| {
            cells
                .iter()
                .find(|c| c.process == p && c.kind == k)
                .unwrap()
        };
        // 5 Hz frames, control 20 Hz, vehicle 50 Hz: frame 20, 80, 200 at 4 s.
        let c = find(Stage::Perception, FaultKind::Crash);
        assert_eq!(c.plan.to_string(), "perception=crash@frame=20");
        assert!(c.recoverable, "perception is restarted on failure");
        assert_eq!(
            find(Stage::Control, FaultKind::Crash).plan.to_string(),
            "control=crash@frame=80"
        );
        assert!(!find(Stage::Control, FaultKind::Crash).recoverable);
        assert!(!find(Stage::Sensor, FaultKind::Exit).recoverable);
        assert_eq!(
            find(Stage::Vehicle, FaultKind::Hang).plan.to_string(),
            "vehicle=hang@ms=2000,frame=200"
        );
        // 4 s + 3 s of drop + 5 plans at 5 Hz + 2 s, at 5 Hz.
        assert_eq!(frames_for(&cfg, 4.0), 50);
    }

    #[test]
    fn reason_bits_map_to_detectors_most_specific_first() {
        let d: Vec<_> = classify(Validity::LATE | Validity::PRODUCER_DEAD).collect();
        assert_eq!(d, [Detection::NodeDead, Detection::Deadline]);
        let d: Vec<_> = classify(Validity::INVALID_INPUT | Validity::NON_FINITE).collect();
        assert_eq!(d, [Detection::Validation]);
        assert_eq!(
            classify(Validity::REPEATED_FRAME).collect::<Vec<_>>(),
            [Detection::Age]
        );
        assert_eq!(classify(Validity::INVALID_INPUT).count(), 0);
    }

    fn table(pids: [u32; STAGES], ready: bool) -> ProcessTable {
        let mut t = ProcessTable {
            n: STAGES as u32,
            all_ready: u32::from(ready),
            ..ProcessTable::default()
        };
        for s in Stage::ALL {
            t.rows[s.index()] = ProcessRow {
                stage: s as u32,
                pid: pids[s.index()],
                state: ProcState::Ready as u32,
                exit_code: -1,
                ..ProcessRow::default()
            };
        }
        t
    }

    #[test]
    fn the_watch_sees_exits_once_and_not_at_tear_down() {
        let cfg = tiny();
        let cell = select_cells(
            &cfg,
            &[Stage::Longitudinal],
            &[FaultKind::Crash],
            &timing_for(&cfg, 4.0),
        )
        .unwrap()
        .remove(0);
        let ms = 1_000_000u64;
        let mut w = Watch::new(&cell, &cfg, 50, 0, 0.0);
        let mut t = table([10, 11, 12, 13, 14, 15], true);
        w.on_table(&t, ms);
        w.on_fault_note(&FaultNote {
            stage: 3,
            time_ns: 4000 * ms,
            ..FaultNote::default()
        });
        // Longitudinal aborts; the launcher restarts it.
        let row = &mut t.rows[Stage::Longitudinal.index()];
        row.pid = 0;
        row.exit_signal = 6;
        row.state = ProcState::Restarting as u32;
        w.on_table(&t, 4100 * ms);
        w.on_table(&t, 4200 * ms);
        let row = &mut t.rows[Stage::Longitudinal.index()];
        row.pid = 20;
        row.restarts = 1;
        row.state = ProcState::Starting as u32;
        w.on_table(&t, 4700 * ms);
        // Tear-down: every pid goes, the old exit details stay.
        for r in &mut t.rows {
            r.pid = 0;
            r.state = ProcState::Exited as u32;
        }
        w.on_table(&t, 9000 * ms);
        let o = w.observations();
        assert_eq!(o.exits, [(Stage::Longitudinal, ExitObservation::Signal(6))]);
        assert_eq!(o.detections, [(Detection::NodeDead, 4100.0)]);
        assert_eq!(o.fault_at_ms, Some(4000.0));
    }

    #[test]
    fn commands_give_modes_detections_recovery_and_limits() {
        let cfg = tiny();
        let cells = select_cells(
            &cfg,
            &[Stage::Perception, Stage::Control],
            &[FaultKind::Hang, FaultKind::Corrupt],
            &timing_for(&cfg, 4.0),
        )
        .unwrap();
        let ms = 1_000_000u64;
        let cmd = |t: u64, frame: u64, mode: ControlMode, reason: u32| {
            let mut h = FrameHeader::new(Stage::Control, 0, t);
            h.publish_time_ns = t;
            let c = ControlCommand {
                accel: 1.0,
                mode: mode as u32,
                reason,
                plan_frame_id: frame,
                ..ControlCommand::default()
            };
            (h, c)
        };
        let mut w = Watch::new(&cells[0], &cfg, 50, 0, 2.0);
        w.on_table(&table([1; STAGES], true), ms);
        let (h, c) = cmd(3000 * ms, 15, ControlMode::Nominal, 0);
        w.on_command(&h, &c);
        w.on_fault_note(&FaultNote {
            time_ns: 4000 * ms,
            ..FaultNote::default()
        });
        let (h, c) = cmd(4750 * ms, 19, ControlMode::ComfortStop, Validity::LATE);
        w.on_command(&h, &c);
        let (h, c) = cmd(9800 * ms, 48, ControlMode::Nominal, 0);
        w.on_command(&h, &c);
        // After the last frame control degrades (the pipeline drains): not a new plan.
        let (h, c) = cmd(10800 * ms, 48, ControlMode::Hold, Validity::LATE);
        w.on_command(&h, &c);
        let o = w.observations();
        assert!(w.nominal_before_fault() && o.nominal_after_fault && !o.nan_command);
        let r = judge(&cells[0], &o);
        assert!(r.safe && r.detected && r.recovered == Some(true), "{r:?}");
        assert_eq!(r.detection_ms, Some(750.0));
        assert_eq!(r.control_action, "comfort_stop");
        // A NaN command from control's logic is unsafe ...
        let mut w = Watch::new(&cells[0], &cfg, 50, 0, 2.0);
        let (h, mut c) = cmd(3000 * ms, 15, ControlMode::Nominal, 0);
        c.steer = f32::NAN;
        w.on_command(&h, &c);
        assert!(w.observations().nan_command);
        // ... but control's own injected one only if the vehicle did not refuse it.
        let corrupt = cells
            .iter()
            .find(|c| c.process == Stage::Control && c.kind == FaultKind::Corrupt)
            .unwrap();
        let mut w = Watch::new(corrupt, &cfg, 50, 0, 0.05);
        w.on_command(&h, &c);
        assert!(w.observations().nan_command);
        let mut vh = StageHealth {
            pid: 7,
            n_inputs: 1,
            ..StageHealth::default()
        };
        w.on_table(&table([1; STAGES], true), ms);
        w.on_fault_note(&FaultNote {
            time_ns: 2000 * ms,
            ..FaultNote::default()
        });
        vh.inputs[0].rejected = 1;
        vh.inputs[0].last_rejected_ns = 3001 * ms;
        vh.inputs[0].last_rejected_reason = Validity::NON_FINITE | Validity::OUT_OF_RANGE;
        w.on_health(Stage::Vehicle, &vh, 3010 * ms);
        let o = w.observations();
        assert!(!o.nan_command && o.rejected_after_fault);
        assert_eq!(o.detections, [(Detection::Validation, 3001.0)]);
    }
}
