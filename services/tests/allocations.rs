//! No heap allocation per frame after warm-up, in every process, at tiny (issue 13 point 5),
//! with the counting allocator every process installs (`aligndrive_telemetry::heap`, all
//! threads, `alloc`/`alloc_zeroed`/`realloc` calls). The tests share the process-wide counter,
//! so they run one at a time (`SERIAL`).
//!
//! * `every_process_of_the_tiny_pipeline_allocates_nothing_after_warm_up`: the six processes
//!   of a running tiny pipeline as shipped (the camera's JPEG round trip on), each as it really
//!   runs (event loop, IPC, health reports), each reporting its count in its health
//!   (`StageHealth::heap_allocations`): 0 in each over 20 frames after 10 of warm-up.
//! * `model_stages_allocate_nothing_per_frame`: the three model stages' `Stage::process`
//!   (perception with the JPEG round trip, resize and normalisation; drive path; longitudinal
//!   with the selection), each frame counted: 0.
//! * `sensor_vehicle_control_and_their_ports_allocate_nothing_per_frame`: the sensor's scene
//!   render, the vehicle's bicycle step, control's safe stop + re-framing + controller +
//!   command, and loaning, publishing and receiving a frame, a state and a command: each 0.
//!
//! What allocated before (2026-12-16): iceoryx2 0.10's `ipc::Service` (an `Rc` per loan) and its
//! `WaitSet` (two `Vec`s per wake), now replaced by `aligndrive_ipc`'s own service variant and
//! event loop (`common/ipc/src/pooled.rs`, `wait.rs`), and the JPEG crates (26 per camera and
//! frame), now replaced by libjpeg-turbo's lossy core reimplemented with buffers made once
//! (`common/camera/src/jpeg`). Outside these windows, fault episodes still allocate: a missed
//! deadline asks iceoryx2 for the node list (`Ipc::liveness`), and a fault's log line formats
//! its fields.

use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use aligndrive_config::Config;
use aligndrive_contracts::messages::{ControlCommand, StageHealth, VehicleState};
use aligndrive_contracts::{FrameHeader, Stage, TensorLayout, Topic, Validity};
use aligndrive_ipc::{FixedPublisher, FixedSubscriber, Ipc, TensorPublisher, TensorSubscriber};
use aligndrive_nn::WeightSource;
use aligndrive_runtime::Stage as _;
use aligndrive_runtime::control::{ControlLaw as _, PlanView, command_from};
use aligndrive_runtime::nodes::reframe;
use aligndrive_runtime::process::startup_checks;
use aligndrive_runtime::safe_stop::SafeStop;
use aligndrive_runtime::scene::SyntheticScene;
use aligndrive_runtime::stage::FrameContext;
use aligndrive_runtime::vehicle::Bicycle;
use aligndrive_services::OfficialController;
use aligndrive_services::stages::{DrivePathStage, LongitudinalStage, PerceptionStage};
use aligndrive_testkit::alloc_count;
use aligndrive_testkit::payloads::Payloads;
use aligndrive_testkit::pipeline::Launched;
use aligndrive_testkit::rig::tiny_rig;

#[global_allocator]
static GLOBAL: alloc_count::Counting = alloc_count::Counting;

const FRAMES: u64 = 20;
const WARM_UP: u64 = 3;

/// The counter is process-wide: one test at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn ctx(i: u64) -> FrameContext {
    FrameContext {
        frame_id: i,
        sensor_time_ns: 1_000_000_000 + i * 100_000_000,
        ego: [0.0, 0.0, 0.0, 2.0],
        learn: true,
    }
}

/// Runs `f` and returns the allocations it made.
fn count(f: impl FnOnce()) -> usize {
    let before = alloc_count::allocations();
    f();
    alloc_count::allocations() - before
}

