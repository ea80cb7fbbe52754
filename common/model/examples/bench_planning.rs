//! Planning latency per block — each drive-path decoder layer, the drive-path stage, each
//! longitudinal layer (and its op groups over all layers), the longitudinal stage, the
//! selection — in Rust and, in the same run, in the PyTorch reference (fp32 eager) on the same
//! inputs and weights.
//!
//! `cargo run --release -p aligndrive-model --example bench_planning -- --configs
//! config/default.toml,config/tiny.toml [--iters 20] [--warmup 2] [--threads 2] [--no-torch]`
//!
//! Per config: the drive path and the longitudinal head are built from the seeded generator;
//! when `tests/reference/.venv/bin/python` exists their checkpoint is written to a scratch
//! directory and `tests/reference/bench_planning.py` is spawned (torch with `--threads`
//! threads), which generates `warmup + iters` consecutive calls 0.1 s apart (the drive path's
//! inputs of `export_drive_path.py` with one shared set of FPN maps, the longitudinal scene of
//! `export_longitudinal.py`, and the selection on torch's own longitudinal outputs), writes them
//! for Rust ([`aligndrive_testkit::planning`]), times the same blocks and reports JSON. Rust
//! then runs the same calls (rayon pool of `--threads` threads). Both report the median over
//! `iters` calls after `warmup`; the table puts them side by side, with the load average at
//! start and end. With `--rounds N` the two sides run N times each, alternating which goes
//! first (torch, Rust; Rust, torch; …; every torch run regenerates the same inputs), and each
//! row's torch/Rust is the median over the rounds of that round's ratio (each round's ratios
//! printed for the stage, layer and op-group rows): the VM's speed moves by 20-40 % between
//! runs minutes apart, which one torch-then-Rust pass cannot tell from a real difference.
//! Without torch (`--no-torch` or no venv) Rust runs alone on synthetic inputs
//! and selects on its own longitudinal outputs.
//!
//! Rust block times come from the graph's own tracing spans (`drive_path_layer{layer}`,
//! `longitudinal_layer{layer}`, `longitudinal_{reference,agents,map,temporal,ffn,refine}`);
//! the stage rows are the wall time of `DrivePath::forward`, `LongitudinalHead::forward` and
//! `Selector::select` (validation included); `other` = stage − its layers. The motion
//! (trajectory) branch of the official graph is perception's (`det_head`'s `traj` layers, in
//! `bench_perception`'s decoder rows), not a planning block. Not a test: nothing is asserted.

mod bench;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use aligndrive_config::Config;
use aligndrive_model::drive_path::{DrivePath, DrivePathLayout, DrivePathShape};
use aligndrive_model::longitudinal::{LongitudinalDims, LongitudinalHead, LongitudinalLayout};
use aligndrive_model::selection::{
    SelectionBuffers, SelectionInputs, Selector, light_state_from_f32,
};
use aligndrive_nn::WeightSource;
use aligndrive_testkit::planning::{PlanningInputs, selector};
use bench::{Column, Samples, SpanTimer};

const SPANS: &[(&str, &str)] = &[
    ("drive_path_layer", "dp"),
    ("longitudinal_layer", "long"),
    ("longitudinal_reference", "long.op.reference"),
    ("longitudinal_agents", "long.op.agents"),
    ("longitudinal_map", "long.op.map"),
    ("longitudinal_temporal", "long.op.temporal"),
    ("longitudinal_ffn", "long.op.ffn"),
    ("longitudinal_refine", "long.op.refine"),
];

/// The op-group rows (key suffix, label), summed over the longitudinal layers.
const OPS: [(&str, &str); 6] = [
    ("reference", "reference_cross_gnn + norm"),
    ("agents", "cross_gnn (agents) + norm"),
    ("map", "map_cross_gnn + norm"),
    ("temporal", "mutil_step_fusion (BlockAR) + norm"),
    ("ffn", "ffn"),
    ("refine", "refine + anchor re-encode"),
];

