//! `aligndrive augment`: planning-oriented augmentation of a recorded dataset
//! (`aligndrive_augment::run_augment`, see docs/augmentation.md).

use std::path::PathBuf;

use aligndrive_augment::Preset;

/// Arguments of `augment`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Input frames (safetensors, layout in docs/augmentation.md).
    #[arg(long)]
    pub input: PathBuf,
    /// Output file (the input plus the `aug_*` record).
    #[arg(long)]
    pub output: PathBuf,
    /// Directory for one SVG figure per frame.
    #[arg(long)]
    pub figures: Option<PathBuf>,
    /// Dataset preset: `b2d` (Bench2Drive, α = 0.1) or `nuscenes` (α = 0.05).
    #[arg(long, default_value = "b2d")]
    pub preset: Preset,
    /// Seed (default: the preset's).
    #[arg(long)]
    pub seed: Option<u64>,
}

/// Augments and prints the report.
pub fn exec(args: Args) -> anyhow::Result<()> {
    let mut cfg = args.preset.config();
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    let report =
        aligndrive_augment::run_augment(&args.input, &args.output, args.figures.as_deref(), &cfg)?;
    println!("{report}");
    Ok(())
}