#[test]
fn model_stages_allocate_nothing_per_frame() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let cfg = Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap();
    assert!(
        cfg.input.jpeg_round_trip,
        "the tiny config runs the camera's JPEG round trip, so this test counts it"
    );
    let src = WeightSource::generator(cfg.weights.seed);
    let root = src.root();
    let mut per = PerceptionStage::new(&cfg, &root).unwrap();
    let mut drive = DrivePathStage::new(&cfg, &root).unwrap();
    let mut long = LongitudinalStage::new(&cfg, &root, None).unwrap();
    let Payloads {
        lf,
        lx,
        lp,
        lq,
        mut fr,
        mut fx,
        mut fp,
        mut fq,
    } = Payloads::new(&cfg).unwrap();
    let mut scene = SyntheticScene::new(&cfg).unwrap();
    let mut rows = Vec::new();
    for k in 0..WARM_UP + FRAMES {
        scene.render(k, &VehicleState::default(), &mut fr).unwrap();
        let c = ctx(k);
        let a_per = count(|| {
            per.process(&c, &[&fr], &[&lf], &mut fx, &lx).unwrap();
        });
        let a_drive = count(|| {
            drive.process(&c, &[&fx], &[&lx], &mut fp, &lp).unwrap();
        });
        let a_long = count(|| {
            long.process(&c, &[&fp, &fx], &[&lp, &lx], &mut fq, &lq)
                .unwrap();
        });
        if k >= WARM_UP {
            rows.push((a_per, a_drive, a_long));
        }
    }
    eprintln!(
        "allocations per frame after {WARM_UP} warm-up frames, {} cameras (perception with the \
         JPEG round trip, resize and normalisation | drive_path | longitudinal):",
        cfg.model.cameras
    );
    for (k, r) in rows.iter().enumerate() {
        eprintln!("  frame {k:>2}: {:>6} | {:>3} | {:>3}", r.0, r.1, r.2);
    }
    for (k, &(a_per, a_drive, a_long)) in rows.iter().enumerate() {
        assert_eq!(a_per, 0, "perception allocated {a_per} times in frame {k}");
        assert_eq!(
            a_drive, 0,
            "drive_path allocated {a_drive} times in frame {k}"
        );
        assert_eq!(
            a_long, 0,
            "longitudinal allocated {a_long} times in frame {k}"
        );
    }
}

