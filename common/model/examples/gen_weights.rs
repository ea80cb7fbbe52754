//! Writes the deterministic generated weights of the perception graph to a safetensors file.
//!
//! `cargo run --release -p aligndrive-model --example gen_weights -- --config config/tiny.toml
//! --out /tmp/w.safetensors` (seed from `[weights].seed`; stands in for `aligndrive
//! gen-weights` until the launcher has it).

use std::path::PathBuf;
use std::process::ExitCode;

use aligndrive_config::Config;
use aligndrive_model::perception::{Perception, PerceptionOptions};
use aligndrive_nn::WeightSource;

fn main() -> ExitCode {
    let mut args = std::env::args().skip(1);
    let (mut config, mut out) = (None, None);
    while let Some(a) = args.next() {
        match (a.as_str(), args.next()) {
            ("--config", Some(v)) => config = Some(PathBuf::from(v)),
            ("--out", Some(v)) => out = Some(PathBuf::from(v)),
            _ => {
                eprintln!("usage: gen_weights --config CFG.toml --out W.safetensors");
                return ExitCode::from(2);
            }
        }
    }
    let (Some(config), Some(out)) = (config, out) else {
        eprintln!("usage: gen_weights --config CFG.toml --out W.safetensors");
        return ExitCode::from(2);
    };
    let run = || -> Result<(), String> {
        let cfg = Config::from_file(&config).map_err(|e| e.to_string())?;
        let src = WeightSource::generator(cfg.weights.seed);
        let opts = PerceptionOptions::from_planning(&cfg.planning);
        let _model = Perception::load_with(&cfg.model, &opts, &src.root());
        let report = src.finish(false).map_err(|e| e.to_string())?;
        src.save_safetensors(&out).map_err(|e| e.to_string())?;
        println!(
            "{}: {} tensors, {} parameters (seed {})",
            out.display(),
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
