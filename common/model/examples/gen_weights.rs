//! Writes the deterministic generated checkpoint of the perception part of the graph —
//! `img_backbone.*`, `img_neck.*`, `head.det_head.*`, `head.map_head.*` and the fusion's
//! `agent_cross_map` (+ norm) — under the official names, to one safetensors file.
//!
//! `cargo run --release -p aligndrive-model --example gen_weights -- --config config/tiny.toml
//! --out /tmp/w.safetensors` (seed from `[weights].seed`; stands in for `aligndrive
//! gen-weights` until the launcher has it).
//!
//! Every part is built against one `WeightSource::generator(seed)` from the checkpoint root
//! (`Perception::load(&root, &cfg.model)`; the drive-path and longitudinal parts add their
//! `load(&root, cfg)` in `common::load_graph`); the generator is deterministic by name. The torch
//! reference loads its part from this one file (`tests/reference/export.py`).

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
            "{}: {} tensors, {} parameters (perception, seed {})",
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