struct Opts {
    configs: Vec<PathBuf>,
    iters: usize,
    warmup: usize,
    threads: usize,
    torch: bool,
    rounds: usize,
}

/// The sum of the spans of one call whose key starts with `prefix` followed by `.b`.
fn layers_sum(spans: &BTreeMap<String, f64>, prefix: &str) -> f64 {
    let p = format!("{prefix}.b");
    spans
        .iter()
        .filter(|(k, _)| k.starts_with(&p))
        .map(|(_, v)| v)
        .sum()
}

fn bench_config(path: &Path, o: &Opts, keys: &mut Keys) -> Result<Column, String> {
    let cfg = Config::from_file(path).map_err(|e| e.to_string())?;
    let src = WeightSource::generator(cfg.weights.seed);
    let root = src.root();
    let shape = DrivePathShape::new(&cfg.model, &cfg.drive_path);
    let mut dp = DrivePath::load(&root, &shape);
    let mut head = LongitudinalHead::load(
        &root,
        &cfg.longitudinal,
        LongitudinalDims::from_config(&cfg.model),
    )
    .map_err(|e| e.to_string())?;
    let report = src.finish(false).map_err(|e| e.to_string())?;
    let mut sel = selector(&cfg)?;
    let n = o.warmup + o.iters;
    let name = path
        .file_stem()
        .map_or("config".into(), |s| s.to_string_lossy().into_owned());
    eprintln!(
        "== {} (C={}, L={} drive-path layers, {} plan queries, history {}; K={} longitudinal \
         layers, {} query sets x {} steps, {} agents): {:.1} M params",
        path.display(),
        cfg.model.embed_dims,
        cfg.model.decoder_layers,
        shape.queries(),
        cfg.drive_path.history_frames,
        cfg.longitudinal.layers,
        head.queries(),
        head.steps(),
        cfg.longitudinal.agents_top_k,
        report.parameters as f64 / 1e6
    );
    let py = bench::torch_python().filter(|_| o.torch);
    let dir = bench::scratch_dir(&name)?;
    // One torch run: its medians and the inputs it generated (the same seed every round).
    let torch_run = |py: &Path| -> Result<_, String> {
        let (med, json, file) = bench::TorchRun {
            python: py,
            script: "bench_planning.py",
            config: path,
            weights: &src,
            dir: &dir,
            repeats: ("--iters", o.iters),
            warmup: o.warmup,
            threads: o.threads,
            extra: &[],
        }
        .run()?;
        eprintln!(
            "torch {} ({} threads) done",
            json["torch"].as_str().unwrap_or("?"),
            json["threads"]
        );
        let inputs = PlanningInputs::read(&file, &cfg)?;
        if inputs.calls.len() < n {
            return Err(format!(
                "torch wrote {} calls, {n} needed",
                inputs.calls.len()
            ));
        }
        Ok((med, inputs))
    };
    let first = match &py {
        Some(py) => match torch_run(py) {
            Ok(r) => Some(r),
            Err(e) => {
                eprintln!("torch: skipped ({e})");
                None
            }
        },
        None => {
            eprintln!("torch: skipped (no tests/reference/.venv/bin/python or --no-torch)");
            None
        }
    };
    let (mut torch_rounds, inputs) = match first {
        Some((med, inputs)) => (vec![med], inputs),
        None => (Vec::new(), PlanningInputs::synthetic(&cfg, n)?),
    };
    let mut rust_rounds = Vec::new();
    // Round r: torch first when r is even (round 0's torch ran above), Rust first when odd.
    let rounds = if torch_rounds.is_empty() { 1 } else { o.rounds };
    let mut run_rounds = || -> Result<(), String> {
        for r in 0..rounds {
            let torch_first = r % 2 == 0;
            if r > 0 {
                eprintln!("-- round {} of {rounds}", r + 1);
                if let (true, Some(py)) = (torch_first, &py) {
                    torch_rounds.push(torch_run(py)?.0);
                }
            }
            rust_rounds.push(rust_calls(&mut dp, &mut head, &mut sel, &inputs, o)?);
            if let (false, Some(py)) = (torch_first, &py) {
                torch_rounds.push(torch_run(py)?.0);
            }
        }
        Ok(())
    };
    let done = run_rounds();
    let _ = std::fs::remove_dir_all(&dir);
    done?;
    keys.drive_path = keys.drive_path.max(cfg.model.decoder_layers);
    keys.longitudinal = keys.longitudinal.max(cfg.longitudinal.layers);
    Ok(combine(name, &rust_rounds, &torch_rounds))
}