#[test]
fn sensor_vehicle_control_and_their_ports_allocate_nothing_per_frame() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let rig = tiny_rig("allocio", &[]).expect("test configuration");
    let cfg = &rig.cfg;
    let iox = startup_checks(cfg).expect("iceoryx2 configuration");
    let prod = Ipc::open("alloc_producer", cfg, &iox).expect("producer node");
    let cons = Ipc::open("alloc_consumer", cfg, &iox).expect("consumer node");
    let frames_in = TensorSubscriber::new(&cons, Topic::Frame).expect("frame subscriber");
    let mut frames_out = TensorPublisher::new(&prod, Topic::Frame).expect("frame publisher");
    let states_in: FixedSubscriber<VehicleState> =
        FixedSubscriber::new(&cons, Topic::VehicleState).expect("state subscriber");
    let states_out: FixedPublisher<VehicleState> =
        FixedPublisher::new(&prod, Topic::VehicleState).expect("state publisher");
    let cmds_in: FixedSubscriber<ControlCommand> =
        FixedSubscriber::new(&cons, Topic::Command).expect("command subscriber");
    let cmds_out: FixedPublisher<ControlCommand> =
        FixedPublisher::new(&prod, Topic::Command).expect("command publisher");
    let mut scene = SyntheticScene::new(cfg).unwrap();
    let mut car = Bicycle::new(&cfg.runtime.vehicle);
    let mut law = OfficialController::new(&cfg.control).unwrap();
    let mut safe = SafeStop::new(&cfg.runtime.safe_stop);
    let n = TensorLayout::plan(cfg)
        .unwrap()
        .get(aligndrive_contracts::layout::plan::WAYPOINTS)
        .unwrap()
        .len;
    // A gentle left curve ahead, in the ego frame of the plan.
    let traj: Vec<f32> = (0..n)
        .map(|i| {
            if i % 2 == 0 {
                -0.05 * (i * i) as f32
            } else {
                0.8 * i as f32
            }
        })
        .collect();
    let (mut traj_now, mut fastest_now) = (vec![0.0f32; n], vec![0.0f32; n]);
    // (sensor: render, frame loan + send, frame receive; vehicle: step, state publish, state
    // receive; control: safe stop + reframe + law + command, command publish, receive)
    let mut rows = Vec::new();
    let t0 = 1_000_000_000u64;
    for k in 0..WARM_UP + FRAMES {
        let now = t0 + k * 100_000_000;
        let ego = *car.state();
        let mut r = [0usize; 9];
        let mut sample = None;
        r[1] += count(|| sample = Some(frames_out.loan().unwrap()));
        let mut sample = sample.expect("loaned");
        r[0] = count(|| scene.render(k, &ego, sample.payload_mut()).unwrap());
        r[1] += count(|| {
            let h = sample.user_header_mut();
            h.frame_id = k;
            h.sensor_time_ns = now;
            frames_out.send(sample).unwrap();
        });
        r[2] = count(|| while frames_in.receive().unwrap().is_some() {});
        let mut cmd = ControlCommand::default();
        r[6] = count(|| {
            let d = safe.step(now, Validity(0), Validity(0), true, ego.speed);
            reframe(&traj, [0.0, 0.0, 0.0, ego.speed], &ego, &mut traj_now);
            reframe(&traj, [0.0, 0.0, 0.0, ego.speed], &ego, &mut fastest_now);
            let view = PlanView {
                waypoints: &traj_now,
                fastest_waypoints: &fastest_now,
                command: 3,
                light_state: 0,
            };
            let out = law.step(&view, ego.speed).unwrap();
            cmd = command_from(out, &cfg.runtime.vehicle);
            cmd.mode = d.mode as u32;
        });
        let mut h = FrameHeader::new(Stage::Control, k, now);
        h.publish_time_ns = now;
        r[7] = count(|| {
            cmds_out.publish(&h, cmd).unwrap();
        });
        r[8] = count(|| while cmds_in.receive().unwrap().is_some() {});
        r[3] = count(|| car.step(Some(&cmd), 0.05));
        let s = *car.state();
        r[4] = count(|| {
            states_out.publish(&h, s).unwrap();
        });
        r[5] = count(|| while states_in.receive().unwrap().is_some() {});
        if k >= WARM_UP {
            rows.push(r);
        }
    }
    rig.cleanup();
    eprintln!(
        "allocations per frame after {WARM_UP} warm-up frames: sensor render | frame loan+send | \
         frame receive || vehicle step | state publish | state receive || control step | \
         command publish | command receive"
    );
    for (k, r) in rows.iter().enumerate() {
        eprintln!(
            "  frame {k:>2}: {:>3} | {:>3} | {:>3} || {:>3} | {:>3} | {:>3} || {:>3} | {:>3} | {:>3}",
            r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8]
        );
    }
    for (k, r) in rows.iter().enumerate() {
        for (i, what) in [
            (0, "the scene render"),
            (3, "the vehicle step"),
            (6, "the control step"),
        ] {
            assert_eq!(r[i], 0, "frame {k}: {what} allocated {} times", r[i]);
        }
        for (i, what) in [
            (1, "loaning and sending a frame"),
            (2, "receiving a frame"),
            (4, "publishing a state"),
            (5, "receiving a state"),
            (7, "publishing a command"),
            (8, "receiving a command"),
        ] {
            assert_eq!(r[i], 0, "frame {k}: {what} allocated {} times", r[i]);
        }
    }
}

/// Drains `sub`, then waits up to `within` for its next report (one published after this call
/// began) and returns it.
fn fresh_health(sub: &FixedSubscriber<StageHealth>, stage: Stage, within: Duration) -> StageHealth {
    let _ = sub.latest();
    let t0 = Instant::now();
    while t0.elapsed() < within {
        if let Ok(Some((_, h))) = sub.latest() {
            return h;
        }
        std::thread::sleep(Duration::from_millis(20)); // polling a test observer
    }
    panic!("no health report of {stage} within {within:?}");
}

