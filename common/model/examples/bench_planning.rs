//! Planning latency per block — drive path (each block), agent re-encode, longitudinal (each
//! block), selection, PID — in Rust and, in the same run, in the PyTorch reference on the same
//! inputs and weights.
//!
//! `cargo run --release -p aligndrive-model --example bench_planning -- [--configs
//! config/default.toml,config/small.toml] [--iters 20] [--warmup 2] [--threads 2] [--no-torch]`
//! (default: default.toml and small.toml).
//!
//! Per config: the planner is built from the seeded generator; when
//! `tests/reference/.venv/bin/python` exists the planning checkpoint is written to a scratch
//! directory and `tests/reference/bench_planning.py` is spawned (torch, `--threads` threads),
//! which writes its seeded synthetic perception outputs (frame 0) for Rust, times the same
//! blocks and reports JSON; without torch Rust uses its own synthetic inputs. Both time the same
//! frame `iters` times after `warmup` calls (temporal memory carried) and report medians.
//!
//! Rust blocks: `DrivePath::block_times` / `Longitudinal::block_times` (block 0 includes the
//! query construction / init); stages from the graph's spans (`drive_path`, `agent_encode`,
//! `longitudinal`, `selection`); `total` = `Planner::forward` (it also scatters the features
//! into the channels-last sampling store, which torch does not need).

mod bench;
mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use aligndrive_config::Config;
use aligndrive_model::planning::{HEAD_PREFIX, PidController, Planner, PlanningBuffers};
use aligndrive_nn::WeightSource;
use bench::{Column, Samples, SpanTimer};
use common::FixtureTensor;
use common::planning::PlanningFixtures;

const SPANS: &[(&str, &str)] = &[
    ("drive_path", "drive_path"),
    ("agent_encode", "agents"),
    ("longitudinal", "longitudinal"),
    ("selection", "selection"),
];

/// Deterministic uniform values in `[lo, hi)` (SplitMix64).
struct Rng(u64);

impl Rng {
    fn next(&mut self, lo: f32, hi: f32) -> f32 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        let u = ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * u
    }
    fn vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.next(lo, hi)).collect()
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

struct Opts {
    configs: Vec<PathBuf>,
    iters: usize,
    warmup: usize,
    threads: usize,
    torch: bool,
}

/// Rust-only synthetic inputs (frame 0, the keys of `planning_inputs.safetensors`).
fn synthetic_inputs(cfg: &Config, planner: &Planner) -> PlanningFixtures {
    let (m, p) = (&cfg.model, &cfg.planning);
    let d = *planner.dims();
    let (l, c, s) = (d.blocks, d.c, d.steps);
    let mut r = Rng(7);
    let features = r.vec(d.features, -1.0, 1.0);
    // a forward-looking camera rig (identity-ish projection is enough for timing)
    let mut projection = Vec::with_capacity(d.cameras * 16);
    for _ in 0..d.cameras {
        let (w, h) = (m.image_width as f32, m.image_height as f32);
        projection.extend_from_slice(&[
            w / 2.0,
            w / 2.0,
            0.0,
            0.0,
            0.0,
            h / 2.0,
            -w / 2.0,
            0.0,
            0.0,
            1.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            1.0,
        ]);
    }
    let dlf = r.vec(l * d.agents * c, -1.0, 1.0);
    let dle = r.vec(l * d.agents * c, -1.0, 1.0);
    let mlf = r.vec(l * d.map * c, -1.0, 1.0);
    let mle = r.vec(l * d.map * c, -1.0, 1.0);
    let mut boxes = Vec::with_capacity(d.agents * 10);
    let mut traj = Vec::with_capacity(d.agents * s * 2);
    for _ in 0..d.agents {
        let (x, y, yaw, v) = (
            r.next(-15.0, 15.0),
            r.next(-10.0, 40.0),
            r.next(-3.1, 3.1),
            r.next(0.0, 6.0),
        );
        boxes.extend_from_slice(&[
            x,
            y,
            -1.0,
            4.5,
            1.9,
            1.6,
            yaw,
            v * yaw.cos(),
            v * yaw.sin(),
            0.0,
        ]);
        for t in 0..s {
            let tt = t as f32 * p.step_dt;
            traj.extend_from_slice(&[x + v * yaw.cos() * tt, y + v * yaw.sin() * tt]);
        }
    }
    let cls = r.vec(d.agents * d.classes, -4.0, 2.0);
    let score = r.vec(d.agents, 0.0, 1.0);
    let (mf, me, msc) = (
        r.vec(d.map * c, -1.0, 1.0),
        r.vec(d.map * c, -1.0, 1.0),
        r.vec(d.map, 0.0, 1.0),
    );
    let mut command = vec![0.0f32; 6];
    command[3] = 1.0;
    let mut inputs = HashMap::new();
    for (k, v) in [
        ("features", features),
        ("projection", projection),
        ("det.layer_feat", dlf),
        ("det.layer_embed", dle),
        ("map.layer_feat", mlf),
        ("map.layer_embed", mle),
        ("det.boxes", boxes),
        ("det.cls", cls),
        ("det.score", score),
        ("motion.traj_5hz", traj),
        ("map.final_feat", mf),
        ("map.final_embed", me),
        ("map.score", msc),
        ("command", command),
        ("target_point", vec![1.0, 20.0]),
        ("speed", vec![4.0]),
    ] {
        let t = FixtureTensor {
            shape: vec![v.len()],
            f64: Vec::new(),
            f32: v,
        };
        inputs.insert(format!("f0.{k}"), t);
    }
    PlanningFixtures {
        inputs,
        expected: HashMap::new(),
    }
}

