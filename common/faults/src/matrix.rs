//! The fault matrix of `aligndrive faults`: every process × every applicable fault kind, with
//! the concrete plan used, whether the pipeline should recover, and what should detect it.
//!
//! The closed-loop runner (start the pipeline with the plan, watch health and commands) lives
//! with the launcher behind [`MatrixRunner`]; the judgement of one run is
//! [`crate::report::judge`], plain code over plain observations.

use aligndrive_contracts::{STAGES, Stage};
use serde::{Deserialize, Serialize};

use crate::plan::{Corruption, FaultKind, FaultParams, FaultPlan};
use crate::report::CellResult;

/// What should notice a fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum Detection {
    /// A consumer's arrival deadline was missed.
    Deadline,
    /// The producer's node was reported dead (crash).
    NodeDead,
    /// The producer left cleanly (its notifier was dropped).
    NodeExited,
    /// A consumer's validation refused the data (non-finite, out of range, bad shape).
    Validation,
    /// A data-age check refused the data (sensor time too old or in the future).
    Age,
    /// The launcher saw the process late to report ready.
    Startup,
}

impl Detection {
    /// Snake-case name (as in JSON).
    pub const fn name(self) -> &'static str {
        match self {
            Detection::Deadline => "deadline",
            Detection::NodeDead => "node_dead",
            Detection::NodeExited => "node_exited",
            Detection::Validation => "validation",
            Detection::Age => "age",
            Detection::Startup => "startup",
        }
    }
}

/// One cell of the matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct MatrixCell {
    /// The faulted process.
    pub process: Stage,
    /// The kind.
    pub kind: FaultKind,
    /// The concrete plan (`plan.to_string()` is the `--fault` value).
    pub plan: FaultPlan,
    /// Whether the pipeline should return to nominal after the fault.
    pub recoverable: bool,
    /// What should detect it, any of these (empty: harmless, must be tolerated).
    pub expected: Vec<Detection>,
}

/// When the matrix triggers faults, and how fast each process publishes (frames are counted
/// per publisher, so the trigger frame depends on the rate).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatrixTiming {
    /// Publish rate of each process (Hz), indexed by [`Stage`].
    pub rates_hz: [f32; STAGES],
    /// Time after a process's first publish at which its fault starts (s).
    pub trigger_s: f32,
}

impl Default for MatrixTiming {
    /// The configuration defaults: 10 Hz frames, control 20 Hz, vehicle 50 Hz; faults at 1.2 s
    /// (frame 12 of a 10 Hz stage).
    fn default() -> Self {
        Self {
            rates_hz: [10.0, 10.0, 10.0, 10.0, 20.0, 50.0],
            trigger_s: 1.2,
        }
    }
}

impl MatrixTiming {
    fn frames(&self, process: Stage, seconds: f32) -> u64 {
        (seconds * self.rates_hz[process.index()]).round().max(0.0) as u64
    }

    /// Frames of `process` in `seconds` when each is delayed by `delay_ms` (at least one).
    fn delayed_frames(&self, process: Stage, seconds: f32, delay_ms: i64) -> u64 {
        let period = (1.0 / self.rates_hz[process.index()]).max(delay_ms as f32 / 1000.0);
        ((seconds / period).round() as u64).max(1)
    }
}

/// The delay of the matrix's `delay` cells (ms).
const DELAY_MS: i64 = 400;

/// Whether `kind` applies to `process`: a clock skew matters where a sensor time is
/// stamped: the camera's frames and the vehicle's states (the ego feedback of control and of
/// the sensor); a SIGSTOP is the safety path's (control, vehicle) cell, where no restart
/// papers over it; every other kind applies everywhere.
pub fn applicable(process: Stage, kind: FaultKind) -> bool {
    match kind {
        FaultKind::ClockSkew => matches!(process, Stage::Sensor | Stage::Vehicle),
        FaultKind::Stop => matches!(process, Stage::Control | Stage::Vehicle),
        _ => true,
    }
}

/// Whether the pipeline should return to nominal after `kind` (a dead process is not
/// restarted on the safety path, and a skewed clock stays skewed).
pub fn recoverable(kind: FaultKind) -> bool {
    !matches!(
        kind,
        FaultKind::Crash | FaultKind::Exit | FaultKind::ClockSkew | FaultKind::Stop
    )
}

