//! `aligndrive top`: a live terminal view of a running pipeline (the one of `--config`'s
//! service prefix): the launcher's process table (pid, state, restarts, last exit, last
//! deadline miss), each stage's inputs (alive, measured rate, valid) from its health topic, and
//! control's p50/p99/max per stage from `telemetry/stats`, rendered by
//! [`aligndrive_telemetry::render_top`] about twice a second. `q` or Ctrl-C quits; `--once`
//! prints one screen (once the process table and statistics over `--min-frames` frames
//! arrived, or at `--wait-ms`) and exits.

use std::io::Write as _;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use aligndrive_contracts::messages::{ControlMode, ProcessTable, StageHealth, VehicleState};
use aligndrive_contracts::{STAGES, Stage, Topic, Validity};
use aligndrive_ipc::{FixedSubscriber, Ipc};
use aligndrive_runtime::clock::monotonic_ns;
use aligndrive_runtime::process::{startup_checks, stop_flag};
use aligndrive_telemetry::{StatsTable, render_top};

/// Arguments of `top`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Configuration file of the pipeline to watch (default: the embedded paper configuration).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print one screen and exit (no terminal control).
    #[arg(long)]
    pub once: bool,
    /// Refresh period (ms).
    #[arg(long, default_value_t = 500)]
    pub interval_ms: u64,
    /// With `--once`: how long to wait for the process table and a statistics table (ms).
    #[arg(long, default_value_t = 10_000)]
    pub wait_ms: u64,
    /// With `--once`: the frames the statistics must cover before the screen is printed.
    #[arg(long, default_value_t = 1)]
    pub min_frames: u64,
}

/// What the view has seen so far (the newest sample of every topic).
struct View {
    table: Option<ProcessTable>,
    vehicle: Option<VehicleState>,
    health: [Option<StageHealth>; STAGES],
    stats: Option<StatsTable>,
}

struct Subs {
    table: FixedSubscriber<ProcessTable>,
    stats: FixedSubscriber<StatsTable>,
    health: Vec<FixedSubscriber<StageHealth>>,
    vehicle: FixedSubscriber<VehicleState>,
}

impl Subs {
    fn open(ipc: &Ipc) -> anyhow::Result<Self> {
        Ok(Self {
            table: FixedSubscriber::new(ipc, Topic::Processes)?,
            vehicle: FixedSubscriber::new(ipc, Topic::VehicleState)?,
            stats: FixedSubscriber::new(ipc, Topic::Stats)?,
            health: Stage::ALL
                .iter()
                .map(|s| FixedSubscriber::new(ipc, Topic::Health(*s)))
                .collect::<Result<_, _>>()?,
        })
    }

    fn poll(&self, v: &mut View) -> anyhow::Result<()> {
        if let Some((_, t)) = self.table.latest()? {
            v.table = Some(t);
        }
        if let Some((_, t)) = self.stats.latest()? {
            v.stats = Some(t);
        }
        if let Some((_, x)) = self.vehicle.latest()? {
            v.vehicle = Some(x);
        }
        for (s, h) in self.health.iter().zip(v.health.iter_mut()) {
            if let Some((_, x)) = s.latest()? {
                *h = Some(x);
            }
        }
        Ok(())
    }
}

impl View {
    /// Control's safety mode and its reason, the vehicle's speed and distance, and whether
    /// the vehicle brakes on its own (no valid command within its timeout).
    fn drive_line(&self) -> String {
        let control = self.health[Stage::Control.index()].map_or_else(
            || "control: -".to_string(),
            |h| {
                let mode = ControlMode::from_code(h.extra_code).unwrap_or_default();
                if h.extra_reason == 0 {
                    format!("control: {}", mode.name())
                } else {
                    format!(
                        "control: {} ({})",
                        mode.name(),
                        Validity(h.extra_reason).describe()
                    )
                }
            },
        );
        let fallback = self.health[Stage::Vehicle.index()].is_some_and(|h| h.extra_code == 1);
        let vehicle = self.vehicle.map_or_else(
            || "vehicle: -".to_string(),
            |v| {
                format!(
                    "vehicle: {:.2} m/s, {:.1} m{}",
                    v.speed,
                    v.odometer,
                    if fallback {
                        ", braking on its own (no valid command)"
                    } else {
                        ""
                    }
                )
            },
        );
        format!("{control} | {vehicle}\n")
    }

