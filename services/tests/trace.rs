//! Latency tracing end to end, multi-process: `aligndrive run --trace` on `config/tiny.toml`
//! (own prefixes), checked with Perfetto's own trace processor against the headers an observer
//! in this test process captured from every data topic; the end-of-run statistics
//! (`--stats-json`) against the trace's per-stage durations; `aligndrive top --once` beside a
//! running pipeline.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use aligndrive_config::Config;
use aligndrive_contracts::messages::{ControlCommand, VehicleState};
use aligndrive_contracts::{FrameHeader, STAGES, Stage, Topic};
use aligndrive_ipc::{EventLoop, FixedSubscriber, Input, Ipc, TensorSubscriber, Wake};
use aligndrive_runtime::process::startup_checks;
use aligndrive_telemetry::perfetto::{self, Expected, Row, int, text};
use aligndrive_testkit::pipeline::Launched;
use serde_json::Value;

struct Rig {
    dir: PathBuf,
    cfg_path: PathBuf,
    cfg: Config,
}

/// `config/tiny.toml` with this test's prefixes.
fn rig(name: &str) -> Rig {
    let tag = format!("{name}{}", std::process::id());
    let dir = std::env::temp_dir().join(format!("aligndrive-test-{tag}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let iox = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/iceoryx2.toml");
    let mut doc: toml::Table = aligndrive_config::TINY_TOML.parse().unwrap();
    let rt = doc
        .entry("runtime")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()))
        .as_table_mut()
        .unwrap();
    rt.insert("service_prefix".into(), format!("t-{tag}").into());
    // Per test, not per run: iceoryx2 keeps one small `*.global_mgmt` file per prefix.
    rt.insert("iceoryx2_prefix".into(), format!("iox2_t{name}_").into());
    rt.insert("iceoryx2_config".into(), iox.display().to_string().into());
    let cfg_path = dir.join("test.toml");
    std::fs::write(&cfg_path, doc.to_string()).unwrap();
    let cfg = Config::from_file(&cfg_path).unwrap();
    Rig { dir, cfg_path, cfg }
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on a pid this test started.
    unsafe { libc::kill(pid as i32, sig) };
}

/// The first header of every frame on each data topic, as an independent subscriber sees them.
#[derive(Default)]
struct Seen {
    /// Per stage (the producer of the topic): frame id → header.
    first: [BTreeMap<u64, FrameHeader>; STAGES],
}

impl Seen {
    fn add(&mut self, stage: Stage, h: &FrameHeader) {
        // Control's init commands and the vehicle's start-up steps carry frame id 0 without
        // being about a camera frame; the frame's own messages all carry the sensor stamp.
        if h.stage_end_ns[Stage::Sensor.index()] == 0 {
            return;
        }
        self.first[stage.index()].entry(h.frame_id).or_insert(*h);
    }
}

/// Subscribes to the six data topics and records the first header per frame of each until
/// `child` exits.
fn observe(r: &Rig, child: &mut Child, watchdog: Duration) -> Seen {
    let iox = startup_checks(&r.cfg).unwrap();
    let ipc = Ipc::open("trace_observer", &r.cfg, &iox).unwrap();
    let frame = TensorSubscriber::new(&ipc, Topic::Frame).unwrap();
    let features = TensorSubscriber::new(&ipc, Topic::Features).unwrap();
    let paths = TensorSubscriber::new(&ipc, Topic::Paths).unwrap();
    let plan = TensorSubscriber::new(&ipc, Topic::Plan).unwrap();
    let cmds: FixedSubscriber<ControlCommand> = FixedSubscriber::new(&ipc, Topic::Command).unwrap();
    let state: FixedSubscriber<VehicleState> =
        FixedSubscriber::new(&ipc, Topic::VehicleState).unwrap();
    let tensors = [&frame, &features, &paths, &plan];
    let inputs: [&dyn Input; 6] = [&frame, &features, &paths, &plan, &cmds, &state];
    let mut seen = Seen::default();
    let stop = AtomicBool::new(false);
    let t0 = Instant::now();
    let mut exited = false;
    EventLoop::run(&inputs, Some(Duration::from_millis(20)), &stop, |w| {
        // Drain every topic on every wake-up: a queue never overflows unseen.
        for (k, sub) in tensors.iter().enumerate() {
            while let Ok(Some(s)) = sub.receive() {
                seen.add(Stage::ALL[k], s.user_header());
            }
        }
        while let Ok(Some(s)) = cmds.receive() {
            seen.add(Stage::Control, s.user_header());
        }
        while let Ok(Some(s)) = state.receive() {
            seen.add(Stage::Vehicle, s.user_header());
        }
        if matches!(w, Wake::Tick) && child.try_wait().unwrap().is_some() {
            exited = true;
            return ControlFlow::Break(());
        }
        if t0.elapsed() > watchdog {
            return ControlFlow::Break(());
        }
        ControlFlow::Continue(())
    })
    .unwrap();
    assert!(exited, "watchdog: the run did not end within {watchdog:?}");
    seen
}

