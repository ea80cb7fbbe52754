//! Planning latency: drive path (per block), agent re-encode, longitudinal (per block),
//! selection and PID, on generated weights and synthetic perception outputs; then the torch
//! reference's timing of the same graph when `tests/reference/.venv/bin/python` exists.
//!
//! `cargo run --release -p aligndrive-model --example bench_planning -- --config config/default.toml
//! [--config config/small.toml] [--iters 20]` (default: both default.toml and small.toml).

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};
use std::time::{Duration, Instant};

use aligndrive_config::Config;
use aligndrive_model::planning::{
    HEAD_PREFIX, PidController, Planner, PlanningBuffers, PlanningInputs,
};
use aligndrive_nn::WeightSource;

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

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn bench(path: &Path, iters: usize) -> Result<(), String> {
    let cfg = Config::from_file(path).map_err(|e| e.to_string())?;
    let (m, p) = (&cfg.model, &cfg.planning);
    let src = WeightSource::generator(cfg.weights.seed);
    let mut planner =
        Planner::from_config(&cfg, &src.root().pp(HEAD_PREFIX)).map_err(|e| e.to_string())?;
    let report = src.finish(false).map_err(|e| e.to_string())?;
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
    let mut command = [0.0f32; 6];
    command[3] = 1.0;
    let x = PlanningInputs {
        features: &features,
        projection: &projection,
        det_layer_feat: &dlf,
        det_layer_embed: &dle,
        map_layer_feat: &mlf,
        map_layer_embed: &mle,
        det_boxes: &boxes,
        det_cls: &cls,
        det_score: &score,
        motion_traj_5hz: &traj,
        map_final_feat: &mf,
        map_final_embed: &me,
        map_score: &msc,
        command: &command,
        target_point: [1.0, 20.0],
    };
    let mut buf = PlanningBuffers::new(&d);
    let mut pid = PidController::new(&p.pid);
    let nb = p.long_blocks;
    let (mut dp, mut lp) = (vec![Vec::new(); l], vec![Vec::new(); nb]);
    let (mut total, mut agents_sel, mut pid_t) = (Vec::new(), Vec::new(), Vec::new());
    for it in 0..iters + 2 {
        let t0 = Instant::now();
        planner
            .forward(&x, &mut buf.view())
            .map_err(|e| e.to_string())?;
        let t1 = Instant::now();
        pid.step(&buf.displacement, &buf.path, 4.0);
        let t2 = Instant::now();
        if it < 2 {
            continue; // warm-up (scratch buffers grow on the first call)
        }
        let dpb: Vec<f64> = planner
            .drive_path()
            .block_times()
            .iter()
            .map(|&t| ms(t))
            .collect();
        let lpb: Vec<f64> = planner
            .longitudinal()
            .block_times()
            .iter()
            .map(|&t| ms(t))
            .collect();
        let tot = ms(t1 - t0);
        agents_sel.push(tot - dpb.iter().sum::<f64>() - lpb.iter().sum::<f64>());
        dpb.iter().enumerate().for_each(|(b, &v)| dp[b].push(v));
        lpb.iter().enumerate().for_each(|(b, &v)| lp[b].push(v));
        total.push(tot);
        pid_t.push(ms(t2 - t1));
    }
    println!(
        "== {} (C={c}, L={l}, K={nb}, N_d={}, M={}, agents {} / top {}, {} threads) — {} tensors, {:.1} M params",
        path.display(),
        d.paths,
        d.anchors,
        d.agents,
        p.agents_top_k,
        rayon::current_num_threads(),
        report.tensors,
        report.parameters as f64 / 1e6
    );
    for (b, v) in dp.iter_mut().enumerate() {
        println!("  rust drive_path block {b}:       {:8.3} ms", median(v));
    }
    for (b, v) in lp.iter_mut().enumerate() {
        println!("  rust longitudinal block {b}:     {:8.3} ms", median(v));
    }
    println!(
        "  rust features + agents + selection: {:8.3} ms",
        median(&mut agents_sel)
    );
    println!(
        "  rust pid:                       {:8.4} ms",
        median(&mut pid_t)
    );
    println!(
        "  rust planning total (median of {iters}): {:8.3} ms",
        median(&mut total)
    );
    Ok(())
}

fn torch_bench(config: &Path, iters: usize) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let py = root.join("tests/reference/.venv/bin/python");
    let script = root.join("tests/reference/bench_planning.py");
    if !py.exists() || !script.exists() {
        println!("  torch: skipped ({} not found)", py.display());
        return;
    }
    let out = Command::new(&py)
        .arg(&script)
        .arg("--config")
        .arg(config)
        .arg("--iters")
        .arg(iters.to_string())
        .arg("--threads")
        .arg(rayon::current_num_threads().to_string())
        .output();
    match out {
        Ok(o) if o.status.success() => print!("{}", String::from_utf8_lossy(&o.stdout)),
        Ok(o) => println!(
            "  torch: failed: {}",
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ),
        Err(e) => println!("  torch: cannot run {}: {e}", py.display()),
    }
}

fn main() -> ExitCode {
    let mut configs = Vec::new();
    let mut iters = 20usize;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match (a.as_str(), args.next()) {
            ("--config", Some(v)) => configs.push(PathBuf::from(v)),
            ("--iters", Some(v)) => match v.parse() {
                Ok(n) if n > 0 => iters = n,
                _ => {
                    eprintln!("error: --iters needs a positive integer");
                    return ExitCode::FAILURE;
                }
            },
            (other, _) => {
                eprintln!("error: unexpected argument `{other}` (use --config FILE [--iters N])");
                return ExitCode::FAILURE;
            }
        }
    }
    if configs.is_empty() {
        configs = vec![
            PathBuf::from("config/default.toml"),
            PathBuf::from("config/small.toml"),
        ];
    }
    for cfg in &configs {
        if let Err(e) = bench(cfg, iters) {
            eprintln!("error: {}: {e}", cfg.display());
            return ExitCode::FAILURE;
        }
        torch_bench(cfg, iters);
    }
    ExitCode::SUCCESS
}
