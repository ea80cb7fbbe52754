//! The fault matrix in closed loop at `config/tiny.toml`, two cells at a time, each an
//! `aligndrive run --fault PLAN` with its own service and iceoryx2 prefixes, observed from this
//! process (`aligndrive faults`' runner).
//!
//! The default run takes the representative subset (`REPRESENTATIVE`: every fault kind, every
//! process, every detector, 16 cells, a few minutes on 2 cores); the whole matrix (65 cells,
//! about 12 minutes) is `--ignored` and `aligndrive faults`. Both judge every cell the same way.
//!
//! For every cell: the fault took effect during nominal driving (slow start, clock skew: from
//! the first publish), something listed for the cell detected it, control stopped or degraded
//! or a consumer rejected the bad sample (`judge`'s `safe`), no NaN or out-of-range command, no
//! other process died, and nominal driving came back after a recoverable fault.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use aligndrive_contracts::Stage;
use aligndrive_faults::{FaultKind, MatrixCell};
use aligndrive_services::cmd::faults::{
    CellOutcome, DEFAULT_TRIGGER_S, MAX_RETRIES, MatrixOptions, REPRESENTATIVE, frames_for,
    full_cells, precondition_failure, progress_line, report_json, representative_cells,
    run_with_retries, timing_for,
};

fn problems(o: &CellOutcome) -> Vec<String> {
    let r = &o.result;
    let mut p = Vec::new();
    let mut check = |ok: bool, what: &str| {
        if !ok {
            p.push(what.to_string());
        }
    };
    let why = precondition_failure(o).unwrap_or_default();
    check(
        why.is_empty(),
        &format!("preconditions not met after its retries: {why}"),
    );
    // A duplicate is harmless by design (no expected detector): consumers that take the
    // newest sample never see the second copy, so it only has to be tolerated.
    check(
        r.detected || o.cell.expected.is_empty(),
        "not detected by a detector listed for the cell",
    );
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

fn tiny() -> (aligndrive_config::Config, std::path::PathBuf) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cfg_path = std::path::absolute(root.join("config/tiny.toml")).unwrap();
    (
        aligndrive_services::load_config(Some(&cfg_path)).unwrap(),
        cfg_path,
    )
}

/// Runs `cells` two at a time (retrying only a run whose preconditions were not met and that
/// broke no safety rule, every retry listed), prints the table and asserts every cell.
fn run_and_judge(cells: &[MatrixCell], cfg: aligndrive_config::Config, cfg_path: &Path, tag: &str) {
    let log_dir =
        std::env::temp_dir().join(format!("aligndrive-{tag}-test-{}", std::process::id()));
    std::fs::create_dir_all(&log_dir).unwrap();
    let opts = MatrixOptions {
        frames: frames_for(&cfg, DEFAULT_TRIGGER_S),
        trigger_s: DEFAULT_TRIGGER_S,
        cfg,
        config_path: Some(cfg_path.to_path_buf()),
        launcher: env!("CARGO_BIN_EXE_aligndrive").into(),
        parallel: 2,
        // Per test, not per run: iceoryx2 keeps one small file per prefix.
        tag: tag.into(),
        log_dir: log_dir.clone(),
        stop: Arc::new(AtomicBool::new(false)),
    };
    let t0 = Instant::now();
    let n = cells.len();
    // Two closed loops share 2 cores; a starved run can miss its preconditions (the fault
    // never fired, no nominal phase before it) without testing anything: only such a run is
    // run again, alone, and never one with a safety violation (`run_with_retries`). Every
    // retry is listed here and in the results.
    let outcomes = run_with_retries(&opts, cells, MAX_RETRIES, &|i, o| {
        eprintln!("{}", progress_line(i, n, o))
    });
    assert_eq!(outcomes.len(), n);
    for o in outcomes.iter().filter(|o| !o.result.retries.is_empty()) {
        eprintln!(
            "retried: {}={}: {}",
            o.result.process,
            o.result.fault,
            o.result.retries.join("; ")
        );
    }
    let results: Vec<_> = outcomes.iter().map(|o| o.result.clone()).collect();
    eprintln!("{}", aligndrive_faults::render_matrix(&results));
    // ALIGNDRIVE_MATRIX_JSON=FILE keeps this run's report (commit, date, machine, cells).
    if let Some(p) = std::env::var_os("ALIGNDRIVE_MATRIX_JSON") {
        let doc = report_json(&opts, &results, t0.elapsed().as_secs_f64());
        std::fs::write(&p, format!("{doc:#}\n")).unwrap();
    }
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

#[test]
fn representative_cells_of_the_fault_matrix_are_detected_and_handled_safely() {
    let (cfg, cfg_path) = tiny();
    let timing = timing_for(&cfg, DEFAULT_TRIGGER_S);
    let cells = representative_cells(&cfg, &timing).unwrap();
    assert_eq!(cells.len(), REPRESENTATIVE.len());
    run_and_judge(&cells, cfg, &cfg_path, "tfr");
}

#[test]
#[ignore = "the whole matrix (65 cells, about 12 minutes on 2 cores); the default run takes its \
            representative subset. Run it with `cargo test --release -p aligndrive-services \
            --test fault_matrix -- --ignored` or `aligndrive faults --config config/tiny.toml`."]
fn every_cell_of_the_fault_matrix_is_detected_and_handled_safely() {
    let (cfg, cfg_path) = tiny();
    let timing = timing_for(&cfg, DEFAULT_TRIGGER_S);
    let cells = full_cells(&cfg, &Stage::ALL, &FaultKind::ALL, &timing).unwrap();
    // 6 processes x 11 kinds, clock skew only where a sensor time is stamped (sensor,
    // vehicle), SIGSTOP only on the safety path (control, vehicle), plus wrong-shape and
    // out-of-range corruption of each frame stage and of the vehicle state.
    assert_eq!(cells.len(), 58 + 7);
    run_and_judge(&cells, cfg, &cfg_path, "tfm");
}
