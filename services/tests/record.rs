//! Record, replay and look (issue 15): `aligndrive run --record` on the tiny pipeline, the
//! recording read back, every replayable stage replayed against it (identical), a changed
//! weight caught by the replay, and a throttled writer that drops recorded samples (counted)
//! while the pipeline runs every frame.

use std::path::Path;
use std::process::{Command, Output};

use aligndrive_contracts::Topic;
use aligndrive_record::Recording;
use aligndrive_testkit::pipeline::describe_output;
use aligndrive_testkit::rig::{TinyRig, tiny_rig};

fn aligndrive(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_aligndrive"))
        .args(args)
        .output()
        .expect("aligndrive runs")
}

fn rig(name: &str, overrides: &[(&str, &str)]) -> TinyRig {
    // A fifth of the tiny camera rate and budgets, deadlines and ages up to the plan horizon:
    // valid plans (so that control steps its controller) on a shared, loaded 2-core machine.
    // These tests are about what is recorded, not about latency.
    let mut o = vec![
        ("runtime.frame_hz", "1.0"),
        ("runtime.stages.sensor.max_age_ms", "2400"),
        ("runtime.stages.sensor.deadline_ms", "2400"),
        ("runtime.stages.perception.budget_ms", "2400"),
        ("runtime.stages.perception.deadline_ms", "2400"),
        ("runtime.stages.perception.max_age_ms", "2400"),
        ("runtime.stages.drive_path.budget_ms", "2400"),
        ("runtime.stages.drive_path.deadline_ms", "2400"),
        ("runtime.stages.drive_path.max_age_ms", "2400"),
        ("runtime.stages.longitudinal.budget_ms", "2400"),
        ("runtime.stages.longitudinal.deadline_ms", "2400"),
        ("runtime.stages.longitudinal.max_age_ms", "2400"),
        // As in tests/pipeline.rs: generated weights see confident agents on the ego, keep the
        // collision rules out so that the vehicle drives and the controller steps.
        ("selection.agent_min_confidence", "1.0"),
    ];
    o.extend_from_slice(overrides);
    tiny_rig(name, &o).expect("test configuration")
}

fn run_recorded(r: &TinyRig, frames: u64, mcap: &Path, extra: &[&str]) -> Output {
    let cfg = r.cfg_path.display().to_string();
    let out = mcap.display().to_string();
    let n = frames.to_string();
    let mut args = vec!["run", "--config", &cfg, "--frames", &n, "--record", &out];
    args.extend_from_slice(extra);
    aligndrive(&args)
}

/// The generated weights with one value of `prefix`'s first tensor changed.
fn perturbed_weights(r: &TinyRig, prefix: &str, name: &str) -> std::path::PathBuf {
    let file = r.dir.join(format!("{name}.safetensors"));
    let cfg = r.cfg_path.display().to_string();
    let o = aligndrive(&[
        "gen-weights",
        "--config",
        &cfg,
        "--out",
        &file.display().to_string(),
    ]);
    assert!(o.status.success(), "{}", describe_output(&o));
    let bytes = std::fs::read(&file).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut names: Vec<String> = st.names().into_iter().map(String::from).collect();
    names.sort();
    let target = names
        .iter()
        .find(|n| n.starts_with(prefix) && n.ends_with(".weight"))
        .unwrap_or_else(|| panic!("no {prefix}*.weight tensor"))
        .clone();
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = names
        .iter()
        .map(|n| {
            let t = st.tensor(n).unwrap();
            (n.clone(), t.shape().to_vec(), t.data().to_vec())
        })
        .collect();
    for (n, _, data) in owned.iter_mut() {
        if *n == target {
            let v = f32::from_le_bytes(data[..4].try_into().unwrap());
            data[..4].copy_from_slice(&(v + 0.5).to_le_bytes());
        }
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = owned
        .iter()
        .map(|(n, s, d)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), d)
                    .unwrap(),
            )
        })
        .collect();
    safetensors::serialize_to_file(views, None, &file).unwrap();
    let cfg_path = r.dir.join(format!("{name}.toml"));
    let mut doc: toml::Table = std::fs::read_to_string(&r.cfg_path)
        .unwrap()
        .parse()
        .unwrap();
    doc["weights"].as_table_mut().unwrap().insert(
        "path".into(),
        toml::Value::String(file.display().to_string()),
    );
    std::fs::write(&cfg_path, doc.to_string()).unwrap();
    cfg_path
}

