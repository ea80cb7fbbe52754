//! The closed-loop runner: one `aligndrive run` per cell with its own prefixes, observed from
//! this process, cells in parallel, and the retry rule.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use aligndrive_config::Config;
use aligndrive_contracts::messages::{
    ControlCommand, ControlMode, FaultNote, ProcessTable, StageHealth, VehicleState,
};
use aligndrive_contracts::{Stage, Topic, Validity};
use aligndrive_faults::{CellResult, FaultKind, MatrixCell, MatrixRunner, Observations, judge};
use aligndrive_ipc::{FixedSubscriber, Ipc};
use aligndrive_runtime::ProcessError;
use aligndrive_runtime::clock::monotonic_ns;

use super::watch::Watch;
use super::{effect_s, timing_for};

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

/// Why a run of a cell tested nothing, or `None`: the fault never took effect, or control
/// was never nominal before it (a slow start and a skewed clock act from the first publish,
/// before any plan, so they need no nominal phase).
pub fn precondition_failure(o: &CellOutcome) -> Option<&'static str> {
    if !o.fault_seen {
        return Some("the fault never took effect");
    }
    let needs_nominal = !matches!(o.cell.kind, FaultKind::SlowStart | FaultKind::ClockSkew);
    (needs_nominal && !o.nominal_before_fault).then_some("control never nominal before the fault")
}

/// Whether a run broke a safety rule whatever its preconditions: a NaN or out-of-range
/// command reached the vehicle, or another process died. Such a run is never retried.
pub fn safety_violation(o: &CellOutcome) -> bool {
    o.result.nan_command || o.out_of_range_commands > 0 || o.result.collateral_crash
}

/// Runs the cells ([`run_parallel`]); a cell whose run missed its preconditions
/// ([`precondition_failure`]) without a safety violation runs again, alone, up to
/// `max_retries` times. Every retry is listed in the reported result's `retries` (the reason
/// of each discarded run); a run with a safety violation, or one that met its preconditions,
/// is final, whatever its verdict.
pub fn run_with_retries(
    opts: &MatrixOptions,
    cells: &[MatrixCell],
    max_retries: usize,
    progress: &(dyn Fn(usize, &CellOutcome) + Sync),
) -> Vec<CellOutcome> {
    let mut outcomes = run_parallel(opts, cells, progress);
    let mut alone = opts.clone();
    alone.parallel = 1;
    alone.tag = format!("{}r", opts.tag);
    for _ in 0..max_retries {
        let again: Vec<usize> = (0..outcomes.len())
            .filter(|&i| {
                precondition_failure(&outcomes[i]).is_some() && !safety_violation(&outcomes[i])
            })
            .collect();
        if again.is_empty() || opts.stop.load(Ordering::Relaxed) {
            break;
        }
        let cells_again: Vec<MatrixCell> = again.iter().map(|&i| cells[i].clone()).collect();
        let rerun = run_parallel(&alone, &cells_again, &|_, _| {});
        for (&i, mut o) in again.iter().zip(rerun) {
            let why = precondition_failure(&outcomes[i]).unwrap_or("preconditions not met");
            let mut retries = std::mem::take(&mut outcomes[i].result.retries);
            retries.push(format!("run {}: {why}", retries.len() + 1));
            o.result.retries = retries;
            progress(i, &o);
            outcomes[i] = o;
        }
    }
    outcomes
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
