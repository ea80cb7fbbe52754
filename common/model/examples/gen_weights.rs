//! Writes the deterministic generated checkpoint of the whole graph — perception **and**
//! planning — to one safetensors file.
//!
//! `cargo run --release -p aligndrive-model --example gen_weights -- --config config/tiny.toml
//! --out /tmp/w.safetensors` (seed from `[weights].seed`; stands in for `aligndrive
//! gen-weights` until the launcher has it).
//!
//! Both stages are built against one `WeightSource::generator(seed)`: the generator is
//! deterministic by name, so a tensor both stages request (the shared `layers.i` norm/FFN, the
//! shared `fc_before`/`fc_after`) is generated once and stored once. The torch reference loads
//! its subsets from this one file (`export.py`, `export_planning.py`: strict within each
//! module's own key set, the other stage's tensors allowed).

mod common;

use std::path::PathBuf;
use std::process::ExitCode;

use aligndrive_config::Config;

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
        let g = common::load_graph(&cfg, None)?;
        g.source.save_safetensors(&out).map_err(|e| e.to_string())?;
        println!(
            "{}: {} tensors, {} parameters (perception + planning, seed {})",
            out.display(),
            g.report.tensors,
            g.report.parameters,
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
