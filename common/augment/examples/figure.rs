//! Draws docs/figures/augmentation.svg on seeded synthetic frames. Top row: the official
//! augmentation (default algorithm), one panel per geometry (rear-side, close crossing, far
//! crossing). Middle row: the official 2 Hz branch, one panel per geometry of its own car.
//! Bottom row: the paper's Algorithms 1 and 2 (a non-threatening insertion, a threatening one
//! relabelled with the paper's β, one whose β had to be refined).
//!
//! `cargo run -p aligndrive-augment --example figure [OUT_DIR]`

use std::path::PathBuf;

use aligndrive_augment::figure::{compose_grid, render_2hz_svg, render_svg};
use aligndrive_augment::synth::{SynthConfig, synth_frame};
use aligndrive_augment::{AugmentConfig, Geometry, RelabelKind, Role, augment_frame};

/// The first frame (from id 0) whose augmentation `pick` accepts, drawn by `render_svg`.
fn find(
    synth: &SynthConfig,
    cfg: &AugmentConfig,
    pick: impl Fn(&aligndrive_augment::AugmentedFrame) -> bool,
) -> Option<String> {
    find_drawn(synth, cfg, |f, a| pick(a).then(|| render_svg(f, a)))
}

/// The first frame (from id 0) that `draw` draws.
fn find_drawn(
    synth: &SynthConfig,
    cfg: &AugmentConfig,
    draw: impl Fn(&aligndrive_augment::GtFrame, &aligndrive_augment::AugmentedFrame) -> Option<String>,
) -> Option<String> {
    (0..10_000).find_map(|id| {
        let f = synth_frame(synth, id);
        // Readable panels: a moving ego.
        if f.travel_m(15) < 12.0 {
            return None;
        }
        let a = augment_frame(&f, cfg).expect("synthetic frames are valid");
        draw(&f, &a)
    })
}

/// Draws docs/figures/augmentation.svg on seeded synthetic frames.
#[derive(Debug, clap::Parser)]
struct Args {
    /// Output directory (default: the repository's `docs/figures`).
    out_dir: Option<PathBuf>,
}

fn main() -> std::io::Result<()> {
    let args: Args = clap::Parser::parse();
    let out = args
        .out_dir
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../docs/figures"));
    let synth = SynthConfig {
        seed: 5,
        stationary_fraction: 0.0,
        ..SynthConfig::default()
    };
    let official = AugmentConfig {
        insert_probability: 1.0,
        ..AugmentConfig::default()
    };
    let paper = AugmentConfig {
        insert_probability: 1.0,
        ..AugmentConfig::paper()
    };
    let mut panels = Vec::new();
    // Official: a relabelled (stopping) target for the threatening geometries (the rear-side
    // car starts within 5 m of the ego's corners, so its ego usually creeps 0.1 m), the far
    // one kept.
    for (geometry, stopped) in [
        (Geometry::RearSide, true),
        (Geometry::CloseCrossing, true),
        (Geometry::FarCrossing, false),
    ] {
        panels.extend(find(&synth, &official, |a| {
            a.outcome.official().is_some_and(|o| {
                o.plan.car.geometry == geometry
                    && o.plan.defensive.kept != stopped
                    && (!stopped || geometry == Geometry::RearSide || o.plan.safe.distance_m > 3.0)
            })
        }));
    }
    // The 2 Hz branch: its own car, one panel per geometry, a stopping target where it has one.
    for (geometry, stopped) in [
        (Geometry::RearSide, true),
        (Geometry::CloseCrossing, true),
        (Geometry::FarCrossing, false),
    ] {
        panels.extend(find_drawn(&synth, &official, |f, a| {
            let o = a.outcome.official()?;
            (o.two_hz.car.geometry == geometry && o.two_hz.targets.defensive.kept != stopped)
                .then(|| render_2hz_svg(f, a))
                .flatten()
        }));
    }
    for (role, kind) in [
        (Role::NonThreatening, RelabelKind::Unchanged),
        (Role::Threatening, RelabelKind::PaperScale),
        (Role::Threatening, RelabelKind::Refined),
    ] {
        panels.extend(find(&synth, &paper, |a| {
            a.outcome.insertion().is_some_and(|i| {
                i.agent.plan.role == role
                    && i.relabel == kind
                    && (role == Role::NonThreatening || i.beta <= 0.8)
                    && (kind != RelabelKind::Refined
                        || (i.beta >= 0.3 && i.beta_paper - i.beta >= 0.1))
            })
        }));
    }
    std::fs::create_dir_all(&out)?;
    let path = out.join("augmentation.svg");
    std::fs::write(&path, compose_grid(&panels, 3))?;
    println!("wrote {} ({} panels)", path.display(), panels.len());
    Ok(())
}
