//! Which cells run, and their timing: the `--only` / `--kinds` selection, the trigger and
//! the frames per cell from the configuration's rates, recoverability under the restart
//! policies, and how long each fault acts.

use aligndrive_config::Config;
use aligndrive_config::runtime::RestartPolicy;
use aligndrive_contracts::Stage;
use aligndrive_faults::{Corruption, FaultKind, MatrixCell, MatrixTiming, matrix_with};

use super::LONGEST_FAULT_S;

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

/// Highest speed the matrix's closed loop reaches before a fault (m/s; up to 7 measured at
/// tiny): a latched minimal-risk manoeuvre from it at the comfort deceleration takes
/// `DRIVING_SPEED_BOUND / |comfort_decel|` seconds to standstill.
pub const DRIVING_SPEED_BOUND: f32 = 8.0;

/// Frames per cell: the trigger, the longest fault, recovery (the latched manoeuvre to
/// standstill from [`DRIVING_SPEED_BOUND`], then `release_valid_plans` frames) and two seconds
/// of nominal driving after it.
pub fn frames_for(cfg: &Config, trigger_s: f32) -> u64 {
    let r = &cfg.runtime;
    let s = &r.safe_stop;
    let stop_s = DRIVING_SPEED_BOUND / (-s.comfort_decel).max(0.1);
    let plans = s.release_valid_plans.max(s.recover_valid_plans);
    let recovery_s = stop_s + plans as f32 / r.frame_hz + 2.0;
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

/// The corruptions beyond NaN that every full run adds: a wrong declared shape and
/// out-of-range values in what each frame stage publishes (its consumer must reject them,
/// counted in health, never crash), and an out-of-range vehicle state (control's and the
/// sensor's ego input). Each is the `corrupt` cell of that process with another `what`.
pub const EXTRA_CORRUPTIONS: [(Stage, Corruption); 7] = [
    (Stage::Perception, Corruption::Shape),
    (Stage::Perception, Corruption::OutOfRange),
    (Stage::DrivePath, Corruption::Shape),
    (Stage::DrivePath, Corruption::OutOfRange),
    (Stage::Longitudinal, Corruption::Shape),
    (Stage::Longitudinal, Corruption::OutOfRange),
    (Stage::Vehicle, Corruption::OutOfRange),
];

/// The full matrix of a selection: [`select_cells`] plus, for every selected `corrupt` cell,
/// its [`EXTRA_CORRUPTIONS`] (what `aligndrive faults` and the full test run: 65 cells for
/// every process and kind).
pub fn full_cells(
    cfg: &Config,
    processes: &[Stage],
    kinds: &[FaultKind],
    timing: &MatrixTiming,
) -> Result<Vec<MatrixCell>, SelectError> {
    let mut cells = select_cells(cfg, processes, kinds, timing)?;
    let mut extra = Vec::new();
    for (process, what) in EXTRA_CORRUPTIONS {
        let Some(c) = cells
            .iter()
            .find(|c| c.process == process && c.kind == FaultKind::Corrupt)
        else {
            continue;
        };
        extra.push(with_what(c, what));
    }
    cells.extend(extra);
    Ok(cells)
}

/// `cell` (a `corrupt@what=nan` cell) corrupting `what` instead.
fn with_what(cell: &MatrixCell, what: Corruption) -> MatrixCell {
    let mut c = cell.clone();
    c.plan.params.what = Some(what);
    c
}

/// The cells of the default test run (`cargo test`, `aligndrive faults --representative`):
/// every fault kind at least once, every process at least once as the faulted one, every
/// detector the matrix expects (node_dead, node_exited, deadline, age, validation, startup)
/// and the tolerated duplicate, both SIGSTOPs of the safety path, a restarted stage, each
/// corruption (`nan`, `shape`, `range`, the vehicle state) and the cell that last failed
/// (`longitudinal=delay`). Each is the full matrix's cell, with the same plan and judge:
/// the subset only runs fewer of them, never a weaker check.
pub const REPRESENTATIVE: [(Stage, FaultKind, Option<Corruption>); 16] = [
    (Stage::Sensor, FaultKind::Exit, None),
    (Stage::Sensor, FaultKind::Drop, None),
    (Stage::Perception, FaultKind::Crash, None),
    (
        Stage::Perception,
        FaultKind::Corrupt,
        Some(Corruption::OutOfRange),
    ),
    (Stage::Perception, FaultKind::Duplicate, None),
    (Stage::DrivePath, FaultKind::Hang, None),
    (Stage::DrivePath, FaultKind::Corrupt, Some(Corruption::Nan)),
    (Stage::Longitudinal, FaultKind::Delay, None),
    (
        Stage::Longitudinal,
        FaultKind::Corrupt,
        Some(Corruption::Shape),
    ),
    (Stage::Longitudinal, FaultKind::SlowStart, None),
    (Stage::Control, FaultKind::Crash, None),
    (Stage::Control, FaultKind::Freeze, None),
    (Stage::Control, FaultKind::Stop, None),
    (Stage::Vehicle, FaultKind::Stop, None),
    (Stage::Vehicle, FaultKind::ClockSkew, None),
    (
        Stage::Vehicle,
        FaultKind::Corrupt,
        Some(Corruption::OutOfRange),
    ),
];

/// The [`REPRESENTATIVE`] cells of `cfg`'s full matrix ([`full_cells`]), in that order.
pub fn representative_cells(
    cfg: &Config,
    timing: &MatrixTiming,
) -> Result<Vec<MatrixCell>, SelectError> {
    let all = full_cells(cfg, &Stage::ALL, &FaultKind::ALL, timing)?;
    Ok(REPRESENTATIVE
        .iter()
        .filter_map(|&(process, kind, what)| {
            all.iter()
                .find(|c| {
                    c.process == process
                        && c.kind == kind
                        && (what.is_none() || c.plan.params.what == what)
                })
                .cloned()
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Config {
        Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap()
    }

    /// The vehicle's drop cell must be detectable by construction: its seeded pattern (the
    /// injector decides each frame from seed, process and frame only) holds a gap of at least
    /// twice control's vehicle-state deadline, so the verdict never hangs on scheduling jitter.
    #[cfg(feature = "fault-injection")]
    #[test]
    fn drop_cells_outlast_their_consumer_deadline() {
        use aligndrive_faults::{FaultInjector, PublishAction};
        let cfg = tiny();
        let timing = timing_for(&cfg, crate::cmd::faults::DEFAULT_TRIGGER_S);
        let cells = full_cells(&cfg, &[Stage::Vehicle], &[FaultKind::Drop], &timing).unwrap();
        assert_eq!(cells.len(), 1);
        let k = Stage::Vehicle.index();
        let period_ms = cfg.runtime.producer_periods_ms()[k];
        let deadline_ms = cfg.runtime.stage_budgets()[k].deadline_ms as f64;
        let mut inj = FaultInjector::new(Some(cells[0].plan.clone())).unwrap();
        let (mut longest, mut run) = (0u64, 0u64);
        for f in 0..2_000u64 {
            let skip = inj.before_publish(f, f * (period_ms * 1e6) as u64) == PublishAction::Skip;
            run = if skip { run + 1 } else { 0 };
            longest = longest.max(run);
        }
        let gap_ms = (longest + 1) as f64 * period_ms;
        assert!(
            gap_ms >= 2.0 * deadline_ms,
            "{}: longest gap {gap_ms} ms against a {deadline_ms} ms deadline",
            cells[0].plan
        );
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
        assert_eq!(cells.len(), 58);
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
        // (4 s trigger + 3 s fault + 8 s stop + 5 plans at 5 Hz + 2 s) at 5 Hz.
        assert_eq!(frames_for(&cfg, 4.0), 90);
    }

    #[test]
    fn the_full_matrix_adds_the_extra_corruptions() {
        let cfg = tiny();
        let timing = timing_for(&cfg, 4.0);
        let cells = full_cells(&cfg, &Stage::ALL, &FaultKind::ALL, &timing).unwrap();
        assert_eq!(cells.len(), 58 + 7);
        let labels: Vec<String> = cells.iter().map(|c| c.plan.to_string()).collect();
        assert!(labels.contains(&"drive_path=corrupt@what=shape,frame=20".to_string()));
        assert!(labels.contains(&"vehicle=corrupt@what=range,frame=200".to_string()));
        // A selection without `corrupt` has no extras; one process gets only its own.
        let hangs = full_cells(&cfg, &Stage::ALL, &[FaultKind::Hang], &timing).unwrap();
        assert_eq!(hangs.len(), 6);
        let p = full_cells(&cfg, &[Stage::Perception], &FaultKind::ALL, &timing).unwrap();
        assert_eq!(p.len(), 9 + 2);
    }

    #[test]
    fn the_representative_subset_covers_every_kind_process_and_detector() {
        use std::collections::HashSet;
        let cfg = tiny();
        let timing = timing_for(&cfg, 4.0);
        let cells = representative_cells(&cfg, &timing).unwrap();
        assert_eq!(
            cells.len(),
            REPRESENTATIVE.len(),
            "every entry names a real cell"
        );
        let kinds: HashSet<_> = cells.iter().map(|c| c.kind).collect();
        assert_eq!(kinds.len(), FaultKind::ALL.len());
        let processes: HashSet<_> = cells.iter().map(|c| c.process).collect();
        assert_eq!(processes.len(), Stage::ALL.len());
        let detectors: HashSet<_> = cells.iter().flat_map(|c| c.expected.clone()).collect();
        let all: HashSet<_> = full_cells(&cfg, &Stage::ALL, &FaultKind::ALL, &timing)
            .unwrap()
            .iter()
            .flat_map(|c| c.expected.clone())
            .collect();
        assert_eq!(detectors, all);
        let whats: HashSet<_> = cells.iter().filter_map(|c| c.plan.params.what).collect();
        assert_eq!(whats.len(), 3, "nan, shape and range: {whats:?}");
        assert!(
            cells
                .iter()
                .any(|c| c.recoverable && c.kind == FaultKind::Crash)
        );
        let unique: HashSet<String> = cells.iter().map(|c| c.plan.to_string()).collect();
        assert_eq!(unique.len(), cells.len());
    }
}
