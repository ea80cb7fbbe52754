//! Perception latency per module — backbone, FPN, each decoder layer (det + map + fusion), the
//! deformable aggregation total — in Rust and, in the same run, in the PyTorch reference on the
//! same inputs and weights.
//!
//! `cargo run --release -p aligndrive-model --example bench_perception -- --configs
//! config/default.toml,config/small.toml [--frames 3] [--warmup 1] [--threads 2] [--no-torch]`
//!
//! Per config: the graph is built from the seeded generator; when
//! `tests/reference/.venv/bin/python` exists the perception checkpoint is written to a scratch
//! directory and `tests/reference/bench_perception.py` is spawned (torch with `--threads`
//! threads), which generates `warmup + frames` consecutive synthetic frames (`make_inputs`),
//! writes them for Rust, times the same modules and reports JSON. Rust then runs the same frames
//! (rayon pool of `--threads` threads). Both report the median over `frames` frames after
//! `warmup` frames; the table puts them side by side.
//!
//! Rust times come from the graph's own tracing spans (`backbone`, `fpn` per camera, summed;
//! `decoder_layer{block}`; `deformable_aggregation`, the sampling kernel, summed over
//! det and map and all blocks — it is part of the decoder rows). `other` = total − backbone −
//! FPN − decoder layers per frame (instance-bank get/cache, anchor encoders, outputs).
//!
//! With torch, a second table per config puts the trunk and the FPN (all cameras as one batch on
//! torch's side) beside PyTorch fp32 and bf16 channels-last and ONNX Runtime fp32 (the script's
//! `--variants`), with GFLOP/s, the share of the fp32 peak (`--peak-gflops`) and ours/theirs; the
//! load average at start and end closes the output. Not a test: nothing is asserted.

mod bench;

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use aligndrive_config::Config;
use aligndrive_model::perception::{Perception, PerceptionInput};
use aligndrive_nn::WeightSource;
use bench::{Column, Samples, SpanTimer};

const SPANS: &[(&str, &str)] = &[
    ("backbone", "backbone"),
    ("fpn", "fpn"),
    ("decoder_layer", "decoder"),
    ("deformable_aggregation", "deformable"),
];

struct Opts {
    configs: Vec<PathBuf>,
    frames: usize,
    warmup: usize,
    threads: usize,
    torch: bool,
    peak: f64,
}

/// One frame's inputs.
struct Frame {
    images: Vec<f32>,
    projection: Vec<f32>,
    lidar2global: Vec<f32>,
    timestamp: f64,
}

/// Fallback inputs when torch is absent: seeded noise images, the official rig, a pose moving
/// 2 m per frame (timing only; the torch run supplies `make_inputs`' frames instead).
fn synthetic_frames(cfg: &Config, n: usize) -> Result<Vec<Frame>, String> {
    let m = &cfg.model;
    let mut s = 0x5eed_u64;
    let mut next = move || {
        s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = s;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32 * 4.0 - 2.0
    };
    // The official rig, projected to the network input's pixels.
    let native = aligndrive_camera::CameraRig::from_config(cfg)
        .map_err(|e| e.to_string())?
        .projections();
    let mut projection = vec![0.0f32; native.len()];
    aligndrive_camera::ImageTransform::from_config(&cfg.input)
        .apply(&native, &mut projection)
        .map_err(|e| e.to_string())?;
    Ok((0..n)
        .map(|k| {
            let images = (0..m.cameras * 3 * m.image_height * m.image_width)
                .map(|_| next())
                .collect();
            let mut l2g = vec![0.0f32; 16];
            for i in 0..4 {
                l2g[i * 5] = 1.0;
            }
            l2g[7] = 2.0 * k as f32;
            Frame {
                images,
                projection: projection.clone(),
                lidar2global: l2g,
                timestamp: 0.5 * k as f64,
            }
        })
        .collect())
}

fn read_frames(path: &Path, n: usize) -> Result<Vec<Frame>, String> {
    let t = aligndrive_testkit::read_safetensors(path)?;
    let get = |k: String| {
        t.get(&k)
            .ok_or_else(|| format!("{}: no `{k}`", path.display()))
    };
    (0..n)
        .map(|k| {
            Ok(Frame {
                images: get(format!("f{k}.images"))?.f32.clone(),
                projection: get(format!("f{k}.projection"))?.f32.clone(),
                lidar2global: get(format!("f{k}.lidar2global"))?.f32.clone(),
                timestamp: get(format!("f{k}.timestamp"))?.f64[0],
            })
        })
        .collect()
}