    fn render(&self) -> String {
        let rows = self.table.map(|t| t.rows);
        let mut s = render_top(
            rows.as_ref().map_or(&[][..], |r| &r[..]),
            &self.health,
            &self.stats.unwrap_or_default(),
            monotonic_ns(),
        );
        s.push_str(&self.drive_line());
        if self.table.is_none() {
            s.push_str("(no process table yet: is `aligndrive run` running with this config?)\n");
        }
        if self.stats.is_none() {
            s.push_str("(no statistics yet: control publishes them once frames flow)\n");
        }
        s
    }
}

/// Puts the terminal in non-canonical, no-echo mode (single keys, Ctrl-C still a signal) and
/// restores it when dropped.
struct RawTerminal {
    saved: libc::termios,
}

impl RawTerminal {
    fn new() -> Option<Self> {
        // SAFETY: isatty, tcgetattr and tcsetattr on fd 0 with a valid termios buffer.
        unsafe {
            if libc::isatty(0) != 1 {
                return None;
            }
            let mut t: libc::termios = std::mem::zeroed();
            if libc::tcgetattr(0, &mut t) != 0 {
                return None;
            }
            let saved = t;
            t.c_lflag &= !(libc::ICANON | libc::ECHO);
            t.c_cc[libc::VMIN] = 0;
            t.c_cc[libc::VTIME] = 0;
            (libc::tcsetattr(0, libc::TCSANOW, &t) == 0).then_some(Self { saved })
        }
    }
}

impl Drop for RawTerminal {
    fn drop(&mut self) {
        // SAFETY: restores the attributes read in `new` on fd 0.
        unsafe {
            libc::tcsetattr(0, libc::TCSANOW, &self.saved);
        }
    }
}

/// Waits up to `timeout` for a key on the terminal; true if it was `q`.
fn quit_key(timeout: Duration) -> bool {
    let mut fds = libc::pollfd {
        fd: 0,
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: poll on one valid pollfd; read into a local buffer of its length.
    unsafe {
        if libc::poll(&mut fds, 1, timeout.as_millis() as i32) > 0
            && fds.revents & libc::POLLIN != 0
        {
            let mut b = [0u8; 16];
            let n = libc::read(0, b.as_mut_ptr().cast(), b.len());
            return n > 0 && b[..n as usize].iter().any(|c| *c == b'q' || *c == b'Q');
        }
    }
    false
}

/// Runs the view.
pub fn exec(args: Args) -> anyhow::Result<()> {
    let cfg = crate::load_config(args.config.as_deref())?;
    let stop = stop_flag()?;
    let iox = startup_checks(&cfg)?;
    let ipc = Ipc::open("top", &cfg, &iox)?;
    let subs = Subs::open(&ipc)?;
    let mut view = View {
        table: None,
        vehicle: None,
        health: [None; STAGES],
        stats: None,
    };
    let interval = Duration::from_millis(args.interval_ms.max(50));
    if args.once {
        let deadline = Instant::now() + Duration::from_millis(args.wait_ms);
        loop {
            subs.poll(&mut view)?;
            let complete = view.table.is_some()
                && view
                    .stats
                    .is_some_and(|s| s.frames >= args.min_frames.max(1));
            if complete || Instant::now() >= deadline || stop.load(Ordering::Relaxed) {
                break;
            }
            // Polling the topics until they have something (bounded by --wait-ms).
            std::thread::sleep(Duration::from_millis(50));
        }
        print!("{}", view.render());
        return Ok(());
    }
    let raw = RawTerminal::new();
    let mut out = std::io::stdout();
    while !stop.load(Ordering::Relaxed) {
        subs.poll(&mut view)?;
        // Home, clear, draw.
        writeln!(out, "\x1b[H\x1b[2J{}(q: quit)", view.render())?;
        out.flush()?;
        if raw.is_some() {
            if quit_key(interval) {
                break;
            }
        } else {
            std::thread::sleep(interval);
        }
    }
    drop(raw);
    Ok(())
}
