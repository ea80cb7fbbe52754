//! `aligndrive gen-weights`: the whole graph's generated checkpoint.

use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `gen-weights`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Configuration file (default: the embedded paper configuration).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Output `.safetensors` file.
    #[arg(long)]
    pub out: PathBuf,
}

/// Generates every stage's tensors from `[weights].seed`, validates the graph, writes.
pub fn exec(args: Args) -> anyhow::Result<()> {
    let cfg = crate::load_config(args.config.as_deref())?;
    let t0 = Instant::now();
    let r = crate::weights::generate(&cfg, &args.out)?;
    println!(
        "{}: {} tensors, {} parameters (seed {}), {:.1} s",
        args.out.display(),
        r.tensors,
        r.parameters,
        cfg.weights.seed,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
