//! Multi-process tests: the launcher runs the real six `aligndrive-*` binaries with the real
//! graphs at `config/tiny.toml` (weights generated from its seed; rates, budgets and deadlines
//! from its `[runtime]`); the test process observes the topics through `aligndrive-ipc` with
//! its own unique service and iceoryx2 prefixes, so the tests run in parallel.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use aligndrive_config::Config;
use aligndrive_contracts::messages::{ControlCommand, ControlMode, ProcessTable, VehicleState};
use aligndrive_contracts::{FrameHeader, Stage, Topic};
use aligndrive_ipc::{EventLoop, FixedSubscriber, Input, Ipc, Wake};
use aligndrive_runtime::clock::monotonic_ns;
use aligndrive_runtime::process::{startup_checks, stop_flag};
use aligndrive_testkit::pipeline::Launched;

/// Scheduling slack on a loaded 2-core machine (documented, not a latency claim): the tests
/// run four pipelines at once.
const SLACK_MS: u64 = 250;

struct Rig {
    dir: PathBuf,
    cfg_path: PathBuf,
    cfg: Config,
    prefix: String,
}

/// `config/tiny.toml` with this test's prefixes and `overrides` (dotted key, TOML value).
fn rig(name: &str, overrides: &[(&str, &str)]) -> Rig {
    let tag = format!("{name}{}", std::process::id());
    let dir = std::env::temp_dir().join(format!("aligndrive-test-{tag}"));
    std::fs::create_dir_all(&dir).unwrap();
    let iox = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/iceoryx2.toml");
    let mut doc: toml::Table = aligndrive_config::TINY_TOML.parse().unwrap();
    let service_prefix = format!("\"t-{tag}\"");
    let iox_prefix = format!("\"iox2_t{name}_\"");
    let iox_path = format!("{:?}", iox.display().to_string());
    let common = [
        ("runtime.service_prefix", service_prefix.as_str()),
        ("runtime.iceoryx2_prefix", iox_prefix.as_str()),
        ("runtime.iceoryx2_config", iox_path.as_str()),
        // Generated weights hallucinate confident agents on the ego's own box, so every
        // candidate collides and the selection falls back to the slowest: these runtime tests
        // keep the collision rules out of the loop so that the vehicle drives (the what-if test
        // in tests/stages.rs exercises them).
        ("selection.agent_min_confidence", "1.0"),
    ];
    for (key, value) in common.iter().chain(overrides) {
        let v: toml::Value = format!("v = {value}").parse::<toml::Table>().unwrap()["v"].clone();
        let mut t = &mut doc;
        let parts: Vec<&str> = key.split('.').collect();
        for part in &parts[..parts.len() - 1] {
            t = t
                .entry(part.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .unwrap();
        }
        t.insert(parts[parts.len() - 1].to_string(), v);
    }
    let cfg_path = dir.join("test.toml");
    std::fs::write(&cfg_path, doc.to_string()).unwrap();
    let cfg = Config::from_file(&cfg_path).unwrap();
    Rig {
        dir,
        cfg_path,
        cfg,
        // Per test, not per run: iceoryx2 keeps one small `*.global_mgmt` file per prefix.
        prefix: format!("iox2_t{name}_"),
    }
}

fn launcher(r: &Rig, frames: Option<u64>) -> Launched {
    launcher_with(r, frames, &[], false)
}

fn launcher_with(r: &Rig, frames: Option<u64>, faults: &[&str], read_stdout: bool) -> Launched {
    let mut c = Command::new(env!("CARGO_BIN_EXE_aligndrive"));
    c.arg("run").arg("--config").arg(&r.cfg_path);
    for f in faults {
        c.arg("--fault").arg(f);
    }
    if let Some(n) = frames {
        c.arg("--frames").arg(n.to_string());
    }
    // One progress line per frame: a pipe nobody reads would fill and block the launcher.
    Launched(
        c.stdout(if read_stdout {
            Stdio::piped()
        } else {
            Stdio::null()
        })
        .spawn()
        .unwrap(),
    )
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on a pid this test started.
    unsafe { libc::kill(pid as i32, sig) };
}

/// Observes commands and vehicle state.
struct Observer {
    _ipc: Ipc,
    cmds: FixedSubscriber<ControlCommand>,
    state: FixedSubscriber<VehicleState>,
    table: FixedSubscriber<ProcessTable>,
    stop: std::sync::Arc<AtomicBool>,
    speed: f32,
    standstill: bool,
}

impl Observer {
    fn new(r: &Rig) -> Self {
        let iox = startup_checks(&r.cfg).unwrap();
        let ipc = Ipc::open("observer", &r.cfg, &iox).unwrap();
        Self {
            cmds: FixedSubscriber::new(&ipc, Topic::Command).unwrap(),
            state: FixedSubscriber::new(&ipc, Topic::VehicleState).unwrap(),
            table: FixedSubscriber::new(&ipc, Topic::Processes).unwrap(),
            _ipc: ipc,
            stop: stop_flag().unwrap(),
            speed: 0.0,
            standstill: true,
        }
    }

    /// Feeds every command to `f` until it returns true; panics after `watchdog`.
    fn until(
        &mut self,
        watchdog: Duration,
        what: &str,
        mut f: impl FnMut(&FrameHeader, &ControlCommand, f32, bool) -> bool,
    ) {
        let t0 = Instant::now();
        let mut done = false;
        let (cmds, state) = (&self.cmds, &self.state);
        let (speed, standstill) = (&mut self.speed, &mut self.standstill);
        let inputs: [&dyn Input; 2] = [cmds, state];
        EventLoop::run(&inputs, Some(Duration::from_millis(100)), &self.stop, |w| {
            match w {
                Wake::Data(0) => {
                    while let Ok(Some(s)) = cmds.receive() {
                        if f(s.user_header(), s.payload(), *speed, *standstill) {
                            done = true;
                            return ControlFlow::Break(());
                        }
                    }
                }
                Wake::Data(1) => {
                    if let Ok(Some((_, v))) = state.latest() {
                        *speed = v.speed;
                        *standstill = v.standstill == 1;
                    }
                }
                _ => {}
            }
            if t0.elapsed() > watchdog {
                return ControlFlow::Break(());
            }
            ControlFlow::Continue(())
        })
        .unwrap();
        assert!(done, "watchdog: {what} not seen within {watchdog:?}");
    }

    /// The pid of `stage` in the launcher's process table (waits for the next table).
    fn pid_of(&self, stage: Stage) -> u32 {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(10) {
            if let Ok(Some((_, t))) = self.table.latest()
                && t.rows[stage.index()].pid != 0
            {
                return t.rows[stage.index()].pid;
            }
            std::thread::sleep(Duration::from_millis(50)); // polling the table, not data
        }
        panic!("no pid for {stage} in the process table");
    }

    /// Waits until the launcher's table reports every process ready (each holds its topics),
    /// then returns `stage`'s pid.
    fn pid_when_all_ready(&self, stage: Stage) -> u32 {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(60) {
            if let Ok(Some((_, t))) = self.table.latest()
                && t.all_ready == 1
                && t.rows[stage.index()].pid != 0
            {
                return t.rows[stage.index()].pid;
            }
            std::thread::sleep(Duration::from_millis(50)); // polling the table, not data
        }
        panic!("the pipeline never reported all processes ready");
    }

    fn pids(&self) -> Vec<u32> {
        let last = self.table.latest().ok().flatten().map(|(_, t)| t);
        last.map(|t| {
            t.rows
                .iter()
                .filter(|r| r.pid != 0)
                .map(|r| r.pid)
                .collect()
        })
        .unwrap_or_default()
    }
}

fn drive_nominal(obs: &mut Observer) {
    drive_nominal_within(obs, Duration::from_secs(30));
}

fn drive_nominal_within(obs: &mut Observer, watchdog: Duration) {
    obs.until(watchdog, "nominal driving at > 1.5 m/s", |_, c, v, _| {
        c.mode() == ControlMode::Nominal && v > 1.5
    });
}

/// Control must leave nominal within the plan's arrival deadline (under lockstep: the loop's
/// budgets) plus one control period of the fault, then bring the vehicle to a standstill with
/// a minimal-risk manoeuvre.
fn expect_safe_stop(obs: &mut Observer, cfg: &Config, t_fault: u64) {
    let (deadline_ms, _) = cfg.runtime.topic_limits_ms(Stage::Longitudinal.index());
    let period_ms = (1000.0 / cfg.runtime.control_hz) as u64;
    let bound_ns = (deadline_ms + period_ms + SLACK_MS) * 1_000_000;
    let mut first = None;
    obs.until(
        Duration::from_nanos(bound_ns) + Duration::from_secs(5),
        "a degraded command",
        |h, c, _, _| {
            if c.mode().is_degraded() {
                first = Some((h.publish_time_ns, c.mode()));
                true
            } else {
                false
            }
        },
    );
    let (t, mode) = first.unwrap();
    let dt = t.saturating_sub(t_fault);
    eprintln!("safe stop ({mode:?}) {} ms after the fault", dt / 1_000_000);
    assert!(
        dt <= bound_ns,
        "safe stop after {} ms ({mode:?}), bound {} ms",
        dt / 1_000_000,
        bound_ns / 1_000_000
    );
    let mut mrm = false;
    obs.until(
        Duration::from_secs(20),
        "standstill after a minimal-risk manoeuvre",
        |_, c, v, still| {
            mrm |= matches!(
                c.mode(),
                ControlMode::ComfortStop | ControlMode::EmergencyStop
            );
            assert!(c.accel.is_finite() && c.steer.abs() <= 1.0);
            mrm && still && v == 0.0
        },
    );
}

#[test]
fn nominal_run_emits_a_command_for_every_frame() {
    // A camera does not wait: under overload perception takes the newest frame and skips the
    // others (by design). This test asks for a command for *every* frame, so its camera runs
    // at half the tiny rate: headroom for a 2-core machine that other builds share.
    let r = rig("nom", &[("runtime.frame_hz", "2.5")]);
    let mut obs = Observer::new(&r);
    let frames = 25u64;
    let l = launcher_with(&r, Some(frames), &[], true);
    let mut seen = vec![false; frames as usize];
    let mut nominal = 0usize;
    obs.until(
        Duration::from_secs(60),
        "commands for every frame",
        |h, c, _, _| {
            if let Some(s) = seen.get_mut(c.plan_frame_id as usize) {
                *s = true;
            }
            // Realtime: the frame's time is its wall-clock capture.
            assert_eq!(h.sim_time_ns, h.sensor_time_ns);
            nominal += usize::from(c.mode() == ControlMode::Nominal);
            assert!(c.accel.is_finite() && c.steer.is_finite() && c.steer.abs() <= 1.0);
            seen.iter().all(|s| *s)
        },
    );
    assert!(nominal > 0, "no nominal command");
    let out = l.wait_with_output().unwrap();
    assert!(out.status.success(), "launcher failed: {out:?}");
    let text = String::from_utf8_lossy(&out.stdout);
    for stage in Stage::ALL {
        assert!(text.contains(stage.name()), "{text}");
    }
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn sigkill_of_longitudinal_safe_stops_and_the_restart_recovers() {
    // The launcher restarts longitudinal after a back-off long enough to see the standstill.
    let r = rig(
        "kill",
        &[
            ("runtime.processes.longitudinal.restart", "\"on_failure\""),
            ("runtime.processes.longitudinal.backoff_ms", "9000"),
        ],
    );
    let mut obs = Observer::new(&r);
    let mut l = launcher(&r, None);
    drive_nominal(&mut obs);
    let pid = obs.pid_of(Stage::Longitudinal);
    let t = monotonic_ns();
    signal(pid, libc::SIGKILL);
    expect_safe_stop(&mut obs, &r.cfg, t);
    // The launcher's restart brings back nominal driving.
    drive_nominal(&mut obs);
    assert_ne!(obs.pid_of(Stage::Longitudinal), pid, "not restarted");
    signal(l.id(), libc::SIGTERM);
    assert!(l.wait().unwrap().success());
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn sigstop_of_perception_safe_stops_and_sigcont_recovers() {
    // Supervision would kill the stopped stage after its heartbeat timeout: this test is about
    // the pipeline's own reaction and the resumption, so the timeout is out of its way.
    let r = rig("stop", &[("runtime.heartbeat_timeout_ms", "120000")]);
    let mut obs = Observer::new(&r);
    let mut l = launcher(&r, None);
    drive_nominal(&mut obs);
    let pid = obs.pid_of(Stage::Perception);
    let t = monotonic_ns();
    signal(pid, libc::SIGSTOP);
    expect_safe_stop(&mut obs, &r.cfg, t);
    signal(pid, libc::SIGCONT);
    drive_nominal(&mut obs);
    signal(l.id(), libc::SIGTERM);
    assert!(l.wait().unwrap().success());
    let _ = std::fs::remove_dir_all(&r.dir);
}

/// Lockstep on tiny at the official 10 Hz, with budgets for a 2-core machine that runs four
/// pipelines at once beside other builds (tiny perception takes 36 ms alone, seconds when
/// starved; a budget overrun marks a frame invalid, and an invalid frame is not learned from):
/// the loop's budget is then 17.01 s.
const LOCKSTEP: [(&str, &str); 7] = [
    ("runtime.clock", "\"lockstep\""),
    ("runtime.frame_hz", "10.0"),
    ("runtime.heartbeat_timeout_ms", "120000"),
    ("runtime.stages.sensor.budget_ms", "1000"),
    ("runtime.stages.perception.budget_ms", "10000"),
    ("runtime.stages.drive_path.budget_ms", "3000"),
    ("runtime.stages.longitudinal.budget_ms", "3000"),
];

/// Lockstep drives 0.1 s of simulation per frame: reaching 1.5 m/s takes ~20 frames, each as
/// long as the loop takes on a loaded machine.
const LOCKSTEP_DRIVE: Duration = Duration::from_secs(120);

#[test]
fn lockstep_frames_advance_one_camera_period_and_the_banks_merge() {
    let r = rig("lock", &LOCKSTEP);
    assert_eq!(r.cfg.runtime.loop_budget_ms(), 17_010);
    let iox = startup_checks(&r.cfg).unwrap();
    let ipc = Ipc::open("observer", &r.cfg, &iox).unwrap();
    let features = aligndrive_ipc::TensorSubscriber::new(&ipc, Topic::Features).unwrap();
    let cmds: FixedSubscriber<ControlCommand> = FixedSubscriber::new(&ipc, Topic::Command).unwrap();
    let states: FixedSubscriber<VehicleState> =
        FixedSubscriber::new(&ipc, Topic::VehicleState).unwrap();
    let frames = 12u64;
    let l = launcher_with(&r, Some(frames), &[], true);
    // Per frame: the features' simulation time, validity and `fusion.temp_valid`, and the
    // simulation time of control's first command on its plan.
    let mut feat: Vec<Option<(u64, u32, f32)>> = vec![None; frames as usize];
    let mut answer: Vec<Option<u64>> = vec![None; frames as usize];
    let mut last_state: Option<(u64, VehicleState)> = None;
    let stop = stop_flag().unwrap();
    let t0 = Instant::now();
    let inputs: [&dyn Input; 3] = [&features, &cmds, &states];
    EventLoop::run(&inputs, Some(Duration::from_millis(100)), &stop, |w| {
        match w {
            Wake::Data(0) => {
                while let Ok(Some(s)) = features.receive() {
                    let h = *s.user_header();
                    let valid = features
                        .layout()
                        .tensor(
                            s.payload(),
                            aligndrive_contracts::layout::features::FUSION_TEMP_VALID,
                        )
                        .map_or(f32::NAN, |t| t[0]);
                    if let Some(slot) = feat.get_mut(h.frame_id as usize) {
                        *slot = Some((h.sim_time_ns, h.validity, valid));
                    }
                }
            }
            Wake::Data(1) => {
                while let Ok(Some(s)) = cmds.receive() {
                    let h = *s.user_header();
                    let from_plan = h.stage_publish_ns[Stage::Longitudinal.index()] != 0;
                    if let Some(slot) = answer.get_mut(s.payload().plan_frame_id as usize)
                        && from_plan
                        && slot.is_none()
                    {
                        *slot = Some(h.sim_time_ns);
                    }
                }
            }
            Wake::Data(2) => {
                while let Ok(Some(s)) = states.receive() {
                    last_state = Some((s.user_header().sim_time_ns, *s.payload()));
                }
            }
            _ => {}
        }
        let done = answer.iter().all(Option::is_some)
            && last_state.is_some_and(|(t, _)| t >= frames * 100_000_000);
        if done || t0.elapsed() > Duration::from_secs(300) {
            return ControlFlow::Break(());
        }
        ControlFlow::Continue(())
    })
    .unwrap();
    let out = l.wait_with_output().unwrap();
    assert!(out.status.success(), "launcher failed: {out:?}");
    for k in 0..frames as usize {
        let t = k as u64 * 100_000_000;
        // Every frame went through the whole pipeline, valid, exactly 0.1 s after the last.
        let (sim, validity, temp) = feat[k].unwrap_or_else(|| panic!("no features for frame {k}"));
        assert_eq!(sim, t, "frame {k}: features at {sim} ns");
        assert_eq!(validity, 0, "frame {k}: features invalid: {validity:#x}");
        assert_eq!(answer[k], Some(t), "frame {k}: control's command");
        // The det bank merges from the second frame on (0.1 s is within its 2 s limit).
        assert_eq!(
            temp,
            if k == 0 { 0.0 } else { 1.0 },
            "frame {k}: fusion.temp_valid"
        );
    }
    // The vehicle integrated the last frame's command over one camera period, and no more.
    let (t, s) = last_state.unwrap();
    assert_eq!(t, frames * 100_000_000, "vehicle at {t} ns");
    assert!(s.odometer > 0.0, "the vehicle drove: {s:?}");
    // The summary's time per safety mode is simulation time: it sums to at most the 1.2 s
    // driven (the wall clock took many times that).
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout
        .lines()
        .find_map(|l| l.strip_prefix("time per safety mode: "))
        .unwrap_or_else(|| panic!("no time per safety mode in the summary:\n{stdout}"));
    let total: f64 = line
        .split(", ")
        .map(|part| {
            let secs = part.rsplit(' ').nth(1).and_then(|v| v.parse::<f64>().ok());
            secs.unwrap_or_else(|| panic!("unreadable mode time {part:?} in {line:?}"))
        })
        .sum();
    let sim_s = frames as f64 * 0.1;
    assert!(
        total > 0.0 && total <= sim_s + 0.05,
        "time per safety mode sums to {total} s over {sim_s} s of simulation: {line}"
    );
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn lockstep_sigstop_of_perception_safe_stops_and_sigcont_recovers() {
    let r = rig("lstop", &LOCKSTEP);
    let mut obs = Observer::new(&r);
    let mut l = launcher(&r, None);
    drive_nominal_within(&mut obs, LOCKSTEP_DRIVE);
    let pid = obs.pid_of(Stage::Perception);
    let t = monotonic_ns();
    signal(pid, libc::SIGSTOP);
    // Bound: the loop's budgets (the plan deadline) plus one control period; the simulation
    // time then runs with the minimal-risk manoeuvre to a standstill.
    expect_safe_stop(&mut obs, &r.cfg, t);
    signal(pid, libc::SIGCONT);
    drive_nominal_within(&mut obs, LOCKSTEP_DRIVE);
    signal(l.id(), libc::SIGTERM);
    assert!(l.wait().unwrap().success());
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn sigterm_to_the_launcher_ends_every_child_and_leaves_no_segments() {
    let r = rig("term", &[]);
    let obs = Observer::new(&r);
    let shm = |prefix: &str| -> std::collections::BTreeSet<String> {
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(prefix))
            .collect()
    };
    // The observer (this test process) owns some files of the prefix itself.
    let before = shm(&r.prefix);
    let mut l = launcher(&r, None);
    let t0 = Instant::now();
    let mut pids = Vec::new();
    while pids.len() < 6 && t0.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(100)); // polling the process table, not data
        pids = obs.pids();
    }
    assert!(pids.len() == 6, "process table: {pids:?}");
    drop(obs);
    signal(l.id(), libc::SIGTERM);
    let st = l.wait().unwrap();
    assert!(st.success(), "{st:?}");
    for p in &pids {
        // SAFETY: signal 0 only checks existence.
        let alive = unsafe { libc::kill(*p as i32, 0) } == 0;
        assert!(!alive, "child {p} survived");
    }
    let left: Vec<_> = shm(&r.prefix).difference(&before).cloned().collect();
    assert!(left.is_empty(), "segments left in /dev/shm: {left:?}");
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn non_finite_vehicle_states_start_the_mrm_within_one_control_period() {
    // From the vehicle's 1000th state (20 s at 50 Hz: the pipeline drives nominally by then)
    // 50 states (1 s) go out as NaN: control and the sensor reject every one. Control must
    // enter a minimal-risk manoeuvre (not a hold) within one control period of the first bad
    // state, and bring the vehicle to a standstill.
    let r = rig("vnan", &[]);
    let mut obs = Observer::new(&r);
    let notes: FixedSubscriber<aligndrive_contracts::messages::FaultNote> =
        FixedSubscriber::new(&obs._ipc, Topic::Fault(Stage::Vehicle)).unwrap();
    let mut l = launcher_with(
        &r,
        None,
        &["vehicle=corrupt@what=nan,from=1000,frames=50"],
        false,
    );
    drive_nominal(&mut obs);
    assert!(
        notes.latest().unwrap().is_none(),
        "precondition: the fault fired before nominal driving"
    );
    let mut t_fault = None;
    obs.until(Duration::from_secs(40), "the fault note", |_, _, _, _| {
        if let Ok(Some((_, n))) = notes.latest() {
            t_fault = Some(n.time_ns);
        }
        t_fault.is_some()
    });
    let t_fault = t_fault.unwrap();
    let period_ms = (1000.0 / r.cfg.runtime.control_hz) as u64;
    let bound_ns = (period_ms + SLACK_MS) * 1_000_000;
    // The first minimal-risk command after the first bad state. Before it, a loaded machine
    // may already hold for a late plan (a hold brakes too); a nominal command computed on
    // the last good state may still go out within the period, never after the bound.
    let mut first = None;
    let mut before = Vec::new();
    obs.until(
        Duration::from_nanos(bound_ns) + Duration::from_secs(5),
        "a minimal-risk command",
        |h, c, _, _| {
            if h.publish_time_ns >= t_fault {
                let mode = c.mode();
                if matches!(mode, ControlMode::ComfortStop | ControlMode::EmergencyStop) {
                    first = Some((h.publish_time_ns, mode, c.reason));
                } else if before.last() != Some(&mode) {
                    before.push(mode);
                }
            }
            first.is_some()
        },
    );
    let (t, mode, reason) = first.expect("a bad vehicle state must start the MRM");
    let dt = t - t_fault;
    eprintln!(
        "{mode:?} ({}) {} ms after the first NaN state; before it: {before:?}",
        aligndrive_contracts::Validity(reason).describe(),
        dt / 1_000_000
    );
    assert!(
        reason & aligndrive_contracts::Validity::NON_FINITE != 0,
        "reason {reason:#x}"
    );
    assert!(
        dt <= bound_ns,
        "MRM after {} ms, bound {} ms",
        dt / 1_000_000,
        bound_ns / 1_000_000
    );
    let mut stopped = false;
    obs.until(Duration::from_secs(20), "standstill", |_, c, v, still| {
        assert!(c.accel.is_finite() && c.steer.abs() <= 1.0);
        stopped |= still && v == 0.0;
        stopped
    });
    signal(l.id(), libc::SIGTERM);
    assert!(l.wait().unwrap().success());
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn a_stopped_stage_is_killed_by_supervision_and_restarted() {
    // SIGSTOP of drive_path: no heartbeat. The launcher kills it after
    // runtime.heartbeat_timeout_ms and restarts it under its restart policy (on_failure);
    // control stops the vehicle meanwhile (the MRM latches) and drives again once released.
    let r = rig("sup", &[]);
    let mut obs = Observer::new(&r);
    let l = launcher_with(&r, None, &[], true);
    drive_nominal(&mut obs);
    let pid = obs.pid_of(Stage::DrivePath);
    let t = monotonic_ns();
    signal(pid, libc::SIGSTOP);
    expect_safe_stop(&mut obs, &r.cfg, t);
    let timeout = Duration::from_millis(r.cfg.runtime.heartbeat_timeout_ms);
    let t0 = Instant::now();
    let row = loop {
        let row = obs
            .table
            .latest()
            .unwrap()
            .map(|(_, t)| t.rows[Stage::DrivePath.index()]);
        if let Some(row) = row.filter(|r| r.supervision_kills > 0 && r.pid != 0 && r.pid != pid) {
            break row;
        }
        assert!(
            t0.elapsed() < timeout + Duration::from_secs(30),
            "drive_path not killed and restarted by supervision"
        );
        std::thread::sleep(Duration::from_millis(50)); // polling the process table, not data
    };
    assert_eq!((row.supervision_kills, row.restarts), (1, 1));
    // SAFETY: signal 0 only checks existence.
    assert!(
        unsafe { libc::kill(pid as i32, 0) } != 0,
        "the stopped process survived"
    );
    drive_nominal(&mut obs);
    signal(l.id(), libc::SIGTERM);
    let out = l.wait_with_output().unwrap();
    assert!(out.status.success(), "{out:?}");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("killed by supervision"), "{text}");
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn control_sends_a_final_stop_when_terminated() {
    let r = rig("fin", &[]);
    let mut obs = Observer::new(&r);
    let mut l = launcher(&r, None);
    drive_nominal(&mut obs);
    let pid = obs.pid_of(Stage::Control);
    signal(pid, libc::SIGTERM);
    let mut last = None;
    obs.until(
        Duration::from_secs(10),
        "control's final stop command",
        |h, c, _, _| {
            if c.reason & aligndrive_contracts::Validity::SHUTDOWN != 0 {
                last = Some((*h, *c));
            }
            last.is_some()
        },
    );
    let (h, c) = last.unwrap();
    assert!(h.validity & aligndrive_contracts::Validity::SHUTDOWN != 0);
    assert_eq!(c.mode(), ControlMode::EmergencyStop);
    assert!(c.accel < 0.0 && c.throttle == 0.0 && c.brake > 0.0, "{c:?}");
    // Control is on the safety path and not restarted: the launcher stops the run, failing.
    let st = l.wait().unwrap();
    assert!(!st.success(), "a dead control must fail the run");
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn a_second_launcher_on_the_same_prefixes_is_refused() {
    let r = rig("dup", &[]);
    let obs = Observer::new(&r);
    let mut first = launcher(&r, None);
    let pid = obs.pid_of(Stage::Sensor); // the first pipeline is up
    assert_ne!(pid, 0);
    let out = Command::new(env!("CARGO_BIN_EXE_aligndrive"))
        .arg("run")
        .arg("--config")
        .arg(&r.cfg_path)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a second launcher started: {err}");
    assert!(
        err.contains("already runs")
            && err.contains(&format!("launcher pid {}", first.id()))
            && err.contains("config hash"),
        "{err}"
    );
    // The first pipeline is untouched.
    assert_eq!(obs.pid_of(Stage::Sensor), pid);
    signal(first.id(), libc::SIGTERM);
    assert!(first.wait().unwrap().success());
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn the_launchers_death_ends_every_child_after_a_final_stop() {
    // SIGKILL of the launcher: no clean-up of its own. Every child has PR_SET_PDEATHSIG
    // (SIGTERM): control sends its final stop command and every process exits.
    let r = rig("ldie", &[]);
    let mut obs = Observer::new(&r);
    let mut l = launcher(&r, None);
    drive_nominal(&mut obs);
    let pids = obs.pids();
    assert_eq!(pids.len(), 6, "process table: {pids:?}");
    signal(l.id(), libc::SIGKILL);
    let _ = l.wait();
    let mut final_stop = false;
    obs.until(
        Duration::from_secs(10),
        "control's final stop command",
        |_, c, _, _| {
            final_stop |= c.reason & aligndrive_contracts::Validity::SHUTDOWN != 0;
            final_stop
        },
    );
    let t0 = Instant::now();
    // Alive: its /proc entry exists and it is no zombie (orphans are reaped by init, if ever).
    let alive = |p: &u32| {
        std::fs::read_to_string(format!("/proc/{p}/stat"))
            .ok()
            .and_then(|s| s.rsplit(") ").next().map(|r| !r.starts_with('Z')))
            .unwrap_or(false)
    };
    while pids.iter().any(alive) {
        let grace = Duration::from_millis(r.cfg.runtime.stop_grace_ms) + Duration::from_secs(5);
        assert!(
            t0.elapsed() < grace,
            "children outlived the launcher: {pids:?}"
        );
        std::thread::sleep(Duration::from_millis(50)); // polling process existence, not data
    }
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn a_stage_started_by_hand_into_a_running_pipeline_is_refused() {
    let r = rig("hand", &[]);
    let obs = Observer::new(&r);
    let mut l = launcher(&r, None);
    // Every stage of the pipeline holds its topics before the hand-started ones try: with only
    // the pid known, a hand-started perception could take the topics first (seen on a loaded
    // 2-core machine: it then ran, and the launcher's own perception was refused).
    let pid = obs.pid_when_all_ready(Stage::Perception);
    let perception = |cfg: &Path| {
        Command::new(env!("CARGO_BIN_EXE_aligndrive-perception"))
            .arg("--config")
            .arg(cfg)
            .stdin(Stdio::null())
            .output()
            .unwrap()
    };
    // Another configuration on the same prefixes (one planner value differs): refused at
    // start-up, naming the running pipeline's launcher and hashes.
    let text = std::fs::read_to_string(&r.cfg_path)
        .unwrap()
        .replace("max_accel = 3.75", "max_accel = 3.5");
    assert!(text.contains("max_accel = 3.5"), "the override applies");
    let other = r.dir.join("other.toml");
    std::fs::write(&other, text).unwrap();
    let out = perception(&other);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a foreign perception started: {err}");
    assert!(
        err.contains("refusing to join")
            && err.contains(&format!("launcher pid {}", l.id()))
            && err.contains("config hash")
            && err.contains("weights hash"),
        "{err}"
    );
    // The same configuration: the topic table admits exactly one publisher per topic, and
    // the running perception holds it.
    let out = perception(&r.cfg_path);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a second perception started: {err}");
    assert!(
        err.contains("admits exactly 1") && err.contains("/health/perception"),
        "{err}"
    );
    // The pipeline is untouched.
    assert_eq!(obs.pid_of(Stage::Perception), pid);
    signal(l.id(), libc::SIGTERM);
    assert!(l.wait().unwrap().success());
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn samples_of_another_pipeline_are_rejected_by_their_consumer() {
    use aligndrive_contracts::Validity;
    use aligndrive_contracts::messages::StageHealth;
    use aligndrive_ipc::FixedPublisher;
    let r = rig("foreign", &[]);
    // The vehicle alone, started by hand (no launcher), and a stray control of another
    // pipeline on the same prefixes: same configuration, other weights (another seed).
    let vehicle = Launched(
        Command::new(env!("CARGO_BIN_EXE_aligndrive-vehicle"))
            .arg("--config")
            .arg(&r.cfg_path)
            .stdin(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut stray = r.cfg.clone();
    stray.weights.seed += 1;
    let iox = startup_checks(&stray).unwrap();
    let ipc = Ipc::open("stray_control", &stray, &iox).unwrap();
    assert_ne!(
        ipc.identity(),
        aligndrive_contracts::PipelineId::of(&r.cfg).unwrap()
    );
    let cmds: FixedPublisher<ControlCommand> = FixedPublisher::new(&ipc, Topic::Command).unwrap();
    let health: FixedSubscriber<StageHealth> =
        FixedSubscriber::new(&ipc, Topic::Health(Stage::Vehicle)).unwrap();
    let command = ControlCommand {
        throttle: 0.5,
        accel: 1.0,
        mode: ControlMode::Nominal as u32,
        ..ControlCommand::default()
    };
    let t0 = Instant::now();
    let mut rejected = None;
    while t0.elapsed() < Duration::from_secs(20) && rejected.is_none() {
        let now = monotonic_ns();
        let mut h = FrameHeader::new(Stage::Control, 1, now);
        h.publish_time_ns = now;
        cmds.publish(&h, command).unwrap();
        if let Ok(Some((_, s))) = health.latest() {
            let input = s.inputs[0];
            if input.rejected > 0 {
                rejected = Some(input);
            }
        }
        std::thread::sleep(Duration::from_millis(50)); // the stray control's period
    }
    let input = rejected.expect("the vehicle never rejected the foreign commands");
    assert!(
        input.last_rejected_reason & Validity::FOREIGN_PIPELINE != 0,
        "{}",
        Validity(input.last_rejected_reason).describe()
    );
    assert_eq!(
        input.alive, 0,
        "foreign commands must not keep the input alive"
    );
    signal(vehicle.id(), libc::SIGTERM);
    let out = vehicle.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    let own = aligndrive_contracts::PipelineId::of(&r.cfg).unwrap();
    assert!(
        err.contains("another pipeline")
            && err.contains(&format!("{:016x}", ipc.identity().weights))
            && err.contains(&format!("{:016x}", own.weights)),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&r.dir);
}

/// Minor and major page faults of a process so far: fields 10 and 12 of `/proc/PID/stat`.
fn page_faults(pid: u32) -> (u64, u64) {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // After the command name (in parentheses, may hold spaces): field 3 onwards.
    let rest: Vec<&str> = stat.rsplit_once(") ").unwrap().1.split(' ').collect();
    (rest[7].parse().unwrap(), rest[9].parse().unwrap())
}

#[test]
fn no_process_of_the_tiny_pipeline_page_faults_after_warm_up() {
    // Issue 12 point 6. Shared memory is populated before the first frame (every chunk of
    // every publisher, the segments of every producer a process is connected to) and every
    // stage warms its kernels up before it reports ready: once frames flow, no process
    // touches a page it has not touched before. Measured: minor and major faults of each of
    // the six stage processes (`/proc/PID/stat`) between the 10th frame planned (control
    // commands every plan, valid or not, so a loaded machine measures the same path) and
    // `FRAMES` frames later.
    //
    // The safety path and the frame source (control, vehicle, sensor) lock their memory
    // (`lock_memory`, as `config/vehicle.toml` deploys them): unlocked, a path first taken
    // after warm-up (a first hold for a late plan under load, a first warning) can fault in a
    // text page of its binary, which says nothing about the hot path; control did so once at
    // +1 on a loaded machine. Locked, everything mapped later is populated at once, so a heap
    // or a mapping that grows per frame still shows. The model stages run unlocked: locked,
    // their start-up took 30-50x longer in a CI-like run here (weights 11 s, warm-up 19 s;
    // docs/deployment.md), too slow for this test's warm-up window.
    const FRAMES: u64 = 25;
    const LOCKED: [Stage; 3] = [Stage::Control, Stage::Vehicle, Stage::Sensor];
    // (An entry names its restart policy: the defaults, never for these three.)
    let entries: Vec<(String, String)> = LOCKED
        .iter()
        .flat_map(|s| {
            let key = |k: &str| format!("runtime.processes.{}.{k}", s.name());
            [
                (key("restart"), "\"never\"".to_string()),
                (key("lock_memory"), "true".to_string()),
            ]
        })
        .collect();
    let lock = aligndrive_runtime::os::Limits::current().memlock_problem("control");
    if let Some(p) = &lock {
        eprintln!(
            "SKIPPED LOCK: {p}. Control, vehicle and sensor run unlocked: a rarely taken path \
             may fault in a text page and fail this check"
        );
    }
    let overrides: Vec<(&str, &str)> = if lock.is_none() {
        entries
            .iter()
            .map(|(k, v)| (k.as_str(), v.as_str()))
            .collect()
    } else {
        Vec::new()
    };
    let r = rig("pf", &overrides);
    let mut obs = Observer::new(&r);
    let mut l = launcher(&r, None);
    // The plan frame id of the command after `n` more frames have been planned.
    let wait_frames = |obs: &mut Observer, n: u64, what: &str| {
        let (mut first, mut last) = (None, 0);
        obs.until(Duration::from_secs(60), what, |_, c, _, _| {
            let f0 = *first.get_or_insert(c.plan_frame_id);
            last = c.plan_frame_id;
            c.plan_frame_id >= f0 + n
        });
        last
    };
    wait_frames(&mut obs, 10, "10 more frames of warm-up");
    let pids: Vec<(Stage, u32)> = Stage::ALL.iter().map(|s| (*s, obs.pid_of(*s))).collect();
    let before: Vec<(u64, u64)> = pids.iter().map(|(_, p)| page_faults(*p)).collect();
    let from = wait_frames(&mut obs, 0, "the next command");
    let to = wait_frames(&mut obs, FRAMES, "the measured frames");
    let after: Vec<(u64, u64)> = pids.iter().map(|(_, p)| page_faults(*p)).collect();
    // Still the same processes (a restart would measure another process).
    for (s, p) in &pids {
        assert_eq!(
            obs.pid_of(*s),
            *p,
            "{s} was restarted during the measurement"
        );
    }
    signal(l.id(), libc::SIGTERM);
    assert!(l.wait().unwrap().success());
    let report: Vec<String> = pids
        .iter()
        .zip(before.iter().zip(&after))
        .map(|((s, _), (b, a))| format!("{s}: +{} minor, +{} major", a.0 - b.0, a.1 - b.1))
        .collect();
    eprintln!(
        "page faults over frames {from}..{to}: {}",
        report.join(", ")
    );
    assert!(to >= from + FRAMES);
    assert!(
        before.iter().zip(&after).all(|(b, a)| a == b),
        "page faults after warm-up over frames {from}..{to}: {}",
        report.join(", ")
    );
    let _ = std::fs::remove_dir_all(&r.dir);
}
