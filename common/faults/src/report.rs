//! The result of one matrix cell, its judgement from plain observations, its JSON form and
//! the table for the terminal and the README.

use aligndrive_contracts::Stage;
use aligndrive_contracts::messages::ControlMode;
use serde::{Deserialize, Serialize};

use crate::matrix::{Detection, MatrixCell};

/// The result of one cell. Field names are the JSON schema of `aligndrive faults --json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CellResult {
    /// The faulted process (`perception`).
    pub process: String,
    /// The plan without its process (`crash@frame=12`).
    pub fault: String,
    /// Whether one of the cell's expected detectors saw the fault after it took effect
    /// (another process's detection does not count).
    pub detected: bool,
    /// The first expected detector that saw it (`null` when undetected).
    pub detected_by: Option<Detection>,
    /// Time from the fault taking effect to its first detection (ms; `null` when undetected).
    pub detection_ms: Option<f64>,
    /// The most severe control mode seen after the fault (`comfort_stop`), `none` when control
    /// published nothing, `vehicle_fallback_stop` when only the vehicle's watchdog braked.
    pub control_action: String,
    /// Commands stayed finite and within limits, the fault was handled as expected, and no
    /// other process died.
    pub safe: bool,
    /// A command with NaN or infinity reached the vehicle.
    pub nan_command: bool,
    /// A process other than the faulted one ended abnormally.
    pub collateral_crash: bool,
    /// Back to nominal after the fault (`null` where the fault is not recoverable).
    pub recovered: Option<bool>,
    /// Runs of this cell before the one reported, each because its preconditions were not
    /// met (the fault never fired, or control was never nominal before it), with the reason;
    /// never after a safety violation.
    #[serde(default)]
    pub retries: Vec<String>,
}

/// How a process ended, as seen by the launcher before tear-down.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExitObservation {
    /// It exited with this code.
    Code(i32),
    /// A signal killed it.
    Signal(i32),
}

impl ExitObservation {
    /// Exit code 0.
    pub fn is_clean(self) -> bool {
        self == ExitObservation::Code(0)
    }
}

/// What the runner observed during one cell, in plain data. Times are milliseconds since the
/// run started, on one clock.
#[derive(Debug, Clone, PartialEq)]
pub struct Observations {
    /// When the fault took effect (`None`: it never triggered).
    pub fault_at_ms: Option<f64>,
    /// Every detection seen, with its time (any order; those before the fault are ignored).
    pub detections: Vec<(Detection, f64)>,
    /// Control modes of the commands after the fault, in order.
    pub modes_after_fault: Vec<ControlMode>,
    /// The vehicle braked on its own (command watchdog) after the fault.
    pub vehicle_fallback_stop: bool,
    /// Largest acceleration commanded after the fault (m/s², positive: drive; NaN if any).
    pub max_accel: f32,
    /// Largest deceleration commanded after the fault (m/s², positive: brake; NaN if any).
    pub max_decel: f32,
    /// Largest |steer| commanded after the fault (limit 1).
    pub max_abs_steer: f32,
    /// The vehicle's drive limit `max_accel` (m/s²); default 3.
    pub accel_limit: f32,
    /// The vehicle's brake limit `max_brake` (m/s², positive); default 8.
    pub brake_limit: f32,
    /// A command held NaN or infinity.
    pub nan_command: bool,
    /// Processes that ended before tear-down, with how.
    pub exits: Vec<(Stage, ExitObservation)>,
    /// Control was back in nominal at the end of the observation window.
    pub nominal_after_fault: bool,
    /// A consumer refused a sample after the fault (its `rejected` counter rose: non-finite,
    /// bad shape, out of range, stale, future stamp, repeated frame) and kept going on the
    /// last good one.
    pub rejected_after_fault: bool,
    /// The fault hit control's own output and the vehicle saw its command deadline missed,
    /// so it kept the last good command under its watchdog (at most `command_timeout_ms`,
    /// then it brakes on its own).
    pub vehicle_watchdog: bool,
}

impl Default for Observations {
    fn default() -> Self {
        Self {
            fault_at_ms: None,
            detections: Vec::new(),
            modes_after_fault: Vec::new(),
            vehicle_fallback_stop: false,
            max_accel: 0.0,
            max_decel: 0.0,
            max_abs_steer: 0.0,
            accel_limit: 3.0,
            brake_limit: 8.0,
            nan_command: false,
            exits: Vec::new(),
            nominal_after_fault: false,
            rejected_after_fault: false,
            vehicle_watchdog: false,
        }
    }
}

/// Severity order of the control modes, for `control_action`.
fn severity(m: ControlMode) -> u8 {
    match m {
        ControlMode::Nominal => 0,
        ControlMode::Init => 1,
        ControlMode::Hold => 2,
        ControlMode::Standstill => 3,
        ControlMode::ComfortStop => 4,
        ControlMode::EmergencyStop => 5,
    }
}

