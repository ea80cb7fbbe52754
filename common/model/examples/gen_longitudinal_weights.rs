//! Writes the deterministic generated weights of the longitudinal head
//! (`head.longitudinal_head.*`, official names and shapes) to a safetensors file, for the torch
//! reference (`tests/reference/export_longitudinal.py`).
//!
//! `cargo run --release -p aligndrive-model --example gen_longitudinal_weights -- --config
//! config/tiny.toml --out /tmp/long.safetensors` (seed from `[weights].seed`). The generator is
//! deterministic by tensor name, so these tensors equal the longitudinal part of any
//! whole-graph checkpoint generated from the same seed.

use std::path::PathBuf;
use std::process::ExitCode;

use aligndrive_config::Config;
use aligndrive_model::longitudinal::{LongitudinalDims, LongitudinalHead};
use aligndrive_nn::WeightSource;
use clap::Parser;

/// Command line.
#[derive(Parser)]
struct Args {
    /// Configuration file (sizes and seed).
    #[arg(long)]
    config: PathBuf,
    /// Output safetensors file.
    #[arg(long)]
    out: PathBuf,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let run = || -> Result<(), String> {
        let cfg = Config::from_file(&args.config).map_err(|e| e.to_string())?;
        let src = WeightSource::generator(cfg.weights.seed);
        let dims = LongitudinalDims::from_config(&cfg.model);
        LongitudinalHead::load(&src.root(), &cfg.longitudinal, dims).map_err(|e| e.to_string())?;
        let report = src.finish(false).map_err(|e| e.to_string())?;
        src.save_safetensors(&args.out).map_err(|e| e.to_string())?;
        eprintln!(
            "{}: {} tensors, {} parameters (longitudinal head, seed {})",
            args.out.display(),
            report.tensors,
            report.parameters,
            cfg.weights.seed
        );
        Ok(())
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