/// Opens the recording with the PyPI `mcap` reader (`tests/reference/check_mcap.py`) in the
/// reference venv (`ALIGNDRIVE_REF_VENV` or `tests/reference/.venv`; `.ci/run` installs
/// `mcap` into it). Without the venv or the package the test fails, saying so.
fn python_check(mcap: &Path) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let venv = std::env::var_os("ALIGNDRIVE_REF_VENV")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| root.join("tests/reference/.venv"));
    let py = venv.join("bin/python");
    let probe = Command::new(&py)
        .args(["-c", "import mcap, numpy"])
        .output();
    match probe {
        Ok(o) if o.status.success() => {}
        other => panic!(
            "CANNOT RUN the Python MCAP check: {} lacks the PyPI `mcap` reader or numpy ({other:?}); \
             install it with `{} -m pip install mcap==1.6.0 numpy` (.ci/run does)",
            py.display(),
            py.display()
        ),
    }
    let o = Command::new(&py)
        .arg(root.join("tests/reference/check_mcap.py"))
        .arg(mcap)
        .arg("--expect-features")
        .output()
        .unwrap();
    assert!(o.status.success(), "check_mcap.py: {}", describe_output(&o));
    println!("{}", String::from_utf8_lossy(&o.stdout));
}

#[test]
fn a_recorded_run_replays_identically_and_a_changed_weight_is_caught() {
    let r = rig("rec", &[]);
    let mcap = r.dir.join("run.mcap");
    let o = run_recorded(&r, 10, &mcap, &["--record-features"]);
    assert!(o.status.success(), "{}", describe_output(&o));
    let rec = Recording::open(&mcap).unwrap();
    let (counts, part, complete) = rec.counts().unwrap();
    assert_eq!((part, complete), (0, true));
    for t in Topic::DATA {
        let c = &counts[t.key()];
        assert!(c["written"] > 0, "{}: nothing written: {c:?}", t.key());
        assert_eq!(c["written"], c["received"], "{}: {c:?}", t.key());
        assert_eq!(
            c["dropped_queue"] + c["dropped_limit"],
            0,
            "{}: {c:?}",
            t.key()
        );
    }
    let msgs = rec.messages().unwrap();
    let plans = msgs.iter().filter(|m| m.topic == Topic::Plan).count();
    assert_eq!(plans as u64, counts["longitudinal/plan"]["written"]);
    // Header stamps are the log time; the header and layout come back intact.
    for m in msgs.iter().filter(|m| m.topic == Topic::Plan) {
        assert_eq!(m.log_time, m.header.publish_time_ns);
        aligndrive_contracts::TensorLayout::plan(&r.cfg)
            .unwrap()
            .check(&m.header, m.payload.len() / 4)
            .unwrap();
    }
    // The header says whether the stage learnt from the frame: every tensor stage's valid
    // output was learnt from, an output not computed was not; the sensor has no temporal
    // memory.
    for m in &msgs {
        match m.topic {
            Topic::Features | Topic::Paths | Topic::Plan => {
                if m.header.validity == 0 {
                    assert_eq!(
                        m.header.learn,
                        1,
                        "{} frame {}",
                        m.topic.key(),
                        m.header.frame_id
                    );
                }
                if m.header.validity & aligndrive_contracts::Validity::NOT_COMPUTED != 0 {
                    assert_eq!(
                        m.header.learn,
                        0,
                        "{} frame {}",
                        m.topic.key(),
                        m.header.frame_id
                    );
                }
            }
            Topic::Frame => assert_eq!(m.header.learn, 0),
            _ => {}
        }
    }
    assert!(
        msgs.iter()
            .any(|m| m.topic == Topic::Plan && m.header.learned())
    );
    // The frame scene and the Foxglove scene: one per plan.
    assert_eq!(counts["frame_scene"]["written"], plans as u64, "{counts:?}");
    assert_eq!(counts["scene"]["written"], plans as u64, "{counts:?}");
    python_check(&mcap);
    let input = mcap.display().to_string();
    // The picture of a planned frame, as SVG and as PNG.
    let first_plan = msgs
        .iter()
        .find(|m| m.topic == Topic::Plan)
        .unwrap()
        .header
        .frame_id;
    let svg = r.dir.join("bev.svg");
    let png = r.dir.join("bev.png");
    let frame = first_plan.to_string();
    let o = aligndrive(&[
        "view",
        "--input",
        &input,
        "--frame",
        &frame,
        "--out",
        &svg.display().to_string(),
    ]);
    assert!(o.status.success(), "{}", describe_output(&o));
    let doc = std::fs::read_to_string(&svg).unwrap();
    assert!(
        doc.starts_with("<svg") && doc.contains("selected") && doc.contains("command:"),
        "{doc}"
    );
    let o = aligndrive(&[
        "view",
        "--input",
        &input,
        "--out",
        &png.display().to_string(),
        "--png",
    ]);
    assert!(o.status.success(), "{}", describe_output(&o));
    assert_eq!(&std::fs::read(&png).unwrap()[..4], b"\x89PNG");
    let o = aligndrive(&[
        "view",
        "--input",
        &input,
        "--frame",
        "100000",
        "--out",
        &svg.display().to_string(),
    ]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("planned frames"),
        "{}",
        describe_output(&o)
    );
    for stage in ["drive_path", "longitudinal", "control"] {
        let o = aligndrive(&["replay", "--input", &input, "--stage", stage]);
        assert!(
            o.status.success(),
            "replay {stage}: {}",
            describe_output(&o)
        );
        assert!(
            String::from_utf8_lossy(&o.stdout).contains("identical within tolerance"),
            "{}",
            describe_output(&o)
        );
    }
    // One changed weight of a head: its replay differs and fails.
    for (stage, prefix) in [
        ("drive_path", "head.motion_plan_head."),
        ("longitudinal", "head.longitudinal_head."),
    ] {
        let cfg = perturbed_weights(&r, prefix, stage);
        let o = aligndrive(&[
            "replay",
            "--input",
            &input,
            "--stage",
            stage,
            "--config",
            &cfg.display().to_string(),
        ]);
        assert!(
            !o.status.success(),
            "a changed {prefix} weight went unnoticed: {}",
            describe_output(&o)
        );
        assert!(
            String::from_utf8_lossy(&o.stdout).contains("DIFFERS"),
            "{}",
            describe_output(&o)
        );
    }
    r.cleanup();
}

