//! The Python client (`tools/python/aligndrive_client`, issue 15 point 5) against the tiny
//! pipeline: it subscribes to the plan and the command through iceoryx2's own Python bindings
//! while `aligndrive run` drives, decodes them from `aligndrive contracts`' document, and what
//! it read must be what the launcher printed for the same frames (selection, light, command);
//! contracts that disagree with the running pipeline (a layout, the identity, the header's
//! type name) are refused. A recording decoded by the package equals the Rust reader's values
//! bit for bit.
//!
//! Runs the reference venv's Python (`ALIGNDRIVE_REF_VENV` or `tests/reference/.venv`;
//! `.ci/run` installs `iceoryx2==0.10.0`, `numpy` and `mcap` into it). Without the venv or a
//! package the test fails, saying so.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::mpsc;

use aligndrive_contracts::messages::{ControlCommand, ControlMode};
use aligndrive_contracts::{TensorLayout, Topic};
use aligndrive_record::Recording;
use aligndrive_runtime::drive::FrameLight;
use aligndrive_runtime::traffic_light::LightState;
use aligndrive_testkit::pipeline::Launched;
use aligndrive_testkit::pipeline::describe_output;
use aligndrive_testkit::rig::{TinyRig, tiny_rig};
use serde_json::Value;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn aligndrive(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_aligndrive"))
        .args(args)
        .output()
        .expect("aligndrive runs")
}

/// The reference venv's Python with `aligndrive_client` importable; fails loudly when the
/// venv or one of the packages is missing.
fn python() -> Command {
    let venv = std::env::var_os("ALIGNDRIVE_REF_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join("tests/reference/.venv"));
    let py = venv.join("bin/python");
    let probe = Command::new(&py)
        .args([
            "-c",
            "import importlib.metadata as m, iceoryx2, numpy, mcap; \
             assert m.version('iceoryx2') == '0.10.0', m.version('iceoryx2')",
        ])
        .output();
    match probe {
        Ok(o) if o.status.success() => {}
        other => panic!(
            "CANNOT RUN the Python client test: {} lacks iceoryx2 0.10.0 (the crate's version), \
             numpy or mcap ({other:?}); install them with `{} -m pip install iceoryx2==0.10.0 \
             numpy mcap==1.6.0` (.ci/run does)",
            py.display(),
            py.display()
        ),
    }
    let mut c = Command::new(py);
    c.env("PYTHONPATH", root().join("tools/python"));
    c
}

fn rig(name: &str) -> TinyRig {
    // 2 Hz and budgets, deadlines and ages of 2.4 s: valid plans on a loaded 2-core machine
    // (as services/tests/record.rs); this test is about what the client reads, not latency.
    let mut o = vec![("runtime.frame_hz", "2.0")];
    let keys: Vec<String> = ["sensor", "perception", "drive_path", "longitudinal"]
        .iter()
        .flat_map(|s| {
            ["budget_ms", "deadline_ms", "max_age_ms"]
                .iter()
                .filter(move |k| !(*s == "sensor" && **k == "budget_ms"))
                .map(move |k| format!("runtime.stages.{s}.{k}"))
        })
        .collect();
    o.extend(keys.iter().map(|k| (k.as_str(), "2400")));
    tiny_rig(name, &o).expect("test configuration")
}

/// `aligndrive contracts --config CFG --out FILE`, read back.
fn contract(r: &TinyRig) -> (PathBuf, Value) {
    let file = r.dir.join("contract.json");
    let o = aligndrive(&[
        "contracts",
        "--config",
        &r.cfg_path.display().to_string(),
        "--out",
        &file.display().to_string(),
    ]);
    assert!(o.status.success(), "{}", describe_output(&o));
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    (file, doc)
}

/// A copy of the contract document with `edit` applied.
fn tampered(r: &TinyRig, doc: &Value, name: &str, edit: impl FnOnce(&mut Value)) -> PathBuf {
    let mut d = doc.clone();
    edit(&mut d);
    let p = r.dir.join(format!("{name}.json"));
    std::fs::write(&p, d.to_string()).unwrap();
    p
}

/// `tools/python/examples/read_plan.py` on a contract file.
fn read_plans(contract: &Path, plans: usize) -> Output {
    python()
        .arg(root().join("tools/python/examples/read_plan.py"))
        .arg("--contract")
        .arg(contract)
        .args(["--plans", &plans.to_string(), "--timeout", "60", "--json"])
        .output()
        .expect("python runs")
}

/// Starts `aligndrive run` with its stdout lines sent to a channel.
fn start_run(r: &TinyRig, frames: u64) -> (Launched, mpsc::Receiver<String>) {
    let mut child = Launched(
        Command::new(env!("CARGO_BIN_EXE_aligndrive"))
            .args(["run", "--config", &r.cfg_path.display().to_string()])
            .args(["--frames", &frames.to_string()])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("aligndrive run starts"),
    );
    let (tx, rx) = mpsc::channel();
    let out = child.stdout.take().unwrap();
    std::thread::spawn(move || {
        for l in BufReader::new(out).lines().map_while(Result::ok) {
            let _ = tx.send(l);
        }
    });
    (child, rx)
}

/// The progress line of `frame` (`frame     7/30  t ...`).
fn progress_line(lines: &[String], frame: u64) -> Option<&String> {
    lines.iter().find(|l| {
        l.strip_prefix("frame ")
            .and_then(|r| r.trim_start().split('/').next())
            .and_then(|n| n.parse::<u64>().ok())
            == Some(frame)
    })
}

/// The token after `key` in a progress line (`steer +0.01` -> `+0.01`).
fn after<'a>(line: &'a str, key: &str) -> &'a str {
    let mut it = line.split_whitespace();
    it.by_ref().find(|t| *t == key);
    it.next()
        .unwrap_or_else(|| panic!("no `{key}` in {line:?}"))
}

