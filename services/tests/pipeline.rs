//! Multi-process tests: the launcher runs the real `aligndrive-*` binaries; the test process
//! observes the topics through `aligndrive-ipc` with its own unique service and iceoryx2
//! prefixes, so the tests run in parallel.
//!
//! Until the model stages are wired (see `src/bin/longitudinal.rs`), perception, drive path and
//! longitudinal are disabled in these configs and the plan is produced by a *test-only* stand-in
//! for the longitudinal process: this test binary re-executed as `plan_producer_child`. It
//! registers the node name `longitudinal`, follows the real frames (frame id, sensor time,
//! pose) and publishes a straight 3 m/s plan. It is never shipped.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use aligndrive_config::Config;
use aligndrive_contracts::layout::plan as names;
use aligndrive_contracts::messages::{ControlCommand, ControlMode, ProcessTable, VehicleState};
use aligndrive_contracts::{FrameHeader, Stage, Topic};
use aligndrive_ipc::{
    EventLoop, FixedSubscriber, Input, Ipc, TensorPublisher, TensorSubscriber, Wake,
};
use aligndrive_runtime::clock::monotonic_ns;
use aligndrive_runtime::process::{startup_checks, stop_flag};

const DEADLINE_MS: u64 = 250;
const CONTROL_HZ: f64 = 20.0;
/// Scheduling slack on a loaded 2-core machine (documented, not a latency claim).
const SLACK_MS: u64 = 150;

struct Rig {
    dir: PathBuf,
    cfg_path: PathBuf,
    cfg: Config,
    prefix: String,
}

fn rig(name: &str, extra: &str) -> Rig {
    let tag = format!("{name}{}", std::process::id());
    let dir = std::env::temp_dir().join(format!("aligndrive-test-{tag}"));
    std::fs::create_dir_all(&dir).unwrap();
    let iox = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/iceoryx2.toml");
    let text = format!(
        "{}\n[runtime]\nservice_prefix = \"t-{tag}\"\niceoryx2_prefix = \"iox2_t{name}_\"\n\
         iceoryx2_config = \"{}\"\nframe_hz = 10.0\ncontrol_hz = {CONTROL_HZ}\nready_timeout_ms = 20000\n\
         drain_ms = 500\n{extra}\n\
         [runtime.stages.longitudinal]\nbudget_ms = 50\ndeadline_ms = {DEADLINE_MS}\nmax_age_ms = 400\n\
         [runtime.safe_stop]\nhold_ms = 300\nrecover_valid_plans = 3\n\
         [runtime.processes.perception]\nrestart = \"never\"\nenabled = false\n\
         [runtime.processes.drive_path]\nrestart = \"never\"\nenabled = false\n\
         [runtime.processes.longitudinal]\nrestart = \"never\"\nenabled = false\n",
        aligndrive_config::TINY_TOML,
        iox.display()
    );
    let cfg_path = dir.join("test.toml");
    std::fs::write(&cfg_path, &text).unwrap();
    let cfg = Config::from_file(&cfg_path).unwrap();
    Rig {
        dir,
        cfg_path,
        cfg,
        // Per test, not per run: iceoryx2 keeps one small `*.global_mgmt` file per prefix.
        prefix: format!("iox2_t{name}_"),
    }
}

fn launcher(r: &Rig, frames: Option<u64>) -> Child {
    let mut c = Command::new(env!("CARGO_BIN_EXE_aligndrive"));
    c.arg("run").arg("--config").arg(&r.cfg_path);
    if let Some(n) = frames {
        c.arg("--frames").arg(n.to_string());
    }
    c.stdout(Stdio::piped()).spawn().unwrap()
}

fn plan_producer(r: &Rig) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "plan_producer_child",
            "--nocapture",
            "--test-threads",
            "1",
        ])
        .env("ALIGNDRIVE_TEST_PLAN_PRODUCER", &r.cfg_path)
        .stdout(Stdio::null())
        .spawn()
        .unwrap()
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
    obs.until(
        Duration::from_secs(30),
        "nominal driving at > 1.5 m/s",
        |_, c, v, _| c.mode() == ControlMode::Nominal && v > 1.5,
    );
}

