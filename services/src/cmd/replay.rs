//! `aligndrive replay`: re-runs one stage on a recording and compares its outputs with the
//! recorded ones (`crate::replay`); exits non-zero on a difference beyond the tolerance.

use std::path::PathBuf;

use aligndrive_record::{Recording, Tolerance};

use crate::replay::ReplayStage;

/// Arguments of `replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The recording (`run --record`, `record`); the first part of a rotated one.
    #[arg(long)]
    pub input: PathBuf,
    /// The stage to re-run.
    #[arg(long, value_enum)]
    pub stage: ReplayStage,
    /// Configuration (and through it the weights) to replay with (default: the recorded one).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Absolute tolerance of float tensors.
    #[arg(long, default_value_t = Tolerance::default().abs)]
    pub abs_tol: f32,
    /// Relative tolerance of float tensors.
    #[arg(long, default_value_t = Tolerance::default().rel)]
    pub rel_tol: f32,
}

/// Replays, prints the per-tensor table, fails on a difference.
pub fn exec(args: Args) -> anyhow::Result<()> {
    let rec = Recording::open(&args.input)?;
    let cfg = crate::replay::recorded_config(&rec, args.config.as_deref())?;
    let tol = Tolerance {
        abs: args.abs_tol,
        rel: args.rel_tol,
    };
    let r = crate::replay::replay(&rec, &cfg, args.stage, tol)?;
    println!(
        "replay of {:?} on {} ({}; {} outputs not computed in the run, {} held commands)",
        args.stage,
        args.input.display(),
        crate::weights::describe(&cfg),
        r.not_computed,
        r.idle
    );
    println!("{}", r.comparison);
    anyhow::ensure!(
        r.comparison.passed(),
        "the replayed {:?} differs from the recording",
        args.stage
    );
    Ok(())
}
