//! `aligndrive check-weights`: strict validation of the configuration's weights against the
//! whole graph (every stage).

use std::path::PathBuf;

/// Arguments of `check-weights`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Configuration file (default: the embedded paper configuration).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// Builds every stage against the weights and prints the one error listing every problem.
pub fn exec(args: Args) -> anyhow::Result<()> {
    let cfg = crate::load_config(args.config.as_deref())?;
    let r = crate::weights::check(&cfg)?;
    println!(
        "weights OK ({}): {} tensors, {} parameters{}",
        crate::weights::describe(&cfg),
        r.tensors,
        r.parameters,
        if r.unexpected.is_empty() {
            String::new()
        } else {
            format!(", {} unused tensors allowed", r.unexpected.len())
        }
    );
    Ok(())
}