/// Nearest-rank quantile, as `StatsWindow` computes it.
fn quantile(sorted: &[i64], q: f64) -> i64 {
    let n = sorted.len();
    let rank = ((q * n as f64).ceil() as usize).clamp(1, n) - 1;
    sorted[rank]
}

/// (p50, p99, max, count) of `v` in ns.
fn summary(mut v: Vec<i64>) -> (i64, i64, i64, i64) {
    if v.is_empty() {
        return (0, 0, 0, 0);
    }
    v.sort_unstable();
    (
        quantile(&v, 0.5),
        quantile(&v, 0.99),
        *v.last().unwrap(),
        v.len() as i64,
    )
}

fn stats_of(v: &Value) -> (i64, i64, i64, i64) {
    let g = |k: &str| v[k].as_i64().unwrap_or(-1);
    (g("p50_ns"), g("p99_ns"), g("max_ns"), g("count"))
}

#[test]
fn traced_run_matches_the_headers_and_the_end_of_run_table() {
    let Some(engine) = perfetto::engine().expect("Perfetto engine") else {
        return;
    };
    let r = rig("trace");
    let frames = 16u64;
    let trace = r.dir.join("run.trace.json");
    let stats_file = r.dir.join("stats.json");
    let t0 = Instant::now();
    let mut child = Launched(
        Command::new(env!("CARGO_BIN_EXE_aligndrive"))
            .arg("run")
            .arg("--config")
            .arg(&r.cfg_path)
            .arg("--frames")
            .arg(frames.to_string())
            .arg("--trace")
            .arg(&trace)
            .arg("--stats-json")
            .arg(&stats_file)
            .stdout(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let seen = observe(&r, &mut child, Duration::from_secs(120));
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "aligndrive run failed:\n{stdout}");
    eprintln!("run took {:.1} s", t0.elapsed().as_secs_f64());
    let spans: usize = stdout
        .lines()
        .find(|l| l.starts_with("trace "))
        .and_then(|l| l.rsplit(", ").next())
        .and_then(|s| s.strip_suffix(" spans"))
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no trace summary in:\n{stdout}"));
    assert!(spans > 0, "no spans recorded:\n{stdout}");

    // The camera's every frame; downstream, a stage may skip a frame when a newer one is
    // queued (the run still has to get most of them through).
    assert_eq!(seen.first[Stage::Sensor.index()].len() as u64, frames);
    for w in Stage::ALL.windows(2) {
        let (up, down) = (&seen.first[w[0].index()], &seen.first[w[1].index()]);
        assert!(
            down.keys().all(|f| up.contains_key(f)) && down.len() as u64 >= frames / 2,
            "{}: frames {:?}, {}: frames {:?}",
            w[0],
            up.keys().collect::<Vec<_>>(),
            w[1],
            down.keys().collect::<Vec<_>>()
        );
    }
    // The chain carries every upstream stage's stamps and publish time: what control's
    // command says about stage k is what stage k's own topic said.
    for (f, c) in &seen.first[Stage::Control.index()] {
        for s in &Stage::ALL[..Stage::Control.index()] {
            let own = &seen.first[s.index()][f];
            let i = s.index();
            assert_eq!(
                (
                    c.stage_start_ns[i],
                    c.stage_end_ns[i],
                    c.stage_publish_ns[i]
                ),
                (
                    own.stage_start_ns[i],
                    own.stage_end_ns[i],
                    own.publish_time_ns
                ),
                "frame {f}: the command's copy of {s}'s stamps"
            );
        }
    }

    // The trace against the captured headers, by Perfetto's SQL.
    let mut want = Expected {
        spans: Some(spans),
        ..Expected::default()
    };
    for s in Stage::ALL {
        let i = s.index();
        for (f, h) in &seen.first[i] {
            let (a, b) = (h.stage_start_ns[i] as i64, h.stage_end_ns[i] as i64);
            want.slices.insert((*f as i64, s), (a, b - a));
        }
    }
    let problems = perfetto::check_trace(engine, &trace, &want).unwrap();
    assert!(
        problems.is_empty(),
        "Perfetto disagrees with the headers:\n{}",
        problems.join("\n")
    );
    // The check can fail: one nanosecond off in one stage is reported.
    let mut wrong = want.clone();
    let key = *want
        .slices
        .keys()
        .find(|(_, s)| *s == Stage::DrivePath)
        .unwrap();
    wrong.slices.get_mut(&key).unwrap().1 += 1;
    let problems = perfetto::check_trace(engine, &trace, &wrong).unwrap();
    let needle = format!("frame {} drive_path: (ts, dur)", key.0);
    assert!(
        problems.len() == 1 && problems[0].starts_with(&needle),
        "{problems:?}"
    );

    // The end-of-run table agrees with the trace over the same window (every frame control
    // recorded: the window is larger than the run).
    let stats: Value =
        serde_json::from_str(&std::fs::read_to_string(&stats_file).unwrap()).unwrap();
    let rows = perfetto::query(engine, &trace, &[perfetto::Q_STAGE_SLICES]).unwrap();
    let mut by: BTreeMap<(i64, Stage), &Row> = BTreeMap::new();
    for row in &rows[0] {
        let stage = Stage::from_name(text(row, "name")).unwrap();
        by.insert((int(row, "frame_id").unwrap(), stage), row);
    }
    let controlled: Vec<i64> = by
        .keys()
        .filter(|(_, s)| *s == Stage::Control)
        .map(|(f, _)| *f)
        .collect();
    assert_eq!(stats["frames"].as_i64(), Some(controlled.len() as i64));
    assert!(stats["window"].as_i64().unwrap() >= controlled.len() as i64);
    for s in &Stage::ALL[..=Stage::Control.index()] {
        let col = |k: &str| -> Vec<i64> {
            controlled
                .iter()
                .filter_map(|f| by.get(&(*f, *s)).and_then(|row| int(row, k)))
                .collect()
        };
        let table = &stats["stages"][s.name()];
        assert_eq!(
            stats_of(&table["compute"]),
            summary(col("dur")),
            "{s} compute"
        );
        // Queueing and transport of every stage: online from the header chain, in the trace
        // from the merged per-process logs.
        assert_eq!(
            stats_of(&table["queue"]),
            summary(col("queue_ns")),
            "{s} queue"
        );
        assert_eq!(
            stats_of(&table["transport"]),
            summary(col("transport_ns")),
            "{s} transport"
        );
        if *s != Stage::Sensor {
            assert_eq!(stats_of(&table["queue"]).3, controlled.len() as i64, "{s}");
        }
    }
    let e2e: Vec<i64> = controlled
        .iter()
        .map(|f| {
            let c = by[&(*f, Stage::Control)];
            let sensor = by[&(*f, Stage::Sensor)];
            int(c, "ts").unwrap() + int(c, "dur").unwrap() - int(sensor, "ts").unwrap()
        })
        .collect();
    assert_eq!(stats_of(&stats["end_to_end"]), summary(e2e), "end to end");
    let _ = std::fs::remove_dir_all(&r.dir);
}

#[test]
fn top_once_shows_every_stage_beside_a_running_pipeline() {
    let r = rig("top");
    let mut l = Command::new(env!("CARGO_BIN_EXE_aligndrive"))
        .arg("run")
        .arg("--config")
        .arg(&r.cfg_path)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    // `--once` waits (bounded) for the process table and statistics over 8 frames.
    let out = Command::new(env!("CARGO_BIN_EXE_aligndrive"))
        .arg("top")
        .arg("--once")
        .arg("--config")
        .arg(&r.cfg_path)
        .arg("--wait-ms")
        .arg("60000")
        .arg("--min-frames")
        .arg("8")
        .output()
        .unwrap();
    signal(l.id(), libc::SIGTERM);
    let st = l.wait().unwrap();
    let screen = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "top failed: {out:?}");
    assert!(st.success(), "launcher: {st:?}");
    eprintln!("{screen}");
    assert!(!screen.contains("no statistics yet"), "{screen}");
    for s in Stage::ALL {
        let line = screen
            .lines()
            .find(|l| l.split_whitespace().next() == Some(s.name()))
            .unwrap_or_else(|| panic!("no {s} row:\n{screen}"));
        let cols: Vec<&str> = line.split_whitespace().collect();
        assert!(
            cols[1].parse::<u32>().is_ok_and(|p| p > 0),
            "{s} pid: {line}"
        );
        assert!(
            ["ready", "starting"].contains(&cols[2]),
            "{s} state: {line}"
        );
        if s != Stage::Vehicle {
            assert!(cols[6].parse::<f64>().is_ok(), "{s} compute p50: {line}");
        }
    }
    let perception = screen
        .lines()
        .find(|l| l.starts_with("perception"))
        .unwrap();
    assert!(perception.contains("sensor:up"), "{perception}");
    let _ = std::fs::remove_dir_all(&r.dir);
}
