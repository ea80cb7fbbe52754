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
//! torch's side; ours fp32 and, where the CPU has a bf16 kernel, ours bf16 — the same graph built
//! with `model.precision = "bf16"`, run on the same frames after the fp32 one) beside PyTorch
//! fp32 and bf16 channels-last and ONNX Runtime fp32 (the script's
//! `--variants`), with GFLOP/s, the share of the fp32 peak (`--peak-gflops`) and ours/theirs; the
//! load average at start and end closes the output. Not a test: nothing is asserted.

mod bench;

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use aligndrive_config::{Config, Precision};
use aligndrive_model::perception::Perception;
use aligndrive_nn::WeightSource;
use aligndrive_testkit::precision::{Frame, fixture_frames, synthetic_frames};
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
                let mut frames = fixture_frames(&inputs)?;
                if frames.len() < n {
                    return Err(format!("torch wrote {} frames, {n} needed", frames.len()));
                }
                frames.truncate(n);
                Ok((med, json, frames))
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
    let rust = time_frames(&mut model, &frames, o.warmup, "rust")?;
    // The same frames through the graph built with `model.precision = "bf16"` (trunk + FPN).
    let bf16 = if aligndrive_nn::precision::resolve(aligndrive_nn::Precision::Bf16)
        == aligndrive_nn::Precision::Bf16
    {
        let mut bcfg = m.clone();
        bcfg.precision = Precision::Bf16;
        let bsrc = WeightSource::generator(cfg.weights.seed);
        let mut bmodel = Perception::load(&bsrc.root(), &bcfg).map_err(|e| e.to_string())?;
        bsrc.finish(false).map_err(|e| e.to_string())?;
        Some(time_frames(&mut bmodel, &frames, o.warmup, "rust bf16")?)
    } else {
        eprintln!("ours bf16: skipped (no bf16 kernel on this CPU)");
        None
    };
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
    let col = Column {
        name,
        rust,
        torch,
        ratio: None,
    };
    if let Some(j) = &json {
        print_variants(&col, bf16.as_ref(), j, batch, o.peak);
    }
    Ok(col)
}

/// Median spans (ms) of `frames` through `model` after `warmup` frames (`label` in the log).
fn time_frames(
    model: &mut Perception,
    frames: &[Frame],
    warmup: usize,
    label: &str,
) -> Result<std::collections::BTreeMap<String, f64>, String> {
    let layout = model.layout().clone();
    let mut buf = vec![0.0f32; layout.total_len()];
    let mut samples = Samples::default();
    for (k, f) in frames.iter().enumerate() {
        let mut out = layout.split(&mut buf).map_err(|e| e.to_string())?;
        bench::take();
        let t0 = Instant::now();
        model
            .forward(&f.input(), &mut out)
            .map_err(|e| e.to_string())?;
        let total = t0.elapsed().as_secs_f64() * 1e3;
        let spans = bench::take();
        eprintln!("{label} frame {k}: {total:.1} ms");
        if k < warmup {
            continue;
        }
        for (key, v) in &spans {
            samples.push(key, *v);
        }
        samples.push("total", total);
        samples.push("other", total - other_parts(&spans));
    }
    Ok(samples.medians())
}

/// The trunk + FPN table of one configuration: ours fp32 and ours bf16 (`model.precision =
/// "bf16"`, same frames, same run) beside torch fp32 (eager, NCHW), torch fp32 and bf16
/// channels-last and ONNX Runtime fp32 from the script's `--variants` run, with GFLOP/s (the
/// convs' FLOPs as the script counted them) and the share of the fp32 peak.
fn print_variants(
    col: &Column,
    bf16: Option<&std::collections::BTreeMap<String, f64>>,
    j: &serde_json::Value,
    batch: usize,
    peak: f64,
) {
    let flops = |k: &str| j["flops"][k].as_f64();
    let (Some(fb), Some(ff)) = (flops("backbone"), flops("fpn")) else {
        eprintln!("variants: the torch JSON has no `flops` (an old bench_perception.py?)");
        return;
    };
    let mut rows: Vec<(String, Option<(f64, f64)>)> = Vec::new();
    let pair =
        |m: &std::collections::BTreeMap<String, f64>| Some((*m.get("backbone")?, *m.get("fpn")?));
    rows.push(("ours fp32".into(), pair(&col.rust)));
    rows.push(("ours bf16".into(), bf16.and_then(pair)));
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
        let peak = a.peak();
        Self {
            configs: a.configs,
            frames: a.repeats.unwrap_or(3).max(1),
            warmup: a.warmup.unwrap_or(1),
            threads: a.threads.max(1),
            torch: !a.no_torch,
            peak,
        }
    }
}

fn main() -> ExitCode {
    let args = bench::BenchArgs::init();
    if args.rounds != 1 {
        eprintln!(
            "error: --rounds is bench_planning's (a perception torch frame takes tens of seconds \
             here); use --repeats for more frames"
        );
        return ExitCode::FAILURE;
    }
    let o = Opts::from(args);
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