fn expect_safe_stop(obs: &mut Observer, t_fault: u64) {
    let bound_ns = (DEADLINE_MS + (1000.0 / CONTROL_HZ) as u64 + SLACK_MS) * 1_000_000;
    let mut first = None;
    obs.until(
        Duration::from_secs(5),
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

/// Not a test on its own: the plan stand-in, run when the env var names a config.
#[test]
fn plan_producer_child() {
    let Some(path) = std::env::var_os("ALIGNDRIVE_TEST_PLAN_PRODUCER") else {
        return;
    };
    let cfg = Config::from_file(Path::new(&path)).unwrap();
    let stop = stop_flag().unwrap();
    let iox = startup_checks(&cfg).unwrap();
    let ipc = Ipc::open(Stage::Longitudinal.name(), &cfg, &iox).unwrap();
    let frames = TensorSubscriber::new(&ipc, Topic::Frame).unwrap();
    let mut plans = TensorPublisher::new(&ipc, Topic::Plan).unwrap();
    let layout = plans.layout().clone();
    let dt = cfg.planning.step_dt;
    let inputs: [&dyn Input; 1] = [&frames];
    EventLoop::run(&inputs, None, &stop, |w| {
        if let Wake::Data(_) = w {
            while let Ok(Some(f)) = frames.receive() {
                let mut s = plans.loan().unwrap();
                let p = s.payload_mut();
                for (t, x) in layout
                    .tensor_mut(p, names::SELECTED_PROFILE)
                    .unwrap()
                    .iter_mut()
                    .enumerate()
                {
                    *x = 3.0 * dt * t as f32;
                }
                for (t, q) in layout
                    .tensor_mut(p, names::TRAJECTORY)
                    .unwrap()
                    .chunks_exact_mut(2)
                    .enumerate()
                {
                    q[0] = 0.0;
                    q[1] = 3.0 * dt * t as f32;
                }
                for (k, q) in layout
                    .tensor_mut(p, names::SELECTED_PATH)
                    .unwrap()
                    .chunks_exact_mut(2)
                    .enumerate()
                {
                    q[0] = 0.0;
                    q[1] = 2.0 * (k + 1) as f32;
                }
                let mut h = FrameHeader::new(Stage::Longitudinal, 0, 0);
                layout.declare(&mut h);
                h.inherit(f.user_header());
                h.stage_start_ns[3] = monotonic_ns();
                h.stage_end_ns[3] = monotonic_ns();
                h.publish_time_ns = monotonic_ns();
                *s.user_header_mut() = h;
                plans.send(s).unwrap();
            }
        }
        ControlFlow::Continue(())
    })
    .unwrap();
}

#[test]
fn nominal_run_emits_a_command_for_every_frame() {
    let r = rig("nom", "");
    let mut prod = plan_producer(&r);
    let mut obs = Observer::new(&r);
    std::thread::sleep(Duration::from_millis(300)); // producer connects (not a message wait)
    let frames = 30u64;
    let l = launcher(&r, Some(frames));
    let mut seen = vec![false; frames as usize];
    obs.until(
        Duration::from_secs(40),
        "commands for every frame",
        |_, c, _, _| {
            if let Some(s) = seen.get_mut(c.plan_frame_id as usize) {
                *s = true;
            }
            assert!(c.accel.is_finite() && c.steer.is_finite());
            seen.iter().all(|s| *s)
        },
    );
    let out = l.wait_with_output().unwrap();
    assert!(out.status.success(), "launcher failed: {out:?}");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("sensor") && text.contains("control"),
        "{text}"
    );
    signal(prod.id(), libc::SIGTERM);
    let _ = prod.wait();
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn sigkill_of_the_plan_stage_safe_stops_and_restart_recovers() {
    let r = rig("kill", "");
    let mut prod = plan_producer(&r);
    let mut obs = Observer::new(&r);
    let mut l = launcher(&r, None);
    drive_nominal(&mut obs);
    let t = monotonic_ns();
    signal(prod.id(), libc::SIGKILL);
    let _ = prod.wait();
    expect_safe_stop(&mut obs, t);
    // Restarting the stage brings back nominal driving.
    let mut prod = plan_producer(&r);
    drive_nominal(&mut obs);
    signal(l.id(), libc::SIGTERM);
    assert!(l.wait().unwrap().success());
    signal(prod.id(), libc::SIGTERM);
    let _ = prod.wait();
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn sigstop_of_the_plan_stage_safe_stops_and_sigcont_recovers() {
    let r = rig("stop", "");
    let mut prod = plan_producer(&r);
    let mut obs = Observer::new(&r);
    let mut l = launcher(&r, None);
    drive_nominal(&mut obs);
    let t = monotonic_ns();
    signal(prod.id(), libc::SIGSTOP);
    expect_safe_stop(&mut obs, t);
    signal(prod.id(), libc::SIGCONT);
    drive_nominal(&mut obs);
    signal(l.id(), libc::SIGTERM);
    assert!(l.wait().unwrap().success());
    signal(prod.id(), libc::SIGTERM);
    let _ = prod.wait();
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn sigterm_to_the_launcher_ends_every_child_and_leaves_no_segments() {
    let r = rig("term", "");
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
    while pids.len() < 3 && t0.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(100)); // polling the process table, not data
        pids = obs.pids();
    }
    assert!(pids.len() >= 3, "process table: {pids:?}");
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
