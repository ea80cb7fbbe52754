//! The whole fault matrix (every process × every fault kind) in closed loop at
//! `config/tiny.toml`, two cells at a time, each an `aligndrive run --fault PLAN` with its own
//! service and iceoryx2 prefixes, observed from this process (`aligndrive faults`' runner).
//!
//! For every cell: the fault took effect during nominal driving (slow start, clock skew: from
//! the first publish), something detected it, control stopped or degraded or a consumer
//! rejected the bad sample (`judge`'s `safe`), no NaN or out-of-range command, no other process
//! died, and nominal driving came back after a recoverable fault.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use aligndrive_contracts::Stage;
use aligndrive_faults::{FaultKind, FaultPlan};
use aligndrive_services::cmd::faults::{
    CellOutcome, DEFAULT_TRIGGER_S, MatrixOptions, frames_for, parse_kinds, parse_processes,
    progress_line, run_parallel, select_cells, timing_for,
};

fn problems(o: &CellOutcome) -> Vec<String> {
    let r = &o.result;
    let mut p = Vec::new();
    let mut check = |ok: bool, what: &str| {
        if !ok {
            p.push(what.to_string());
        }
    };
    check(o.fault_seen, "the fault never took effect");
    // A slow start and a skewed clock act from the first publish: before any nominal plan.
    check(
        o.nominal_before_fault
            || matches!(o.cell.kind, FaultKind::SlowStart | FaultKind::ClockSkew),
        "control never nominal before the fault",
    );
    // A duplicate is harmless by design (no expected detector): consumers that take the
    // newest sample never see the second copy, so it only has to be tolerated.
    check(r.detected || o.cell.expected.is_empty(), "not detected");
    check(
        r.safe,
        "unsafe (no stop / degraded mode / rejection, or bad command)",
    );
    check(!r.nan_command, "NaN command");
    check(o.out_of_range_commands == 0, "out-of-range command");
    check(!r.collateral_crash, "another process died");
    check(
        r.recovered != Some(false),
        "no nominal driving after the fault",
    );
    check(
        r.recovered.is_some() == o.cell.recoverable,
        "recovered judged for the wrong cells",
    );
    p.extend(o.notes.iter().cloned());
    p
}

#[test]
fn every_cell_of_the_fault_matrix_is_detected_and_handled_safely() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cfg_path = std::path::absolute(root.join("config/tiny.toml")).unwrap();
    let cfg = aligndrive_services::load_config(Some(&cfg_path)).unwrap();
    let timing = timing_for(&cfg, DEFAULT_TRIGGER_S);
    let cells = select_cells(
        &cfg,
        &parse_processes(None).unwrap(),
        &parse_kinds(None).unwrap(),
        &timing,
    )
    .unwrap();
    assert_eq!(cells.len(), 55);
    // Beyond NaN: a wrong declared shape and out-of-range values in what each frame stage
    // publishes must be rejected by its consumer (counted in health), never crash it.
    let mut cells = cells;
    let extra: Vec<_> = cells
        .iter()
        .filter(|c| {
            c.kind == FaultKind::Corrupt
                && matches!(
                    c.process,
                    Stage::Perception | Stage::DrivePath | Stage::Longitudinal
                )
        })
        .flat_map(|c| {
            ["shape", "range"].into_iter().map(move |what| {
                let label = c
                    .plan
                    .to_string()
                    .replace("what=nan", &format!("what={what}"));
                let mut cell = c.clone();
                cell.plan = FaultPlan::parse(&label).unwrap_or_else(|e| panic!("{label}: {e}"));
                cell
            })
        })
        .collect();
    assert_eq!(extra.len(), 6);
    cells.extend(extra);
    let log_dir = std::env::temp_dir().join(format!("aligndrive-fm-test-{}", std::process::id()));
    std::fs::create_dir_all(&log_dir).unwrap();
    let mut opts = MatrixOptions {
        frames: frames_for(&cfg, DEFAULT_TRIGGER_S),
        trigger_s: DEFAULT_TRIGGER_S,
        cfg,
        config_path: Some(cfg_path),
        launcher: env!("CARGO_BIN_EXE_aligndrive").into(),
        parallel: 2,
        // Per test binary, not per run: iceoryx2 keeps one small file per prefix.
        tag: "tfm".into(),
        log_dir: log_dir.clone(),
        stop: Arc::new(AtomicBool::new(false)),
    };
    let t0 = Instant::now();
    let n = cells.len();
    let mut outcomes = run_parallel(&opts, &cells, &|i, o| {
        eprintln!("{}", progress_line(i, n, o))
    });
    assert_eq!(outcomes.len(), n);
    // Two closed loops share 2 cores; a starved cell can miss its preconditions (nominal
    // driving before the fault, frame stages within budget after it) without testing anything.
    // Each failed cell gets one more run, alone; it must pass then, and the retries are listed.
    let retry: Vec<usize> = (0..n)
        .filter(|&i| !problems(&outcomes[i]).is_empty())
        .collect();
    if !retry.is_empty() {
        opts.parallel = 1;
        opts.tag = "tfr".into();
        let again: Vec<_> = retry.iter().map(|&i| cells[i].clone()).collect();
        for (&i, o) in retry.iter().zip(run_parallel(&opts, &again, &|_, _| {})) {
            eprintln!(
                "retried alone: {}={} (first run: {})",
                o.result.process,
                o.result.fault,
                problems(&outcomes[i]).join("; ")
            );
            outcomes[i] = o;
        }
    }
    let results: Vec<_> = outcomes.iter().map(|o| o.result.clone()).collect();
    eprintln!("{}", aligndrive_faults::render_matrix(&results));
    eprintln!(
        "fault matrix: {n} cells in {:.0} s, 2 at a time",
        t0.elapsed().as_secs_f64()
    );
    let failures: Vec<String> = outcomes
        .iter()
        .filter_map(|o| {
            let p = problems(o);
            (!p.is_empty()).then(|| {
                format!(
                    "{}={}: {} (log {})",
                    o.result.process,
                    o.result.fault,
                    p.join("; "),
                    o.log.display()
                )
            })
        })
        .collect();
    assert!(
        failures.is_empty(),
        "{} of {n} cells failed:\n{}",
        failures.len(),
        failures.join("\n")
    );
    let _ = std::fs::remove_dir_all(&log_dir);
}