/// What should detect `kind` (empty: harmless, must be tolerated).
pub fn expected(kind: FaultKind) -> Vec<Detection> {
    match kind {
        FaultKind::Crash => vec![Detection::Deadline, Detection::NodeDead],
        FaultKind::Exit => vec![Detection::Deadline, Detection::NodeExited],
        // A timing fault shows as a missed arrival deadline or, where the late or missing
        // sample's successor arrives in time but old, as its data age.
        FaultKind::Hang | FaultKind::Delay | FaultKind::Drop => {
            vec![Detection::Deadline, Detection::Age]
        }
        FaultKind::Stop => vec![Detection::Deadline, Detection::NodeDead],
        FaultKind::Freeze | FaultKind::ClockSkew => vec![Detection::Age],
        FaultKind::Corrupt => vec![Detection::Validation],
        FaultKind::SlowStart => vec![Detection::Startup],
        _ => Vec::new(),
    }
}

/// The drop probability of a `drop` cell: 0.7, but 0.95 for the vehicle. Its states come at
/// 50 Hz and control's deadline spans 15 of them (tiny, default): at 0.7 the seeded pattern's
/// longest gap over the 3 s window is 9 periods (180 ms), a degradation control rightly
/// tolerates, and the cell's detection depended on scheduling jitter (seen: detected under
/// load, undetected on a quiet machine). At 0.95 the longest gap is 78 periods (1.56 s), so
/// the deadline must fire (`drop_cells_outlast_their_consumer_deadline` in the services'
/// matrix selection checks it against the configuration).
pub fn drop_p(process: Stage) -> f64 {
    if process == Stage::Vehicle { 0.95 } else { 0.7 }
}

/// The concrete plan of a matrix cell: crash / exit (code 3) / hang 2 s / delay 400 ms for
/// 1 s (counted in delayed frames) / drop p = [`drop_p`] for 3 s / duplicate 2 s / freeze 2 s / corrupt NaN once at the trigger
/// frame; clock skew −500 ms; slow start 3 s.
pub fn cell_plan(process: Stage, kind: FaultKind, timing: &MatrixTiming) -> FaultPlan {
    let at = timing.frames(process, timing.trigger_s);
    let lasting = |s: f32| Some(timing.frames(process, s).max(1));
    let p = FaultParams::default();
    let params = match kind {
        FaultKind::Crash | FaultKind::Stop => FaultParams {
            frame: Some(at),
            ..p
        },
        FaultKind::Exit => FaultParams {
            code: Some(3),
            frame: Some(at),
            ..p
        },
        FaultKind::Hang => FaultParams {
            ms: Some(2000),
            frame: Some(at),
            ..p
        },
        FaultKind::Delay => FaultParams {
            ms: Some(DELAY_MS),
            frame: Some(at),
            // A delayed publisher's frames are at least the delay apart: count the window in
            // those, so that it lasts 1 s at 50 Hz too (not 50 × 400 ms).
            frames: Some(timing.delayed_frames(process, 1.0, DELAY_MS)),
            ..p
        },
        FaultKind::Drop => FaultParams {
            p: Some(drop_p(process)),
            frame: Some(at),
            frames: lasting(3.0),
            seed: Some(7),
            ..p
        },
        FaultKind::Duplicate | FaultKind::Freeze => FaultParams {
            frame: Some(at),
            frames: lasting(2.0),
            ..p
        },
        FaultKind::Corrupt => FaultParams {
            what: Some(Corruption::Nan),
            frame: Some(at),
            ..p
        },
        FaultKind::ClockSkew => FaultParams {
            ms: Some(-500),
            ..p
        },
        FaultKind::SlowStart => FaultParams {
            ms: Some(3000),
            ..p
        },
    };
    FaultPlan {
        process,
        kind,
        params,
    }
}

/// The matrix with the default timing ([`MatrixTiming::default`]).
pub fn matrix(processes: &[Stage], kinds: &[FaultKind]) -> Vec<MatrixCell> {
    matrix_with(processes, kinds, &MatrixTiming::default())
}

/// Every process × every applicable kind, in the order given.
pub fn matrix_with(
    processes: &[Stage],
    kinds: &[FaultKind],
    timing: &MatrixTiming,
) -> Vec<MatrixCell> {
    processes
        .iter()
        .flat_map(|&process| {
            kinds
                .iter()
                .filter(move |&&k| applicable(process, k))
                .map(move |&kind| MatrixCell {
                    process,
                    kind,
                    plan: cell_plan(process, kind, timing),
                    recoverable: recoverable(kind),
                    expected: expected(kind),
                })
        })
        .collect()
}

/// The cells as a Markdown table (`aligndrive faults --dry-run`): the `--fault` value, whether
/// the pipeline should recover, and what should detect the fault.
pub fn render_plan(cells: &[MatrixCell]) -> String {
    let mut t =
        aligndrive_table::TextTable::markdown(["--fault", "recoverable", "expected detection"]);
    for c in cells {
        let expected: Vec<&str> = c.expected.iter().map(|d| d.name()).collect();
        let expected = if expected.is_empty() {
            "none (tolerated)".to_string()
        } else {
            expected.join(" or ")
        };
        let rec = if c.recoverable { "yes" } else { "no" };
        t.row([format!("`{}`", c.plan), rec.to_owned(), expected]);
    }
    t.to_string()
}

