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
//!
//! The code by job: [`select`] (which cells, their timing), [`watch`] (observations of one
//! run), [`runner`] (one launcher per cell, in parallel, and the retry rule), [`report`] (the
//! JSON record of a run: commit, date, machine); this module is the command line.

mod report;
mod runner;
mod select;
mod watch;

use std::path::PathBuf;
use std::time::Instant;

use aligndrive_faults::CellResult;

pub use report::report_json;
pub use runner::{
    CellOutcome, MatrixOptions, ProcessRunner, precondition_failure, progress_line, run_parallel,
    run_with_retries, safety_violation,
};
pub use select::{
    EXTRA_CORRUPTIONS, REPRESENTATIVE, SelectError, effect_s, frames_for, full_cells, parse_kinds,
    parse_processes, recoverable_under, representative_cells, select_cells, timing_for,
};
pub use watch::{Watch, classify};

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
    /// Run only the representative subset of the default test run (every kind, process and
    /// detector once; see `REPRESENTATIVE`) instead of the full matrix.
    #[arg(long, conflicts_with_all = ["only", "kinds"])]
    pub representative: bool,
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
/// Most extra runs of a cell whose run missed its preconditions (never after a violation).
pub const MAX_RETRIES: usize = 1;
/// Commands still flowing at the end: the run's last plan must be one of its last this many
/// frames.
pub const RECOVERY_SLACK_FRAMES: u64 = 3;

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
    if cfg.runtime.clock != aligndrive_config::runtime::ClockMode::Realtime {
        anyhow::bail!(
            "runtime.clock = \"{}\": the matrix judges every cell against the realtime \
             deadlines; run it on a configuration with runtime.clock = \"realtime\" \
             (config/tiny.toml sets it)",
            cfg.runtime.clock.name()
        );
    }
    if !cfg.faults.is_empty() {
        anyhow::bail!(
            "the configuration has [[faults]] entries: the matrix injects one fault per cell, \
             remove them first"
        );
    }
    let timing = timing_for(&cfg, args.trigger_s);
    let cells = if args.representative {
        representative_cells(&cfg, &timing)?
    } else {
        full_cells(&cfg, &processes, &kinds, &timing)?
    };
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
    let outcomes = run_with_retries(&opts, &cells, MAX_RETRIES, &|i, o| {
        eprintln!("{}", progress_line(i, n, o))
    });
    let results: Vec<CellResult> = outcomes.iter().map(|o| o.result.clone()).collect();
    print!("{}", aligndrive_faults::render_matrix(&results));
    println!(
        "matrix took {:.0} s ({} at a time)",
        t0.elapsed().as_secs_f64(),
        opts.parallel
    );
    for r in results.iter().filter(|r| !r.retries.is_empty()) {
        println!(
            "retried: {}={}: {}",
            r.process,
            r.fault,
            r.retries.join("; ")
        );
    }
    if let Some(p) = &args.json {
        let doc = report_json(&opts, &results, t0.elapsed().as_secs_f64());
        std::fs::write(p, format!("{doc:#}\n"))?;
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
