//! `aligndrive top`: a live terminal view of a running pipeline (the one of `--config`'s
//! service prefix): the launcher's process table (pid, state, restarts, last exit, last
//! deadline miss), each stage's inputs (alive, measured rate, valid) from its health topic, and
//! control's p50/p99/max per stage from `telemetry/stats`, rendered by
//! [`aligndrive_telemetry::render_top`] about twice a second, with control's safety mode and
//! reason and the vehicle's speed. On a terminal it is a full-screen view (ratatui on
//! crossterm: alternate screen, raw mode, restored on exit); `q`, Esc or Ctrl-C quits.
//! `--once` prints one screen as plain text (once the process table and statistics over
//! `--min-frames` frames arrived, or at `--wait-ms`) and exits; without a terminal on stdout
//! the view prints a plain-text screen every interval.

use std::io::IsTerminal as _;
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
    /// Print one screen as plain text and exit (no terminal control).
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

/// Draws one screen of the full-screen view: the view's text in a titled frame.
fn draw(frame: &mut ratatui::Frame<'_>, text: &str) {
    use ratatui::style::{Modifier, Style};
    use ratatui::text::{Line, Text};
    use ratatui::widgets::{Block, Paragraph};

    let lines: Vec<Line<'_>> = text
        .lines()
        .enumerate()
        .map(|(k, l)| {
            // The column header and control's line stand out.
            if k == 1 || l.starts_with("control:") {
                Line::styled(l, Style::new().add_modifier(Modifier::BOLD))
            } else {
                Line::raw(l)
            }
        })
        .collect();
    let block = Block::bordered().title(" aligndrive top (q: quit) ");
    frame.render_widget(Paragraph::new(Text::from(lines)).block(block), frame.area());
}

/// Waits up to `timeout` for a key; true if it asks to quit (`q`, Esc, Ctrl-C: raw mode turns
/// Ctrl-C into a key).
fn quit_key(timeout: Duration) -> anyhow::Result<bool> {
    use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};

    if !event::poll(timeout)? {
        return Ok(false);
    }
    Ok(match event::read()? {
        Event::Key(k) if k.kind == KeyEventKind::Press => {
            matches!(k.code, KeyCode::Char('q' | 'Q') | KeyCode::Esc)
                || (k.code == KeyCode::Char('c') && k.modifiers.contains(KeyModifiers::CONTROL))
        }
        _ => false,
    })
}

/// The full-screen view until a quit key or the stop signal; the terminal is restored on
/// every exit path (ratatui's hook restores it on a panic too).
fn run_terminal(
    subs: &Subs,
    view: &mut View,
    interval: Duration,
    stop: &std::sync::atomic::AtomicBool,
) -> anyhow::Result<()> {
    let mut terminal = ratatui::try_init()?;
    let result = (|| -> anyhow::Result<()> {
        while !stop.load(Ordering::Relaxed) {
            subs.poll(view)?;
            let text = view.render();
            terminal.draw(|f| draw(f, &text))?;
            if quit_key(interval)? {
                break;
            }
        }
        Ok(())
    })();
    ratatui::try_restore()?;
    result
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
    if std::io::stdout().is_terminal() {
        return run_terminal(&subs, &mut view, interval, &stop);
    }
    // No terminal (a pipe, a log): a plain screen every interval.
    while !stop.load(Ordering::Relaxed) {
        subs.poll(&mut view)?;
        println!("{}", view.render());
        std::thread::sleep(interval);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_contracts::messages::StageHealth;

    fn view() -> View {
        let mut health: [Option<StageHealth>; STAGES] = [None; STAGES];
        health[Stage::Control.index()] = Some(StageHealth {
            extra_code: ControlMode::ComfortStop as u32,
            extra_reason: Validity::STALE,
            ..StageHealth::default()
        });
        let mut h = StageHealth {
            n_inputs: 1,
            ..StageHealth::default()
        };
        h.inputs[0].producer = Stage::Sensor as u32;
        h.inputs[0].alive = 1;
        h.inputs[0].valid = 1;
        h.inputs[0].rate_hz = 9.5;
        health[Stage::Perception.index()] = Some(h);
        View {
            table: None,
            vehicle: Some(VehicleState {
                speed: 1.5,
                odometer: 12.25,
                ..VehicleState::default()
            }),
            health,
            stats: None,
        }
    }

    #[test]
    fn the_text_screen_shows_the_safety_mode_speed_and_input_rates() {
        let text = view().render();
        let drive = text.lines().find(|l| l.starts_with("control:")).unwrap();
        assert!(drive.contains(ControlMode::ComfortStop.name()), "{drive}");
        assert!(
            drive.contains(&Validity(Validity::STALE).describe()),
            "{drive}"
        );
        assert!(drive.contains("vehicle: 1.50 m/s, 12.2 m"), "{drive}");
        let perception = text.lines().find(|l| l.starts_with("perception")).unwrap();
        assert!(perception.contains("sensor:up 9.5Hz ok"), "{perception}");
        assert!(text.contains("no process table yet") && text.contains("no statistics yet"));
    }

    #[test]
    fn the_terminal_screen_draws_the_same_content() {
        let text = view().render();
        let backend = ratatui::backend::TestBackend::new(160, 16);
        let mut terminal = ratatui::Terminal::new(backend).unwrap();
        terminal.draw(|f| draw(f, &text)).unwrap();
        let buf = terminal.backend().buffer();
        let rows: Vec<String> = (0..buf.area.height)
            .map(|y| (0..buf.area.width).map(|x| buf[(x, y)].symbol()).collect())
            .collect();
        assert!(rows[0].contains("aligndrive top (q: quit)"), "{rows:#?}");
        assert!(
            rows.iter().any(|r| r.contains("sensor:up 9.5Hz ok")),
            "{rows:#?}"
        );
        assert!(
            rows.iter().any(|r| r.contains("vehicle: 1.50 m/s")),
            "{rows:#?}"
        );
    }
}
