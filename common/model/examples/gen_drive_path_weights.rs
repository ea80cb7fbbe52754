//! Writes the generated checkpoint of the drive-path process's part of the model
//! (`head.motion_plan_head.*` and the plan ops of `head.fusion_model.*`) to a safetensors file,
//! for `tests/reference/export_drive_path.py`.
//!
//! `cargo run --release -p aligndrive-model --example gen_drive_path_weights -- --config
//! config/tiny.toml --out /tmp/dp.safetensors` (seed from `[weights].seed`). The values are the
//! ones `DrivePath::load` draws from `WeightSource::generator(seed)`, so the Rust parity test
//! regenerates them in memory.

use std::path::PathBuf;
use std::process::ExitCode;

use aligndrive_config::Config;
use aligndrive_model::drive_path::{DrivePath, DrivePathShape};
use aligndrive_nn::WeightSource;

const USAGE: &str = "usage: gen_drive_path_weights --config CFG.toml --out W.safetensors";

fn main() -> ExitCode {
    let mut args = std::env::args().skip(1);
    let (mut config, mut out) = (None, None);
    while let Some(a) = args.next() {
        match (a.as_str(), args.next()) {
            ("--config", Some(v)) => config = Some(PathBuf::from(v)),
            ("--out", Some(v)) => out = Some(PathBuf::from(v)),
            _ => {
                eprintln!("{USAGE}");
                return ExitCode::from(2);
            }
        }
    }
    let (Some(config), Some(out)) = (config, out) else {
        eprintln!("{USAGE}");
        return ExitCode::from(2);
    };
    let run = || -> Result<(), String> {
        let cfg = Config::from_file(&config).map_err(|e| e.to_string())?;
        let src = WeightSource::generator(cfg.weights.seed);
        let _model = DrivePath::load(
            &src.root(),
            &DrivePathShape::new(&cfg.model, &cfg.drive_path),
        );
        let report = src.finish(false).map_err(|e| e.to_string())?;
        src.save_safetensors(&out).map_err(|e| e.to_string())?;
        println!(
            "{}: {} tensors, {} parameters (drive path, seed {})",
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