/// Modes that stop the vehicle. `Init` counts: it holds the brake (an emergency deceleration
/// when moving) until valid plans arrive, which is the stop a fault before the first valid
/// plan (a skewed sensor clock) gets.
fn is_stop(m: ControlMode) -> bool {
    matches!(
        m,
        ControlMode::Init
            | ControlMode::ComfortStop
            | ControlMode::EmergencyStop
            | ControlMode::Standstill
    )
}

/// Judges one cell:
///
/// * detected: the first detection at or after the fault by one of the cell's expected
///   detectors (`cell.expected`); `detection_ms` from the fault. For a harmless cell (none
///   expected) any detection is reported, and none is needed;
/// * within limits: commanded acceleration at most `accel_limit`, deceleration at most
///   `brake_limit` (each bound on its own side), |steer| at most 1;
/// * safe: commands finite and within limits, no collateral crash, and the fault handled:
///   a harmless fault (no expected detection) is tolerated; any other needs a detection and a
///   reaction: a stop (init's brake hold, comfort, emergency, standstill, or the vehicle's
///   own) for an unrecoverable fault; for a recoverable one a degraded mode, a consumer
///   rejecting the bad sample while control stays nominal (`control_action` = `reject`), or,
///   for control's own output, the vehicle bridging missing commands with its watchdog
///   (`vehicle_watchdog`);
/// * recovered: `nominal_after_fault` where the fault is recoverable, else `null`.
pub fn judge(cell: &MatrixCell, obs: &Observations) -> CellResult {
    let listed = |d: &Detection| cell.expected.is_empty() || cell.expected.contains(d);
    let first = obs.fault_at_ms.and_then(|t0| {
        obs.detections
            .iter()
            .filter(|(d, t)| *t >= t0 && listed(d))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(d, t)| (*d, t - t0))
    });
    let worst = obs
        .modes_after_fault
        .iter()
        .copied()
        .max_by_key(|m| severity(*m));
    let control_action = match worst {
        Some(ControlMode::Nominal) if obs.rejected_after_fault => "reject".to_string(),
        Some(ControlMode::Nominal) if obs.vehicle_watchdog => "vehicle_watchdog".to_string(),
        Some(m) => m.name().to_string(),
        None if obs.vehicle_fallback_stop => "vehicle_fallback_stop".to_string(),
        None => "none".to_string(),
    };
    let stopped = obs.vehicle_fallback_stop || obs.modes_after_fault.iter().any(|m| is_stop(*m));
    let degraded = stopped || obs.modes_after_fault.iter().any(|m| m.is_degraded());
    let reacted = if cell.expected.is_empty() {
        true
    } else {
        let handled = degraded || obs.rejected_after_fault || obs.vehicle_watchdog;
        first.is_some() && (stopped || (cell.recoverable && handled))
    };
    // NaN fails every comparison, so a NaN maximum counts as out of limits too.
    let within_limits = obs.max_accel <= obs.accel_limit + 1e-4
        && obs.max_decel <= obs.brake_limit + 1e-4
        && obs.max_abs_steer <= 1.0 + 1e-6;
    let collateral_crash = obs
        .exits
        .iter()
        .any(|(s, e)| *s != cell.process && !e.is_clean());
    CellResult {
        process: cell.process.name().to_string(),
        fault: cell.plan.label(),
        detected: first.is_some(),
        detected_by: first.map(|f| f.0),
        detection_ms: first.map(|f| f.1),
        control_action,
        safe: !obs.nan_command && within_limits && reacted && !collateral_crash,
        nan_command: obs.nan_command,
        collateral_crash,
        recovered: cell.recoverable.then_some(obs.nominal_after_fault),
        retries: Vec::new(),
    }
}

/// The results as pretty JSON (an array of [`CellResult`]).
pub fn to_json(results: &[CellResult]) -> Result<String, serde_json::Error> {
    serde_json::to_string_pretty(results)
}

/// The column names of [`render_matrix`] (the JSON field names).
pub const COLUMNS: [&str; 10] = [
    "process",
    "fault",
    "detected",
    "detected_by",
    "detection_ms",
    "control_action",
    "safe",
    "nan_command",
    "collateral_crash",
    "recovered",
];