/// backbone + FPN + decoder layers of one frame (`other` = total − this).
fn other_parts(spans: &std::collections::BTreeMap<String, f64>) -> f64 {
    spans
        .iter()
        .filter(|(k, _)| matches!(k.as_str(), "backbone" | "fpn") || k.starts_with("decoder.b"))
        .map(|(_, v)| v)
        .sum()
}

fn bench_config(path: &Path, o: &Opts, keys: &mut Vec<(String, String)>) -> Result<Column, String> {
    let cfg = Config::from_file(path).map_err(|e| e.to_string())?;
    let m = &cfg.model;
    let src = WeightSource::generator(cfg.weights.seed);
    let mut model = Perception::load(&src.root(), m).map_err(|e| e.to_string())?;
    let report = src.finish(false).map_err(|e| e.to_string())?;
    let n = o.warmup + o.frames;
    let name = path
        .file_stem()
        .map_or("config".into(), |s| s.to_string_lossy().into_owned());
    eprintln!(
        "== {} (R{}, {} cams {}x{}, C={}, L={}, {} agents / {} map queries): {:.1} M params",
        path.display(),
        m.backbone_depth,
        m.cameras,
        m.image_width,
        m.image_height,
        m.embed_dims,
        m.decoder_layers,
        m.det_queries,
        m.map_queries,
        report.parameters as f64 / 1e6
    );
    let py = bench::torch_python().filter(|_| o.torch);
    let (torch, frames) = match py {
        Some(py) => {
            let dir = bench::scratch_dir(&name)?;
            let run = || -> Result<_, String> {
                let (med, json, inputs) = bench::TorchRun {
                    python: &py,
                    script: "bench_perception.py",
                    config: path,
                    weights: &src,
                    dir: &dir,
                    repeats: ("--frames", o.frames),
                    warmup: o.warmup,
                    threads: o.threads,
                    extra: &["--variants"],
                }
                .run()?;
                eprintln!(
                    "torch {} ({} threads) done",
                    json["torch"].as_str().unwrap_or("?"),
                    json["threads"]
                );
                Ok((med, json, read_frames(&inputs, n)?))
            };
            let r = run();
            let _ = std::fs::remove_dir_all(&dir);
            match r {
                Ok((med, json, frames)) => (Some((med, json)), frames),
                Err(e) => {
                    eprintln!("torch: skipped ({e})");
                    (None, synthetic_frames(&cfg, n)?)
                }
            }
        }
        None => {
            eprintln!("torch: skipped (no tests/reference/.venv/bin/python or --no-torch)");
            (None, synthetic_frames(&cfg, n)?)
        }
    };
    let layout = model.layout().clone();
    let mut buf = vec![0.0f32; layout.total_len()];
    let mut samples = Samples::default();
    for (k, f) in frames.iter().enumerate() {
        let input = PerceptionInput {
            images: &f.images,
            projection: &f.projection,
            lidar2global: &f.lidar2global,
            timestamp: f.timestamp,
        };
        let mut out = layout.split(&mut buf).map_err(|e| e.to_string())?;
        bench::take();
        let t0 = Instant::now();
        model.forward(&input, &mut out).map_err(|e| e.to_string())?;
        let total = t0.elapsed().as_secs_f64() * 1e3;
        let spans = bench::take();
        eprintln!("rust frame {k}: {total:.1} ms");
        if k < o.warmup {
            continue;
        }
        for (key, v) in &spans {
            samples.push(key, *v);
        }
        samples.push("total", total);
        samples.push("other", total - other_parts(&spans));
    }
    let rust = samples.medians();
    for b in 0..m.decoder_layers {
        let key = format!("decoder.b{b}");
        if !keys.iter().any(|(k, _)| *k == key) {
            keys.push((key, format!("decoder layer {b}")));
        }
    }
    let (torch, json) = match torch {
        Some((med, json)) => (Some(med), Some(json)),
        None => (None, None),
    };
    let batch = m.cameras;
    let col = Column { name, rust, torch };
    if let Some(j) = &json {
        print_variants(&col, j, batch, o.peak);
    }
    Ok(col)
}

