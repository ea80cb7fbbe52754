//! Rust vs torch parity of the perception graph on exported fixtures.
//!
//! `cargo run --release -p aligndrive-model --example parity -- --config CFG --fixtures DIR
//! [--weights W.safetensors] [--tol 1e-4] [--dump RUST.safetensors]`: prints the max abs and relative error of every output
//! of every frame and exits non-zero if any exceeds `tol` × max |expected|.

mod common;

use std::path::PathBuf;
use std::process::ExitCode;

use aligndrive_config::Config;

fn main() -> ExitCode {
    let mut args = std::env::args().skip(1);
    let (mut config, mut fixtures, mut weights, mut dump, mut tol) =
        (None, None, None, None, 1e-4f32);
    while let Some(a) = args.next() {
        let mut val = || args.next().ok_or_else(|| format!("{a} needs a value"));
        let r: Result<(), String> = match a.as_str() {
            "--config" => val().map(|v| config = Some(PathBuf::from(v))),
            "--fixtures" => val().map(|v| fixtures = Some(PathBuf::from(v))),
            "--weights" => val().map(|v| weights = Some(PathBuf::from(v))),
            "--dump" => val().map(|v| dump = Some(PathBuf::from(v))),
            "--tol" => val().and_then(|v| {
                v.parse()
                    .map(|t| tol = t)
                    .map_err(|e| format!("--tol: {e}"))
            }),
            other => Err(format!("unknown argument `{other}`")),
        };
        if let Err(e) = r {
            eprintln!(
                "error: {e}\nusage: parity --config CFG --fixtures DIR [--weights W] [--tol T]"
            );
            return ExitCode::from(2);
        }
    }
    let (Some(config), Some(fixtures)) = (config, fixtures) else {
        eprintln!("usage: parity --config CFG --fixtures DIR [--weights W] [--tol T]");
        return ExitCode::from(2);
    };
    let cfg = match Config::from_file(&config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let t0 = std::time::Instant::now();
    match common::run_parity_dump(&cfg, weights.as_deref(), &fixtures, dump.as_deref()) {
        Ok(rows) => {
            let bad = common::print_rows(&rows, tol);
            println!(
                "{} tensors, {bad} above tolerance {tol:e} ({:.1} s)",
                rows.len(),
                t0.elapsed().as_secs_f32()
            );
            if bad == 0 {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            }
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