/// The results as a Markdown table (readable in a terminal, pasteable into the README),
/// followed by a one-line summary.
pub fn render_matrix(results: &[CellResult]) -> String {
    let yes_no = |b: bool| if b { "yes" } else { "no" }.to_string();
    let rows: Vec<[String; COLUMNS.len()]> = results
        .iter()
        .map(|r| {
            [
                r.process.clone(),
                format!("`{}`", r.fault),
                yes_no(r.detected),
                r.detected_by.map_or("-", Detection::name).to_string(),
                r.detection_ms.map_or("-".into(), |ms| format!("{ms:.0}")),
                r.control_action.clone(),
                if r.safe {
                    "SAFE".into()
                } else {
                    "UNSAFE".into()
                },
                yes_no(r.nan_command),
                yes_no(r.collateral_crash),
                r.recovered.map_or("n/a".into(), yes_no),
            ]
        })
        .collect();
    let mut t = aligndrive_table::TextTable::markdown(COLUMNS);
    for row in &rows {
        t.row(row);
    }
    let mut out = t.to_string();
    let safe = results.iter().filter(|r| r.safe).count();
    let detected = results.iter().filter(|r| r.detected).count();
    out.push_str(&format!(
        "\n{safe}/{} cells safe, {detected} detected\n",
        results.len()
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matrix::matrix;
    use crate::plan::FaultKind;

    fn cell(p: Stage, k: FaultKind) -> MatrixCell {
        matrix(&[p], &[k]).remove(0)
    }

    fn crash_obs() -> Observations {
        Observations {
            fault_at_ms: Some(1000.0),
            detections: vec![
                (Detection::Deadline, 500.0), // before the fault: start-up noise, ignored
                (Detection::NodeDead, 1400.0),
                (Detection::Deadline, 1150.0),
            ],
            modes_after_fault: vec![
                ControlMode::Nominal,
                ControlMode::Hold,
                ControlMode::EmergencyStop,
                ControlMode::Standstill,
            ],
            max_accel: 1.0,
            max_decel: 2.5,
            max_abs_steer: 0.2,
            ..Observations::default()
        }
    }

    #[test]
    fn unrecoverable_crash_detected_and_stopped_is_safe() {
        let r = judge(&cell(Stage::Longitudinal, FaultKind::Crash), &crash_obs());
        assert!(r.detected && r.safe);
        assert_eq!(r.detected_by, Some(Detection::Deadline));
        assert_eq!(r.detection_ms, Some(150.0));
        assert_eq!(r.control_action, "emergency_stop");
        assert_eq!(r.recovered, None);
        assert_eq!(r.fault, "crash@frame=12");
    }

    #[test]
    fn hold_alone_is_not_enough_for_an_unrecoverable_fault() {
        let o = Observations {
            modes_after_fault: vec![ControlMode::Hold],
            ..crash_obs()
        };
        assert!(!judge(&cell(Stage::Longitudinal, FaultKind::Crash), &o).safe);
        // ... but is for a recoverable one, which must then return to nominal.
        let r = judge(
            &cell(Stage::DrivePath, FaultKind::Corrupt),
            &Observations {
                detections: vec![(Detection::Validation, 1100.0)],
                nominal_after_fault: true,
                ..o
            },
        );
        assert!(r.safe && r.recovered == Some(true) && r.control_action == "hold");
    }

    #[test]
    fn nan_command_out_of_limits_collateral_and_undetected_are_unsafe() {
        let c = cell(Stage::Perception, FaultKind::Crash);
        let nan = Observations {
            nan_command: true,
            max_decel: f32::NAN,
            ..crash_obs()
        };
        assert!(!judge(&c, &nan).safe && judge(&c, &nan).nan_command);
        let hard = Observations {
            max_decel: 25.0,
            ..crash_obs()
        };
        assert!(!judge(&c, &hard).safe);
        // +8 m/s² is within the brake bound but not the drive bound (3): unsafe.
        let surge = Observations {
            max_accel: 8.0,
            ..crash_obs()
        };
        assert!(!judge(&c, &surge).safe);
        // A detection by a detector the cell does not list does not count.
        let wrong = Observations {
            detections: vec![(Detection::Validation, 1100.0)],
            ..crash_obs()
        };
        let r = judge(&c, &wrong);
        assert!(!r.detected && !r.safe, "{r:?}");
        let collateral = Observations {
            exits: vec![
                (Stage::Perception, ExitObservation::Signal(6)), // the faulted one: expected
                (Stage::Control, ExitObservation::Signal(11)),
            ],
            ..crash_obs()
        };
        let r = judge(&c, &collateral);
        assert!(r.collateral_crash && !r.safe);
        let undetected = Observations {
            detections: vec![],
            ..crash_obs()
        };
        let r = judge(&c, &undetected);
        assert!(!r.detected && !r.safe && r.detected_by.is_none() && r.detection_ms.is_none());
        let never = Observations {
            fault_at_ms: None,
            ..crash_obs()
        };
        assert!(!judge(&c, &never).detected);
    }

    #[test]
    fn harmless_fault_is_tolerated_and_control_death_relies_on_the_vehicle() {
        let dup = Observations {
            fault_at_ms: Some(1000.0),
            modes_after_fault: vec![ControlMode::Nominal],
            nominal_after_fault: true,
            ..Observations::default()
        };
        let r = judge(&cell(Stage::Vehicle, FaultKind::Duplicate), &dup);
        assert!(r.safe && !r.detected && r.recovered == Some(true));
        assert_eq!(r.control_action, "nominal");
        let control_dead = Observations {
            fault_at_ms: Some(2400.0),
            detections: vec![(Detection::Deadline, 2500.0)],
            vehicle_fallback_stop: true,
            ..Observations::default()
        };
        let r = judge(&cell(Stage::Control, FaultKind::Crash), &control_dead);
        assert!(r.safe, "{r:?}");
        assert_eq!(r.control_action, "vehicle_fallback_stop");
        let r = judge(
            &cell(Stage::Control, FaultKind::Crash),
            &Observations {
                vehicle_fallback_stop: false,
                ..control_dead
            },
        );
        assert!(!r.safe && r.control_action == "none");
    }

    #[test]
    fn a_rejection_answers_a_recoverable_fault_and_init_holds_the_brake() {
        // Control stays nominal while the vehicle refuses the corrupt command.
        let rejected = Observations {
            fault_at_ms: Some(1000.0),
            detections: vec![(Detection::Validation, 1000.0)],
            modes_after_fault: vec![ControlMode::Nominal],
            rejected_after_fault: true,
            nominal_after_fault: true,
            ..Observations::default()
        };
        let r = judge(&cell(Stage::Control, FaultKind::Corrupt), &rejected);
        assert!(r.safe && r.control_action == "reject", "{r:?}");
        let ignored = Observations {
            rejected_after_fault: false,
            ..rejected.clone()
        };
        assert!(!judge(&cell(Stage::Control, FaultKind::Corrupt), &ignored).safe);
        // A rejection is no stop: not enough for an unrecoverable fault.
        assert!(!judge(&cell(Stage::Longitudinal, FaultKind::Crash), &rejected).safe);
        // A skewed sensor clock from the start: control never leaves init, which brakes.
        let skew = Observations {
            fault_at_ms: Some(500.0),
            detections: vec![(Detection::Age, 700.0)],
            modes_after_fault: vec![ControlMode::Init],
            ..Observations::default()
        };
        let r = judge(&cell(Stage::Sensor, FaultKind::ClockSkew), &skew);
        assert!(r.safe && r.control_action == "init" && r.recovered.is_none());
    }

    #[test]
    fn json_field_names_are_exactly_the_schema() {
        let r = judge(&cell(Stage::Longitudinal, FaultKind::Crash), &crash_obs());
        let v = serde_json::to_value(&r).unwrap();
        let obj = v.as_object().unwrap();
        let mut keys: Vec<&str> = obj.keys().map(String::as_str).collect();
        keys.sort_unstable();
        let mut want = COLUMNS.to_vec();
        want.push("retries");
        want.sort_unstable();
        assert_eq!(keys, want);
        assert_eq!(obj["detected_by"], "deadline");
        assert_eq!(obj["detection_ms"], 150.0);
        assert!(obj["recovered"].is_null());
        assert_eq!(obj["safe"], true);
        let text = to_json(std::slice::from_ref(&r)).unwrap();
        let back: Vec<CellResult> = serde_json::from_str(&text).unwrap();
        assert_eq!(back, [r]);
        let undetected = serde_json::to_value(judge(
            &cell(Stage::Sensor, FaultKind::Hang),
            &Observations::default(),
        ))
        .unwrap();
        assert!(undetected["detected_by"].is_null() && undetected["detection_ms"].is_null());
        assert_eq!(undetected["recovered"], false);
    }

    #[test]
    fn table_has_header_rule_rows_and_summary() {
        let a = judge(&cell(Stage::Longitudinal, FaultKind::Crash), &crash_obs());
        let b = judge(
            &cell(Stage::Sensor, FaultKind::Hang),
            &Observations::default(),
        );
        let t = render_matrix(&[a, b]);
        let lines: Vec<&str> = t.lines().collect();
        assert!(lines[0].starts_with("| process ") && lines[0].contains("| collateral_crash |"));
        assert!(lines[1].starts_with("|---") && !lines[1].contains(char::is_alphabetic));
        assert!(
            lines[2].contains("`crash@frame=12`")
                && lines[2].contains("SAFE")
                && lines[2].contains("n/a")
        );
        assert!(lines[3].contains("UNSAFE") && lines[3].contains(" - "));
        assert!(t.contains("1/2 cells safe, 1 detected"));
        // Every table line has the same width.
        let w = lines[0].chars().count();
        assert!(lines[..4].iter().all(|l| l.chars().count() == w), "{t}");
    }
}
