//! Rust vs torch parity of the perception graph on exported fixtures.
//!
//! `cargo run --release -p aligndrive-model --example parity -- --config CFG --fixtures DIR
//! [--weights W.safetensors] [--tol 1e-4] [--dump RUST.safetensors]`
//!
//! `DIR/inputs.safetensors` (frames `f0`, `f1`, … as `tests/reference/export.py` writes them) →
//! Rust perception → `DIR/expected.safetensors`: every key of the expected file must be a
//! compared output (a key exported but not compared is an error) and every output must be
//! exported. Prints the max abs and relative error of every output of every frame, the rows a
//! top-k near-tie re-ordered (by selection name; compared after alignment, never silently), a
//! summary, and exits non-zero if any output exceeds `tol` × max |expected|. Weights from
//! `--weights` (a `gen_weights` file) or, without it, the config's seed.

use std::path::PathBuf;
use std::process::ExitCode;

use aligndrive_config::Config;
use aligndrive_testkit::perception::{self, Row};

/// Rust vs torch parity of the perception graph on exported fixtures.
#[derive(Debug, clap::Parser)]
struct Args {
    /// Configuration of the exported graph.
    #[arg(long)]
    config: PathBuf,
    /// Fixture directory (`inputs.safetensors`, `expected.safetensors`).
    #[arg(long)]
    fixtures: PathBuf,
    /// Weights (a `gen_weights` file); default: generated from the configuration's seed.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Writes every Rust output to this safetensors file.
    #[arg(long)]
    dump: Option<PathBuf>,
    /// Tolerance, relative to max |expected| of each output.
    #[arg(long, default_value_t = 1e-4)]
    tol: f32,
}

fn summary(rows: &[Row], tol: f32, n: usize) {
    let mut idx: Vec<&Row> = rows.iter().collect();
    idx.sort_by(|a, b| b.rel().total_cmp(&a.rel()));
    let bad = rows.iter().filter(|r| r.fails(tol)).count();
    let ties: Vec<&Row> = rows.iter().filter(|r| !r.permuted.is_empty()).collect();
    println!(
        "summary: {} outputs, {bad} failing, {} compared after a near-tie alignment",
        rows.len(),
        ties.len()
    );
    for r in idx.iter().take(n) {
        println!(
            "  {:<30} max abs {:.3e}  max|exp| {:.3e}  rel {:.2e}",
            r.name,
            r.max_abs,
            r.max_ref,
            r.rel()
        );
    }
    for r in ties {
        for (sel, moved) in &r.permuted {
            println!("  near-tie: {} in {sel}, rows {moved:?}", r.name);
        }
    }
}

fn main() -> ExitCode {
    let Args {
        config,
        fixtures,
        weights,
        dump,
        tol,
    } = clap::Parser::parse();
    let cfg = match Config::from_file(&config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let run = || -> Result<usize, String> {
        let t0 = std::time::Instant::now();
        let mut g = aligndrive_testkit::load_graph(&cfg, weights.as_deref())?;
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
        let rows = perception::run_parity_dump(&mut g.perception, &fixtures, dump.as_deref())?;
        println!("== perception ({:.1} s)", t0.elapsed().as_secs_f32());
        let (table, bad) = perception::format_rows(&rows, tol);
        print!("{table}");
        println!(
            "== summary ({}, tol {tol:e} x max|expected|)",
            config.display()
        );
        summary(&rows, tol, 4);
        println!(
            "verdict: {} ({} outputs, {bad} above tolerance, {:.1} s)",
            if bad == 0 { "PASS" } else { "FAIL" },
            rows.len(),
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