/// Rust over the `warmup + iters` calls of `inputs`: each key's median over the timed calls.
fn rust_calls(
    dp: &mut DrivePath,
    head: &mut LongitudinalHead,
    sel: &mut Selector,
    inputs: &PlanningInputs,
    o: &Opts,
) -> Result<BTreeMap<String, f64>, String> {
    let n = o.warmup + o.iters;
    let dp_layout = DrivePathLayout::new(dp.shape());
    let long_layout = LongitudinalLayout::new(head);
    let mut dp_buf = vec![0.0f32; dp_layout.len()];
    let mut long_buf = vec![0.0f32; long_layout.len()];
    let mut sel_buf = SelectionBuffers::new(sel.dims());
    let mut samples = Samples::default();
    for k in 0..n {
        let call = &inputs.calls[k];
        let dp_in = inputs.drive_path(k)?;
        let long_in = call.longitudinal()?;
        let own_sel = call.selection()?.is_none();
        let mut dp_out = dp_layout.split(&mut dp_buf).map_err(|e| e.to_string())?;
        let mut long_out = long_layout
            .split(&mut long_buf)
            .map_err(|e| e.to_string())?;
        bench::take();
        let t0 = Instant::now();
        dp.forward(&dp_in, &mut dp_out).map_err(|e| e.to_string())?;
        let t1 = Instant::now();
        head.forward(&long_in, &mut long_out)
            .map_err(|e| e.to_string())?;
        let t2 = Instant::now();
        // The torch file's selection inputs, else this call's own outputs.
        let sel_in = match call.selection()? {
            Some(s) => s,
            None => SelectionInputs {
                mode_logits: dp_out.logits,
                candidates: long_out.candidates,
                scores: long_out.scores,
                drive_paths: long_in.drive_paths,
                agent_corners: long_out.agent_corners,
                agent_confidence: long_out.agent_confidence,
                agent_class: long_out.agent_class,
                light_state: light_state_from_f32(long_out.light_state[0])
                    .map_err(|e| e.to_string())?,
                ego_speed: call.ego_speed()?,
                is_stuck: false,
            },
        };
        let t3 = Instant::now();
        sel.select(&sel_in, &mut sel_buf.outputs())
            .map_err(|e| e.to_string())?;
        let t4 = Instant::now();
        let spans = bench::take();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        let (dp_ms, long_ms, sel_ms) = (ms(t0, t1), ms(t1, t2), ms(t3, t4));
        eprintln!(
            "rust call {k}: drive path {dp_ms:.1} ms, longitudinal {long_ms:.1} ms, selection \
             {sel_ms:.3} ms{}",
            if own_sel { " (on its own outputs)" } else { "" }
        );
        if k < o.warmup {
            continue;
        }
        for (key, v) in &spans {
            samples.push(key, *v);
        }
        samples.push("dp.total", dp_ms);
        samples.push("dp.other", dp_ms - layers_sum(&spans, "dp"));
        samples.push("long.total", long_ms);
        samples.push("long.other", long_ms - layers_sum(&spans, "long"));
        samples.push("sel", sel_ms);
        samples.push("planning.total", dp_ms + long_ms + sel_ms);
    }
    Ok(samples.medians())
}

