//! `aligndrive augment`: planning-oriented augmentation of a recorded dataset
//! (`aligndrive_augment::run_augment`, see docs/augmentation.md).

use std::path::PathBuf;

use anyhow::Context as _;

use aligndrive_augment::{Algorithm, AugmentConfig, Preset};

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
    /// Augmentation: `official` (the released code's `generate_fake_bbox`, default) or
    /// `paper` (Algorithms 1 and 2). Overrides `algorithm` of `--config`.
    #[arg(long)]
    pub algorithm: Option<Algorithm>,
    /// Dataset preset: `b2d` (Bench2Drive, α = 0.1) or `nuscenes` (α = 0.05).
    #[arg(long, default_value = "b2d", conflicts_with = "config")]
    pub preset: Preset,
    /// A TOML augmentation config (docs/augmentation.md, "Configuration") instead of a preset.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed (default: the preset's or the config's).
    #[arg(long)]
    pub seed: Option<u64>,
}

/// Augments and prints the report.
pub fn exec(args: Args) -> anyhow::Result<()> {
    let mut cfg = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read augmentation config `{}`", path.display()))?;
            AugmentConfig::from_toml_str(&text)
                .with_context(|| format!("augmentation config `{}`", path.display()))?
        }
        None => args.preset.config(),
    };
    if let Some(a) = args.algorithm {
        cfg.algorithm = a;
    }
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    let report =
        aligndrive_augment::run_augment(&args.input, &args.output, args.figures.as_deref(), &cfg)?;
    println!("{report}");
    Ok(())
}