fn f32_of(v: &Value) -> f32 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}")) as f32
}

#[test]
fn python_reads_plans_and_commands_of_a_running_pipeline_as_the_launcher_prints_them() {
    let r = rig("py");
    let (contract_file, doc) = contract(&r);
    // The text form names every data topic's service and the Rust header type.
    let o = aligndrive(&["contracts", "--config", &r.cfg_path.display().to_string()]);
    assert!(o.status.success(), "{}", describe_output(&o));
    let listing = String::from_utf8_lossy(&o.stdout);
    for t in Topic::DATA {
        assert!(
            listing.contains(&t.service_name(&r.cfg.runtime.service_prefix)),
            "{listing}"
        );
    }
    assert!(listing.contains("aligndrive::FrameHeader::v"), "{listing}");

    let (mut run, lines) = start_run(&r, 30);
    let py = read_plans(&contract_file, 4);
    // Contracts that disagree with the running pipeline, while it still runs: a tensor's
    // shape, the pipeline identity, the header's iceoryx2 type name.
    let bad_shape = tampered(&r, &doc, "shape", |d| {
        let t = &mut d["topics"]["longitudinal/plan"]["payload"]["tensors"];
        let w = t
            .as_array_mut()
            .unwrap()
            .iter_mut()
            .find(|t| t["name"] == "waypoints")
            .unwrap();
        w["shape"][0] = Value::from(w["shape"][0].as_u64().unwrap() + 1);
    });
    let shape = read_plans(&bad_shape, 1);
    let foreign = tampered(&r, &doc, "identity", |d| {
        d["identity"]["weights_hash"] = Value::from("0x0000000000000001");
    });
    let identity = read_plans(&foreign, 1);
    let renamed = tampered(&r, &doc, "typename", |d| {
        d["topics"]["longitudinal/plan"]["ipc"]["user_header_type"]["type_name"] =
            Value::from("aligndrive::FrameHeader::v0");
    });
    let type_name = read_plans(&renamed, 1);
    let status = run.wait().unwrap();
    let stdout: Vec<String> = lines.try_iter().collect();
    let mut err = String::new();
    std::io::Read::read_to_string(&mut run.stderr.take().unwrap(), &mut err).unwrap();
    r.cleanup();
    assert!(
        status.success(),
        "aligndrive run: {status}\n{}\n{err}",
        stdout.join("\n")
    );
    assert!(
        py.status.success(),
        "read_plan.py: {}",
        describe_output(&py)
    );

    let layout = TensorLayout::plan(&r.cfg).unwrap();
    let records: Vec<Value> = String::from_utf8_lossy(&py.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    assert_eq!(records.len(), 4, "{}", describe_output(&py));
    let mut last = None;
    for p in &records {
        let frame = p["frame_id"].as_u64().unwrap();
        assert!(
            last.is_none_or(|l| frame > l),
            "frames out of order: {records:?}"
        );
        last = Some(frame);
        assert_eq!(
            p["layout_id"],
            Value::from(format!("{:#018x}", layout.id()))
        );
        // Every tensor of the Rust layout, with its shape, all finite.
        let shapes = p["shapes"].as_object().unwrap();
        assert_eq!(shapes.len(), layout.specs().len());
        for s in layout.specs() {
            let got: Vec<usize> = shapes[s.name]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_u64().unwrap() as usize)
                .collect();
            assert_eq!(got, s.dims(), "{}", s.name);
            assert_eq!(
                p["finite"][s.name],
                Value::Bool(true),
                "{} frame {frame}",
                s.name
            );
        }
        let c = &p["command"];
        assert_eq!(c["plan_frame_id"].as_u64(), Some(frame));
        assert_eq!(c["sensor_time_ns"], p["sensor_time_ns"]);
        // What the launcher printed for this frame, from its own Rust decoding.
        let line = progress_line(&stdout, frame)
            .unwrap_or_else(|| panic!("no progress line of frame {frame}:\n{}", stdout.join("\n")));
        let sel = format!(
            "{}/{}",
            f32_of(&p["mode"]) as u32,
            f32_of(&p["candidate"]) as u32
        );
        assert_eq!(after(line, "path/cand"), sel, "{line}");
        let mode = ControlMode::from_code(c["mode"].as_u64().unwrap() as u32).unwrap();
        assert!(
            line.contains(&format!(" {:<14} steer", mode.name())),
            "{line}"
        );
        // The launcher's formatting of the f32 values Python decoded.
        let x = |k: &str| f32_of(&c[k]);
        assert_eq!(
            after(line, "steer"),
            format!("{:+.2}", x("steer")),
            "{line}"
        );
        assert_eq!(
            after(line, "thr"),
            format!("{:.2}", x("throttle")),
            "{line}"
        );
        assert_eq!(after(line, "brk"), format!("{:.2}", x("brake")), "{line}");
        assert_eq!(after(line, "acc"), format!("{:+.2}", x("accel")), "{line}");
        let state = |x: f32| LightState::from_code(x as u8).unwrap();
        let light = FrameLight {
            truth: state(f32_of(&p["scene_light"][0])),
            distance_m: f32_of(&p["scene_light"][1]),
            perceived: state(f32_of(&p["light_state"])),
        };
        assert!(line.ends_with(&light.to_string()), "{line} / {light}");
    }
    let refused = |o: &Output, what: &str, want: &str| {
        assert!(
            !o.status.success(),
            "{what} accepted: {}",
            describe_output(o)
        );
        assert!(
            String::from_utf8_lossy(&o.stderr).contains(want),
            "{what}: {}",
            describe_output(o)
        );
    };
    refused(&shape, "a changed tensor shape", "declared tensor");
    refused(
        &identity,
        "another pipeline's identity",
        "sent by another pipeline",
    );
    refused(&type_name, "another header type name", "IncompatibleTypes");
}

