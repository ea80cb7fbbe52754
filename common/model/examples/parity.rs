//! Rust vs torch parity of the whole graph (perception, then planning) on exported fixtures.
//!
//! `cargo run --release -p aligndrive-model --example parity -- --config CFG --fixtures DIR
//! [--weights W.safetensors] [--tol 1e-4] [--dump RUST.safetensors] [--stage all|perception|planning]`
//!
//! - perception: `DIR/inputs.safetensors` → Rust perception → `DIR/expected.safetensors`
//!   (with the row alignment of `common::run_parity_dump` for exactly tied bank confidences);
//! - planning: `DIR/planning_inputs.safetensors` (torch's perception outputs of the same frames,
//!   plus command, target point, speed) → Rust planner + PID → `DIR/planning_expected.safetensors`.
//!
//! Prints the max abs and relative error of every output of every frame, then a compact summary
//! (worst few per stage, overall worst, verdict), and exits non-zero if any float output exceeds
//! `tol` × max |expected| or any index / flag differs. Both stages are built from one
//! checkpoint (`gen_weights` output) or, without `--weights`, from the config's seed.

mod common;

use std::path::PathBuf;
use std::process::ExitCode;

use aligndrive_config::Config;
use common::Row;
use common::planning::{PlanningFixtures, run_planning_parity};

fn usage(e: &str) -> ExitCode {
    eprintln!(
        "error: {e}\nusage: parity --config CFG --fixtures DIR [--weights W] [--tol T] [--dump F] [--stage all|perception|planning]"
    );
    ExitCode::from(2)
}

fn summary(stage: &str, rows: &[Row], tol: f32, n: usize) {
    let mut idx: Vec<&Row> = rows.iter().filter(|r| !r.exact).collect();
    idx.sort_by(|a, b| b.rel().total_cmp(&a.rel()));
    let exact = rows.iter().filter(|r| r.exact).count();
    let exact_bad = rows.iter().filter(|r| r.exact && r.fails(tol)).count();
    let bad = rows.iter().filter(|r| r.fails(tol)).count();
    println!(
        "summary {stage}: {} outputs ({} float, {exact} exact), {bad} failing{}",
        rows.len(),
        idx.len(),
        if exact > 0 {
            format!(", exact mismatches {exact_bad}")
        } else {
            String::new()
        }
    );
    for r in idx.iter().take(n) {
        let note = if r.permuted.is_empty() {
            ""
        } else {
            " (after row alignment)"
        };
        println!(
            "  {:<30} max abs {:.3e}  max|exp| {:.3e}  rel {:.2e}{note}",
            r.name,
            r.max_abs,
            r.max_ref,
            r.rel()
        );
    }
}

fn main() -> ExitCode {
    let mut args = std::env::args().skip(1);
    let (mut config, mut fixtures, mut weights, mut dump, mut tol) =
        (None, None, None, None, 1e-4f32);
    let mut stage = String::from("all");
    while let Some(a) = args.next() {
        let mut val = || args.next().ok_or_else(|| format!("{a} needs a value"));
        let r: Result<(), String> = match a.as_str() {
            "--config" => val().map(|v| config = Some(PathBuf::from(v))),
            "--fixtures" => val().map(|v| fixtures = Some(PathBuf::from(v))),
            "--weights" => val().map(|v| weights = Some(PathBuf::from(v))),
            "--dump" => val().map(|v| dump = Some(PathBuf::from(v))),
            "--stage" => val().and_then(|v| match v.as_str() {
                "all" | "perception" | "planning" => {
                    stage = v;
                    Ok(())
                }
                other => Err(format!("--stage: unknown stage `{other}`")),
            }),
            "--tol" => val().and_then(|v| {
                v.parse()
                    .map(|t| tol = t)
                    .map_err(|e| format!("--tol: {e}"))
            }),
            other => Err(format!("unknown argument `{other}`")),
        };
        if let Err(e) = r {
            return usage(&e);
        }
    }
    let (Some(config), Some(fixtures)) = (config, fixtures) else {
        return usage("--config and --fixtures are required");
    };
    let cfg = match Config::from_file(&config) {
        Ok(c) => c,
        Err(e) => return usage(&e.to_string()),
    };
    let run = || -> Result<usize, String> {
        let t0 = std::time::Instant::now();
        let mut g = common::load_graph(&cfg, weights.as_deref())?;
        println!(
            "weights: {} tensors, {} parameters ({})",
            g.report.tensors,
            g.report.parameters,
            weights
                .as_deref()
                .map_or("generated from the seed".into(), |p| p
                    .display()
                    .to_string())
        );
        let mut stages: Vec<(&str, Vec<Row>)> = Vec::new();
        if stage != "planning" {
            let rows =
                common::run_parity_dump(&cfg, &mut g.perception, &fixtures, dump.as_deref())?;
            println!("== perception ({:.1} s)", t0.elapsed().as_secs_f32());
            common::print_rows(&rows, tol);
            stages.push(("perception", rows));
        }
        if stage != "perception" {
            let t1 = std::time::Instant::now();
            let fx = PlanningFixtures::open(&fixtures)?;
            let rows = run_planning_parity(&cfg, &mut g.planner, &fx)?;
            println!("== planning ({:.1} s)", t1.elapsed().as_secs_f32());
            common::print_rows(&rows, tol);
            stages.push(("planning", rows));
        }
        println!(
            "== summary ({}, tol {tol:e} x max|expected|, indices exact)",
            config.display()
        );
        for (name, rows) in &stages {
            summary(name, rows, tol, 4);
        }
        let all: Vec<&Row> = stages.iter().flat_map(|(_, r)| r).collect();
        let bad = all.iter().filter(|r| r.fails(tol)).count();
        if let Some(w) = all
            .iter()
            .filter(|r| !r.exact)
            .max_by(|a, b| a.rel().total_cmp(&b.rel()))
        {
            println!("overall worst: {} rel {:.2e}", w.name, w.rel());
        }
        println!(
            "verdict: {} ({} outputs, {bad} above tolerance, {:.1} s)",
            if bad == 0 { "PASS" } else { "FAIL" },
            all.len(),
            t0.elapsed().as_secs_f32()
        );
        Ok(bad)
    };
    match run() {
        Ok(0) => ExitCode::SUCCESS,
        Ok(_) => ExitCode::FAILURE,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
