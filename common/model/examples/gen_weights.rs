//! Writes the deterministic generated checkpoint of the whole graph — `img_backbone.*`,
//! `img_neck.*`, `head.det_head.*`, `head.map_head.*`, `head.fusion_model.*`,
//! `head.motion_plan_head.*`, `head.longitudinal_head.*` — under the official names and shapes,
//! to one safetensors file (at `config/default.toml`: the released checkpoint's tensor set).
//!
//! `cargo run --release -p aligndrive-model --example gen_weights -- --config config/tiny.toml
//! --out /tmp/w.safetensors` (seed from `[weights].seed`; stands in for `aligndrive
//! gen-weights` until the launcher has it).
//!
//! Every part is built against one `WeightSource::generator(seed)` from the checkpoint root
//! (`aligndrive_testkit::load_graph` on `aligndrive_model::graph::Graph::load`: `Perception::load`, `DrivePath::load`, `LongitudinalHead::load`, then
//! a strict `finish`); the generator is deterministic by name. Every torch reference export
//! loads its part from this one file (`tests/reference/export*.py`).

use std::path::PathBuf;
use std::process::ExitCode;

use aligndrive_config::Config;

/// Writes the generated checkpoint of the whole graph.
#[derive(Debug, clap::Parser)]
struct Args {
    /// Configuration (its `[weights].seed` and model sizes).
    #[arg(long)]
    config: PathBuf,
    /// The safetensors file to write.
    #[arg(long)]
    out: PathBuf,
}

fn main() -> ExitCode {
    let Args { config, out } = clap::Parser::parse();
    let run = || -> Result<(), String> {
        let cfg = Config::from_file(&config).map_err(|e| e.to_string())?;
        let g = aligndrive_testkit::load_graph(&cfg, None)?;
        g.source.save_safetensors(&out).map_err(|e| e.to_string())?;
        println!(
            "{}: {} tensors, {} parameters (whole graph, seed {})",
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