fn bench_config(path: &Path, o: &Opts, keys: &mut Vec<(String, String)>) -> Result<Column, String> {
    let cfg = Config::from_file(path).map_err(|e| e.to_string())?;
    let p = &cfg.planning;
    let src = WeightSource::generator(cfg.weights.seed);
    let mut planner =
        Planner::from_config(&cfg, &src.root().pp(HEAD_PREFIX)).map_err(|e| e.to_string())?;
    let report = src.finish(false).map_err(|e| e.to_string())?;
    let d = *planner.dims();
    let name = path
        .file_stem()
        .map_or("config".into(), |s| s.to_string_lossy().into_owned());
    eprintln!(
        "== {} (C={}, L={}, K={}, N_d={}, M={}, agents {} / top {}): {} tensors, {:.1} M params",
        path.display(),
        d.c,
        d.blocks,
        p.long_blocks,
        d.paths,
        d.anchors,
        d.agents,
        p.agents_top_k,
        report.tensors,
        report.parameters as f64 / 1e6
    );
    let py = bench::torch_python().filter(|_| o.torch);
    let (torch, fx) = match py {
        Some(py) => {
            let dir = bench::scratch_dir(&format!("plan-{name}"))?;
            let run = || -> Result<_, String> {
                let (med, _, inputs) = bench::TorchRun {
                    python: &py,
                    script: "bench_planning.py",
                    config: path,
                    weights: &src,
                    dir: &dir,
                    repeats: ("--iters", o.iters),
                    warmup: o.warmup,
                    threads: o.threads,
                }
                .run()?;
                let fx = PlanningFixtures {
                    inputs: common::read_safetensors(&inputs)?,
                    expected: HashMap::new(),
                };
                Ok((med, fx))
            };
            let r = run();
            let _ = std::fs::remove_dir_all(&dir);
            match r {
                Ok((med, fx)) => (Some(med), fx),
                Err(e) => {
                    eprintln!("torch: skipped ({e})");
                    (None, synthetic_inputs(&cfg, &planner))
                }
            }
        }
        None => {
            eprintln!("torch: skipped (no tests/reference/.venv/bin/python or --no-torch)");
            (None, synthetic_inputs(&cfg, &planner))
        }
    };
    let (x, speed) = fx.frame(0)?;
    let mut buf = PlanningBuffers::new(&d);
    let mut pid = PidController::new(&p.pid);
    let mut samples = Samples::default();
    for it in 0..o.warmup + o.iters {
        bench::take();
        let t0 = Instant::now();
        planner
            .forward(&x, &mut buf.view())
            .map_err(|e| e.to_string())?;
        let t1 = Instant::now();
        pid.step(&buf.displacement, &buf.path, speed);
        let t2 = Instant::now();
        let spans = bench::take();
        if it < o.warmup {
            continue; // scratch buffers grow on the first call
        }
        for (b, t) in planner.drive_path().block_times().iter().enumerate() {
            samples.push(&format!("drive_path.b{b}"), ms(*t));
        }
        for (k, t) in planner.longitudinal().block_times().iter().enumerate() {
            samples.push(&format!("longitudinal.b{k}"), ms(*t));
        }
        for (k, v) in &spans {
            samples.push(k, *v);
        }
        samples.push("pid", ms(t2 - t1));
        samples.push("total", ms(t1 - t0));
    }
    let mut add = |key: String, label: String| {
        if !keys.iter().any(|(k, _)| *k == key) {
            keys.push((key, label));
        }
    };
    for b in 0..d.blocks {
        add(format!("drive_path.b{b}"), format!("drive path block {b}"));
    }
    add("drive_path".into(), "**drive path (stage)**".into());
    add("agents".into(), "agent decode + re-encode".into());
    for k in 0..p.long_blocks {
        add(
            format!("longitudinal.b{k}"),
            format!("longitudinal block {k}"),
        );
    }
    add("longitudinal".into(), "**longitudinal (stage)**".into());
    Ok(Column {
        name,
        rust: samples.medians(),
        torch,
    })
}

impl From<bench::BenchArgs> for Opts {
    fn from(a: bench::BenchArgs) -> Self {
        Self {
            configs: a.configs,
            iters: a.repeats.unwrap_or(20).max(1),
            warmup: a.warmup.unwrap_or(2),
            threads: a.threads.max(1),
            torch: !a.no_torch,
        }
    }
}

fn main() -> ExitCode {
    let o = Opts::from(bench::BenchArgs::init());
    bench::install(SpanTimer {
        spans: SPANS,
        index_field: "",
    });
    let mut keys = Vec::new();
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
    keys.push(("selection".into(), "selection (rescore)".into()));
    keys.push(("pid".into(), "PID".into()));
    keys.push(("total".into(), "**planning total** (PID excluded)".into()));
    bench::print_table(
        &format!(
            "Planning latency, median of {} calls after {} warm-up ({} threads Rust (rayon) / torch, {} logical CPUs):",
            o.iters,
            o.warmup,
            o.threads,
            std::thread::available_parallelism().map_or(0, |n| n.get())
        ),
        &keys,
        &cols,
    );
    ExitCode::SUCCESS
}
