//! What one run of a cell shows: detections with their detector, control's modes, the
//! vehicle's reaction, exits, recovery ([`Watch`], plain code over the observed messages).

use aligndrive_config::Config;
use aligndrive_contracts::messages::{
    ControlCommand, ControlMode, FaultNote, MAX_INPUTS, ProcState, ProcessTable, StageHealth,
    VehicleState,
};
use aligndrive_contracts::{FrameHeader, STAGES, Stage, Validity};
use aligndrive_faults::{Detection, ExitObservation, FaultKind, MatrixCell, Observations};

use super::RECOVERY_SLACK_FRAMES;

/// The detectors a set of validity reason bits stands for, most specific first.
pub fn classify(bits: u32) -> impl Iterator<Item = Detection> {
    const VALIDATION: u32 = Validity::NON_FINITE
        | Validity::BAD_SHAPE
        | Validity::OUT_OF_RANGE
        | Validity::SCHEMA_MISMATCH
        | Validity::FOREIGN_PIPELINE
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
    max_accel: f32,
    max_decel: f32,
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
            max_accel: 0.0,
            max_decel: 0.0,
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
                self.max_accel = f32::NAN;
                self.max_decel = f32::NAN;
            } else if !in_range {
                self.out_of_range_commands += 1;
            }
            if finite {
                // Each bound on its own side: +8 m/s² is no brake command.
                self.max_accel = self.max_accel.max(c.accel);
                self.max_decel = self.max_decel.max(-c.accel);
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
            max_accel: self.max_accel,
            max_decel: self.max_decel,
            max_abs_steer: self.max_abs_steer,
            accel_limit: self.accel_limit.1,
            brake_limit: self.accel_limit.0,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cmd::faults::{select_cells, timing_for};
    use aligndrive_contracts::messages::ProcessRow;
    use aligndrive_faults::judge;

    fn tiny() -> Config {
        Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap()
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