/// Waits until a command about plan frame `frame` or later arrives; returns its frame id.
fn until_planned(cmds: &FixedSubscriber<ControlCommand>, frame: u64, within: Duration) -> u64 {
    let t0 = Instant::now();
    while t0.elapsed() < within {
        while let Ok(Some(s)) = cmds.receive() {
            if s.payload().plan_frame_id >= frame {
                return s.payload().plan_frame_id;
            }
        }
        std::thread::sleep(Duration::from_millis(20)); // polling a test observer
    }
    panic!("no command about frame {frame} within {within:?}");
}

#[test]
fn every_process_of_the_tiny_pipeline_allocates_nothing_after_warm_up() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    const WARM_UP_FRAMES: u64 = 10;
    let rig = tiny_rig(
        "alloc",
        &[
            // Generated weights see confident agents on the ego's own box: keep the collision
            // rules out of the loop so that the vehicle drives (as tests/pipeline.rs does).
            ("selection.agent_min_confidence", "1.0"),
        ],
    )
    .expect("test configuration");
    let iox = startup_checks(&rig.cfg).expect("iceoryx2 configuration");
    let ipc = Ipc::open("alloc_observer", &rig.cfg, &iox).expect("observer node");
    let cmds: FixedSubscriber<ControlCommand> =
        FixedSubscriber::new(&ipc, Topic::Command).expect("command subscriber");
    let health: Vec<FixedSubscriber<StageHealth>> = Stage::ALL
        .iter()
        .map(|s| FixedSubscriber::new(&ipc, Topic::Health(*s)).expect("health subscriber"))
        .collect();
    let mut launcher = Launched(
        Command::new(env!("CARGO_BIN_EXE_aligndrive"))
            .arg("run")
            .arg("--config")
            .arg(&rig.cfg_path)
            .stdout(Stdio::null())
            .spawn()
            .expect("launcher"),
    );
    let wait = Duration::from_secs(90);
    let report = |label: &str| -> Vec<StageHealth> {
        Stage::ALL
            .iter()
            .zip(&health)
            .map(|(s, sub)| {
                let h = fresh_health(sub, *s, Duration::from_secs(5));
                eprintln!(
                    "  {label} {s:>12}: {:>6} published, {:>8} heap allocations so far",
                    h.published, h.heap_allocations
                );
                h
            })
            .collect()
    };
    let from = until_planned(&cmds, WARM_UP_FRAMES, wait);
    let before = report("after warm-up");
    let to = until_planned(&cmds, from + FRAMES + 2, wait);
    let after = report("20 frames on  ");
    // SAFETY: kill(2) on the launcher this test started.
    unsafe { libc::kill(launcher.id() as i32, libc::SIGTERM) };
    let ended = launcher.wait().expect("launcher exit");
    rig.cleanup();
    eprintln!("frames planned {from}..{to}");
    for ((s, b), a) in Stage::ALL.iter().zip(&before).zip(&after) {
        assert_eq!(a.pid, b.pid, "{s} was restarted during the measurement");
        assert!(
            b.heap_allocations > 0,
            "{s} reports no allocation at all: its binary does not install the counting allocator"
        );
        assert!(
            a.published >= b.published + FRAMES,
            "{s} published {} messages over the window, fewer than {FRAMES}",
            a.published - b.published
        );
        assert_eq!(
            a.heap_allocations - b.heap_allocations,
            0,
            "{s} allocated {} times over {} messages after warm-up ({} deadline misses in the \
             window: a miss asks iceoryx2 for the node list, which allocates)",
            a.heap_allocations - b.heap_allocations,
            a.published - b.published,
            a.deadline_misses - b.deadline_misses
        );
    }
    assert!(ended.success(), "the launcher failed: {ended:?}");
}