/// The trunk + FPN table of one configuration: ours fp32 beside torch fp32 (eager, NCHW), torch
/// fp32 and bf16 channels-last and ONNX Runtime fp32 from the script's `--variants` run, with
/// GFLOP/s (the convs' FLOPs as the script counted them) and the share of the fp32 peak.
fn print_variants(col: &Column, j: &serde_json::Value, batch: usize, peak: f64) {
    let flops = |k: &str| j["flops"][k].as_f64();
    let (Some(fb), Some(ff)) = (flops("backbone"), flops("fpn")) else {
        eprintln!("variants: the torch JSON has no `flops` (an old bench_perception.py?)");
        return;
    };
    let mut rows: Vec<(String, Option<(f64, f64)>)> = Vec::new();
    let pair =
        |m: &std::collections::BTreeMap<String, f64>| Some((*m.get("backbone")?, *m.get("fpn")?));
    rows.push(("ours fp32".into(), pair(&col.rust)));
    rows.push((
        "PyTorch fp32 (NCHW, eager)".into(),
        col.torch.as_ref().and_then(pair),
    ));
    for (key, label) in [
        ("torch_fp32_cl", "PyTorch fp32 channels-last"),
        ("torch_bf16_cl", "PyTorch bf16 channels-last"),
        ("ort_fp32", "ONNX Runtime fp32"),
    ] {
        let v = &j["variants"][key];
        let r = v["backbone"].as_f64().zip(v["fpn"].as_f64());
        if r.is_none() {
            let why = j["skipped"][key].as_str().unwrap_or("not run");
            eprintln!("variants: {label}: skipped ({why})");
        }
        rows.push((label.into(), r));
    }
    let ours = rows[0].1.map(|(b, f)| b + f);
    println!(
        "\nTrunk + FPN of `{}` at batch {batch}, median ms ({:.1} + {:.1} GFLOP; % of a {peak:.0} \
         GFLOP/s fp32 peak):\n",
        col.name,
        fb / 1e9,
        ff / 1e9
    );
    let mut t = aligndrive_table::TextTable::markdown([
        "implementation",
        "trunk ms",
        "FPN ms",
        "trunk+FPN ms",
        "GFLOP/s",
        "% of peak",
        "ours/this",
    ])
    .right_from(1);
    for (label, r) in rows {
        match r {
            Some((b, f)) => {
                let gflops = (fb + ff) / ((b + f) * 1e-3) / 1e9;
                let ratio = ours.map_or("—".into(), |o| format!("{:.2}", o / (b + f)));
                t.row([
                    label,
                    format!("{b:.1}"),
                    format!("{f:.1}"),
                    format!("{:.1}", b + f),
                    format!("{gflops:.1}"),
                    format!("{:.1}%", 100.0 * gflops / peak),
                    ratio,
                ]);
            }
            None => {
                t.row([
                    label,
                    "—".into(),
                    "—".into(),
                    "—".into(),
                    "—".into(),
                    "—".into(),
                    "—".into(),
                ]);
            }
        }
    }
    print!("{t}");
}

impl From<bench::BenchArgs> for Opts {
    fn from(a: bench::BenchArgs) -> Self {
        Self {
            configs: a.configs,
            frames: a.repeats.unwrap_or(3).max(1),
            warmup: a.warmup.unwrap_or(1),
            threads: a.threads.max(1),
            torch: !a.no_torch,
            peak: a.peak_gflops,
        }
    }
}

fn main() -> ExitCode {
    let o = Opts::from(bench::BenchArgs::init());
    bench::install(SpanTimer {
        spans: SPANS,
        index_field: "block",
    });
    let mut keys: Vec<(String, String)> = vec![
        ("backbone".into(), "backbone (all cameras)".into()),
        ("fpn".into(), "FPN".into()),
    ];
    let load_start = bench::load_average();
    let mut cols = Vec::new();
    for c in &o.configs {
        match bench_config(c, &o, &mut keys) {
            Ok(col) => cols.push(col),
            Err(e) => {
                eprintln!("error: {}: {e}", c.display());
                return ExitCode::FAILURE;
            }
        }
    }
    keys.push(("other".into(), "other (banks, encoders, outputs)".into()));
    keys.push(("total".into(), "**total**".into()));
    keys.push((
        "deformable".into(),
        "deformable aggregation total (within the layers)".into(),
    ));
    let machine = format!(
        "{} threads Rust (rayon) / torch, {} logical CPUs",
        o.threads,
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    bench::print_table(
        &format!(
            "Perception latency, median of {} frames after {} warm-up ({machine}):",
            o.frames, o.warmup
        ),
        &keys,
        &cols,
    );
    println!(
        "\nload average (1/5/15 min): {load_start} at start, {} at end",
        bench::load_average()
    );
    ExitCode::SUCCESS
}