#[test]
fn a_slow_disk_drops_recorded_samples_and_the_pipeline_runs_every_frame() {
    let r = rig("slow", &[]);
    let mcap = r.dir.join("slow.mcap");
    let frames = 10u64;
    // 200 kB/s and a queue of two frames: a tiny frame (6 x 160x180 BGR, ~520 kB) takes
    // 2.6 s to write and comes every second, so the recorder must drop some.
    let o = run_recorded(
        &r,
        frames,
        &mcap,
        &["--write-rate", "200000", "--queue-bytes", "1100000"],
    );
    assert!(o.status.success(), "{}", describe_output(&o));
    let rec = Recording::open(&mcap).unwrap();
    let (counts, _, complete) = rec.counts().unwrap();
    assert!(complete);
    let frame = &counts["sensor/frame"];
    assert!(frame["dropped_queue"] > 0, "nothing dropped: {frame:?}");
    assert!(frame["written"] > 0, "nothing written: {frame:?}");
    assert_eq!(frame["received"], frame["written"] + frame["dropped_queue"]);
    // The pipeline did not wait for the recorder: every frame was planned (one progress line
    // per planned frame), and the recorder received every frame the sensor sent.
    assert_eq!(frame["received"], frames, "{frame:?}");
    let stdout = String::from_utf8_lossy(&o.stdout);
    let planned = stdout.lines().filter(|l| l.starts_with("frame ")).count() as u64;
    assert_eq!(planned, frames, "{}", describe_output(&o));
    r.cleanup();
}

#[test]
fn the_size_limit_rotates_into_parts_below_the_limit() {
    let r = rig("rot", &[]);
    let mcap = r.dir.join("rot.mcap");
    let limit = 2_000_000u64;
    let o = run_recorded(&r, 12, &mcap, &["--max-bytes", &limit.to_string()]);
    assert!(o.status.success(), "{}", describe_output(&o));
    let mut parts = vec![mcap.clone()];
    for k in 1.. {
        let p = aligndrive_record::writer::part_path(&mcap, k);
        if !p.exists() {
            break;
        }
        parts.push(p);
    }
    assert!(parts.len() >= 2, "no rotation: {}", describe_output(&o));
    let mut written = 0;
    for (k, p) in parts.iter().enumerate() {
        let size = std::fs::metadata(p).unwrap().len();
        assert!(size <= limit, "{} holds {size} bytes", p.display());
        let rec = Recording::open(p).unwrap();
        let (_, part, _) = rec.counts().unwrap();
        assert_eq!(part, k);
        written += rec.messages().unwrap().len();
    }
    let rec = Recording::open(parts.last().unwrap()).unwrap();
    let (counts, _, _) = rec.counts().unwrap();
    let total: u64 = Topic::DATA
        .iter()
        .filter_map(|t| counts.get(t.key()))
        .map(|c| c["written"])
        .sum();
    assert_eq!(written as u64, total);
    // A later part cannot be replayed on its own.
    let o = aligndrive(&[
        "replay",
        "--input",
        &parts[1].display().to_string(),
        "--stage",
        "control",
    ]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("rotated recording"),
        "{}",
        describe_output(&o)
    );
    r.cleanup();
}