/// Runs one cell in closed loop (the launcher's job): start the pipeline with `cell.plan`,
/// observe, and judge with [`crate::report::judge`].
pub trait MatrixRunner {
    /// Runs `cell` and reports its result.
    fn run_cell(&mut self, cell: &MatrixCell) -> CellResult;
}

/// Runs every cell in order.
pub fn run_matrix<R: MatrixRunner + ?Sized>(
    runner: &mut R,
    cells: &[MatrixCell],
) -> Vec<CellResult> {
    cells.iter().map(|c| runner.run_cell(c)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::{Observations, judge};

    #[test]
    fn full_matrix_has_every_applicable_cell_with_parseable_plans() {
        let cells = matrix(&Stage::ALL, &FaultKind::ALL);
        // 6 processes × 9 kinds, plus the sensor's and the vehicle's clock skew, plus the
        // SIGSTOP of control and of the vehicle.
        assert_eq!(cells.len(), 6 * 9 + 2 + 2);
        for c in &cells {
            let text = c.plan.to_string();
            assert_eq!(FaultPlan::parse(&text).as_ref(), Ok(&c.plan), "{text}");
            assert_eq!(c.plan.process, c.process);
        }
        let find = |p: Stage, k: FaultKind| {
            cells
                .iter()
                .find(|c| c.process == p && c.kind == k)
                .map(|c| c.plan.to_string())
        };
        assert_eq!(
            find(Stage::Longitudinal, FaultKind::Crash).as_deref(),
            Some("longitudinal=crash@frame=12")
        );
        assert_eq!(
            find(Stage::Control, FaultKind::Crash).as_deref(),
            Some("control=crash@frame=24")
        );
        assert_eq!(
            find(Stage::Perception, FaultKind::Hang).as_deref(),
            Some("perception=hang@ms=2000,frame=12")
        );
        assert_eq!(
            find(Stage::DrivePath, FaultKind::Corrupt).as_deref(),
            Some("drive_path=corrupt@what=nan,frame=12")
        );
        assert_eq!(
            find(Stage::Sensor, FaultKind::ClockSkew).as_deref(),
            Some("sensor=clock_skew@ms=-500")
        );
        assert_eq!(find(Stage::Control, FaultKind::ClockSkew), None);
        assert_eq!(
            find(Stage::Vehicle, FaultKind::Stop).as_deref(),
            Some("vehicle=stop@frame=60")
        );
        assert_eq!(find(Stage::Perception, FaultKind::Stop), None);
        let plan = render_plan(&cells);
        // The rows' cells, without the column padding.
        let rows: Vec<Vec<&str>> = plan
            .lines()
            .map(|l| l.trim_matches('|').split('|').map(str::trim).collect())
            .collect();
        assert_eq!(rows[0], ["--fault", "recoverable", "expected detection"]);
        assert!(
            rows.contains(&vec![
                "`sensor=crash@frame=12`",
                "no",
                "deadline or node_dead"
            ]),
            "{plan}"
        );
        assert!(
            rows.contains(&vec![
                "`vehicle=duplicate@frame=60,frames=100`",
                "yes",
                "none (tolerated)"
            ]),
            "{plan}"
        );
        let crash = &cells[0];
        assert!(!crash.recoverable && crash.expected.contains(&Detection::NodeDead));
    }

    #[test]
    fn the_docs_table_shows_the_plans_of_a_10_hz_stage() {
        let doc = include_str!("../../../docs/faults.md");
        let cells = matrix(&[Stage::Sensor], &FaultKind::ALL);
        for c in &cells {
            let row = format!(
                "| `{}` | {} |",
                c.plan.label(),
                if c.recoverable { "yes" } else { "no" }
            );
            assert!(doc.contains(&row), "docs/faults.md lacks `{row}`");
        }
    }

    struct Fake;
    impl MatrixRunner for Fake {
        fn run_cell(&mut self, cell: &MatrixCell) -> CellResult {
            judge(cell, &Observations::default())
        }
    }

    #[test]
    fn run_matrix_runs_each_cell_in_order() {
        let cells = matrix(&[Stage::Perception], &[FaultKind::Crash, FaultKind::Drop]);
        let r = run_matrix(&mut Fake, &cells);
        let faults: Vec<&str> = r.iter().map(|c| c.fault.as_str()).collect();
        assert_eq!(
            faults,
            ["crash@frame=12", "drop@p=0.7,frame=12,frames=30,seed=7"]
        );
    }
}