#[test]
fn python_decodes_a_recording_bit_for_bit_as_the_rust_reader() {
    let r = rig("pyrec");
    let (contract_file, _) = contract(&r);
    let mcap = r.dir.join("run.mcap");
    let o = aligndrive(&[
        "run",
        "--config",
        &r.cfg_path.display().to_string(),
        "--frames",
        "4",
        "--record",
        &mcap.display().to_string(),
    ]);
    assert!(o.status.success(), "{}", describe_output(&o));
    let py = python()
        .arg(root().join("tools/python/examples/dump_recording.py"))
        .arg(&mcap)
        .arg("--contract")
        .arg(&contract_file)
        .args([
            "--topic",
            "longitudinal/plan",
            "--topic",
            "drive_path/paths",
        ])
        .args(["--topic", "control/command"])
        .output()
        .unwrap();
    assert!(
        py.status.success(),
        "dump_recording.py: {}",
        describe_output(&py)
    );
    let dumped: Vec<Value> = String::from_utf8_lossy(&py.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let rec = Recording::open(&mcap).unwrap();
    let msgs: Vec<_> = rec
        .messages()
        .unwrap()
        .into_iter()
        .filter(|m| matches!(m.topic, Topic::Plan | Topic::Paths | Topic::Command))
        .collect();
    r.cleanup();
    assert_eq!(
        dumped.len(),
        msgs.len(),
        "one decoded message per recorded one"
    );
    let mut compared = [0usize; 3];
    for (d, m) in dumped.iter().zip(&msgs) {
        assert_eq!(d["topic"], Value::from(m.topic.key()));
        let h = &d["header"];
        assert_eq!(h["frame_id"].as_u64(), Some(m.header.frame_id));
        assert_eq!(h["sensor_time_ns"].as_u64(), Some(m.header.sensor_time_ns));
        assert_eq!(
            h["publish_time_ns"].as_u64(),
            Some(m.header.publish_time_ns)
        );
        assert_eq!(h["validity"].as_u64(), Some(u64::from(m.header.validity)));
        assert_eq!(h["layout_id"].as_u64(), Some(m.header.layout_id));
        let v = &d["values"];
        match m.topic.layout(&r.cfg) {
            Some(l) => {
                let l = l.unwrap();
                let words = m.words();
                for s in l.specs() {
                    let want = l.tensor(&words, s.name).unwrap();
                    let mut got = Vec::new();
                    flatten(&v[s.name], &mut got);
                    assert_eq!(got.len(), want.len(), "{} {}", m.topic.key(), s.name);
                    for (g, w) in got.iter().zip(want) {
                        assert_eq!(g.to_bits(), w.to_bits(), "{} {}", m.topic.key(), s.name);
                    }
                }
                compared[usize::from(m.topic == Topic::Plan)] += 1;
            }
            None => {
                let c: ControlCommand = m.fixed().unwrap();
                for (name, x) in [
                    ("steer", c.steer),
                    ("throttle", c.throttle),
                    ("brake", c.brake),
                    ("accel", c.accel),
                    ("target_speed", c.target_speed),
                ] {
                    assert_eq!(f32_of(&v[name]).to_bits(), x.to_bits(), "command {name}");
                }
                assert_eq!(v["plan_frame_id"].as_u64(), Some(c.plan_frame_id));
                assert_eq!(v["mode"].as_u64(), Some(u64::from(c.mode)));
                let veh: Vec<f32> = v["vehicle"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(f32_of)
                    .collect();
                assert_eq!(veh, c.vehicle);
                compared[2] += 1;
            }
        }
    }
    assert!(
        compared.iter().all(|n| *n > 0),
        "paths, plans and commands compared: {compared:?}"
    );
}

/// The numbers of a nested JSON list, in row-major order, as `f32`.
fn flatten(v: &Value, out: &mut Vec<f32>) {
    match v {
        Value::Array(a) => a.iter().for_each(|x| flatten(x, out)),
        x => out.push(f32_of(x)),
    }
}
