//! `model.precision = "bf16"` against fp32 at any configuration: the whole graph (perception →
//! drive path → longitudinal) built twice from the config's generated weights, run on the same
//! frames, each output's largest error printed as a table (the tiny config's is bounded by
//! `tests/bf16_accuracy.rs`).
//!
//! `cargo run --release -p aligndrive-model --example bf16_accuracy -- --config
//! config/default.toml [--frames 2] [--fixture tests/fixtures/tiny/inputs.safetensors]`
//!
//! Frames: the fixture's when given (a reference export's `inputs.safetensors` at this config's
//! sizes), else seeded synthetic ones (noise images, the official rig, the ego 2 m and 0.5 s on
//! per frame). Names the bf16 kernel that ran and closes with the load average.

use std::path::PathBuf;
use std::process::ExitCode;

use aligndrive_config::Config;
use aligndrive_nn::precision::bf16_kernel;
use aligndrive_testkit::precision::{
    compare_precisions, fixture_frames, format_error_rows, synthetic_frames,
};
use clap::Parser;

/// Command line.
#[derive(Parser, Debug)]
struct Args {
    /// The configuration (its `model.precision` is ignored: both are run).
    #[arg(long, default_value = "config/default.toml")]
    config: PathBuf,
    /// Synthetic frames to run (ignored with `--fixture`).
    #[arg(long, default_value_t = 2)]
    frames: usize,
    /// A reference export's `inputs.safetensors` to take the frames from.
    #[arg(long)]
    fixture: Option<PathBuf>,
}

fn run(a: &Args) -> Result<(), String> {
    let cfg = Config::from_file(&a.config).map_err(|e| e.to_string())?;
    let frames = match &a.fixture {
        Some(p) => fixture_frames(p)?,
        None => synthetic_frames(&cfg, a.frames.max(1))?,
    };
    let kernel = bf16_kernel().map_or("none (bf16 falls back to fp32 here)".into(), |k| {
        format!("{k:?}")
    });
    let t0 = std::time::Instant::now();
    let rows = compare_precisions(&cfg, &frames)?;
    println!(
        "bf16 vs fp32 at {} ({} frames, bf16 kernel {kernel}, {:.1} s):\n",
        a.config.display(),
        frames.len(),
        t0.elapsed().as_secs_f64()
    );
    println!("{}", format_error_rows(&rows));
    let worst = rows
        .iter()
        .filter(|r| !r.discrete)
        .max_by(|x, y| x.rel().total_cmp(&y.rel()));
    if let Some(w) = worst {
        println!("largest relative error: {} {:.2e}", w.name, w.rel());
    }
    let moved: Vec<&str> = rows
        .iter()
        .filter(|r| r.discrete && r.max_abs > 0.0)
        .map(|r| r.name.as_str())
        .collect();
    println!("integer outputs that changed: {moved:?}");
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_else(|_| "?".into());
    println!("load average: {}", load.trim());
    Ok(())
}

fn main() -> ExitCode {
    match run(&Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
