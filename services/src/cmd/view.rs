//! `aligndrive view`: the bird's-eye picture of one recorded frame (`aligndrive_record::bev`).

use std::path::PathBuf;

use aligndrive_record::Recording;

/// Arguments of `view`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The recording (`run --record`, `record`).
    #[arg(long)]
    pub input: PathBuf,
    /// The camera frame to draw (default: the last planned one).
    #[arg(long)]
    pub frame: Option<u64>,
    /// The picture to write (SVG, or PNG with `--png`).
    #[arg(long)]
    pub out: PathBuf,
    /// Write PNG (rasterised with resvg) instead of SVG.
    #[arg(long)]
    pub png: bool,
}

/// Draws the frame.
pub fn exec(args: Args) -> anyhow::Result<()> {
    let rec = Recording::open(&args.input)?;
    let scenes = rec.frame_scenes()?;
    let scene = match args.frame {
        Some(n) => scenes.iter().find(|s| s.frame_id == n).ok_or_else(|| {
            let have: Vec<String> = scenes.iter().map(|s| s.frame_id.to_string()).collect();
            anyhow::anyhow!(
                "{} holds no plan of frame {n}; planned frames: {}",
                args.input.display(),
                if have.is_empty() {
                    "none".into()
                } else {
                    have.join(", ")
                }
            )
        })?,
        None => scenes
            .last()
            .ok_or_else(|| anyhow::anyhow!("{} holds no planned frame", args.input.display()))?,
    };
    let svg = aligndrive_record::bev::to_svg(scene);
    let bytes = if args.png {
        aligndrive_record::bev::to_png(&svg)?
    } else {
        svg.into_bytes()
    };
    std::fs::write(&args.out, bytes).map_err(|e| anyhow::anyhow!("{}: {e}", args.out.display()))?;
    println!("frame {} -> {}", scene.frame_id, args.out.display());
    Ok(())
}
