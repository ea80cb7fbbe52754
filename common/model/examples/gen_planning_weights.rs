//! Writes the planning subset of the generated checkpoint (seeded generator, names under
//! `head.onedecoder_head.`), for the torch reference's fixtures:
//!
//! `cargo run -p aligndrive-model --example gen_planning_weights -- --config config/tiny.toml
//! --out tests/fixtures/tiny/planning_weights.safetensors`

use std::path::PathBuf;
use std::process::ExitCode;

use aligndrive_config::Config;
use aligndrive_model::planning::{HEAD_PREFIX, Planner};
use aligndrive_nn::WeightSource;

fn run() -> Result<(), String> {
    let mut args = std::env::args().skip(1);
    let (mut config, mut out) = (None, None);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--config" => config = args.next().map(PathBuf::from),
            "--out" => out = args.next().map(PathBuf::from),
            other => {
                return Err(format!(
                    "unknown argument `{other}` (use --config FILE --out FILE)"
                ));
            }
        }
    }
    let config = config.ok_or("--config FILE is required")?;
    let out = out.ok_or("--out FILE is required")?;
    let cfg = Config::from_file(&config).map_err(|e| e.to_string())?;
    let src = WeightSource::generator(cfg.weights.seed);
    Planner::from_config(&cfg, &src.root().pp(HEAD_PREFIX)).map_err(|e| e.to_string())?;
    let report = src.finish(false).map_err(|e| e.to_string())?;
    src.save_safetensors(&out).map_err(|e| e.to_string())?;
    println!(
        "wrote {} tensors ({} parameters) to {}",
        report.tensors,
        report.parameters,
        out.display()
    );
    Ok(())
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