/// The rounds' column: each side's median over the rounds and, with more than one round, each
/// row's ratio as the median over the rounds of that round's torch/Rust (printed per round for
/// the stage, layer and op-group rows).
fn combine(
    name: String,
    rust: &[BTreeMap<String, f64>],
    torch: &[BTreeMap<String, f64>],
) -> Column {
    let over = |rounds: &[BTreeMap<String, f64>]| -> BTreeMap<String, f64> {
        let mut s = Samples::default();
        for r in rounds {
            for (k, v) in r {
                s.push(k, *v);
            }
        }
        s.medians()
    };
    let ratio = (rust.len() > 1 && torch.len() == rust.len()).then(|| {
        let mut s = Samples::default();
        for (r, t) in rust.iter().zip(torch) {
            for (k, rv) in r {
                if let Some(tv) = t.get(k).filter(|_| *rv > 0.0) {
                    s.push(k, tv / rv);
                }
            }
        }
        for (k, v) in &s.0 {
            if k.ends_with("total") || k.contains(".b") || k.starts_with("long.op") {
                let each: Vec<String> = v.iter().map(|q| format!("{q:.2}")).collect();
                eprintln!("{name} {k}: torch/Rust per round {}", each.join(" "));
            }
        }
        s.medians()
    });
    Column {
        name,
        rust: over(rust),
        torch: (!torch.is_empty()).then(|| over(torch)),
        ratio,
    }
}

/// The deepest drive path and longitudinal head of the configs (rows of the table).
#[derive(Default)]
struct Keys {
    drive_path: usize,
    longitudinal: usize,
}

impl Keys {
    fn rows(&self) -> Vec<(String, String)> {
        let mut rows = Vec::new();
        for b in 0..self.drive_path {
            rows.push((format!("dp.b{b}"), format!("drive path layer {b}")));
        }
        rows.push((
            "dp.other".into(),
            "drive path other (history, navigation, outputs)".into(),
        ));
        rows.push(("dp.total".into(), "**drive path (stage)**".into()));
        for b in 0..self.longitudinal {
            rows.push((format!("long.b{b}"), format!("longitudinal layer {b}")));
        }
        rows.push((
            "long.other".into(),
            "longitudinal other (anchors, agents, map, outputs)".into(),
        ));
        rows.push(("long.total".into(), "**longitudinal (stage)**".into()));
        for (key, label) in OPS {
            rows.push((
                format!("long.op.{key}"),
                format!("longitudinal {label}, all layers"),
            ));
        }
        rows.push(("sel".into(), "selection".into()));
        rows.push(("planning.total".into(), "**planning total**".into()));
        rows
    }
}

impl From<bench::BenchArgs> for Opts {
    fn from(a: bench::BenchArgs) -> Self {
        Self {
            configs: a.configs,
            iters: a.repeats.unwrap_or(20).max(1),
            warmup: a.warmup.unwrap_or(2),
            threads: a.threads.max(1),
            torch: !a.no_torch,
            rounds: a.rounds.max(1),
        }
    }
}

fn main() -> ExitCode {
    let o = Opts::from(bench::BenchArgs::init());
    bench::install(SpanTimer {
        spans: SPANS,
        index_field: "layer",
    });
    let load_start = bench::load_average();
    let mut keys = Keys::default();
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
    let machine = format!(
        "{} threads Rust (rayon) / torch, {} logical CPUs",
        o.threads,
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    bench::print_table(
        &format!(
            "Planning latency, median of {} calls after {} warm-up{} ({machine}):",
            o.iters,
            o.warmup,
            if o.rounds > 1 {
                format!(
                    "; {} rounds, each side's median over them, torch/Rust the median of the \
                     rounds' ratios",
                    o.rounds
                )
            } else {
                String::new()
            }
        ),
        &keys.rows(),
        &cols,
    );
    println!(
        "\nload average (1/5/15 min): {load_start} at start, {} at end",
        bench::load_average()
    );
    ExitCode::SUCCESS
}
