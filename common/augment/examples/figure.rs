//! Draws docs/figures/augmentation.svg: two non-threatening insertions (top row) and two
//! threatening ones (bottom row: one relabelled with the paper's β, one whose β had to be
//! refined), on seeded synthetic frames, like the paper's augmentation figure.
//!
//! `cargo run -p aligndrive-augment --example figure [OUT_DIR]`

use std::path::PathBuf;

use aligndrive_augment::figure::{compose_grid, render_svg};
use aligndrive_augment::synth::{SynthConfig, synth_frame};
use aligndrive_augment::{AugmentConfig, RelabelKind, Role, augment_frame};

fn main() -> std::io::Result<()> {
    let out = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../docs/figures"));
    let cfg = AugmentConfig {
        insert_probability: 1.0,
        ..AugmentConfig::bench2drive()
    };
    let synth = SynthConfig {
        seed: 5,
        stationary_fraction: 0.0,
        ..SynthConfig::default()
    };
    // Wanted panels, in grid order.
    let wanted = [
        (Role::NonThreatening, RelabelKind::Unchanged),
        (Role::NonThreatening, RelabelKind::Unchanged),
        (Role::Threatening, RelabelKind::PaperScale),
        (Role::Threatening, RelabelKind::Refined),
    ];
    let mut panels = vec![None; wanted.len()];
    for id in 0..10_000 {
        let f = synth_frame(&synth, id);
        // Readable panels: a moving ego, a visible relabel.
        if f.travel_m(15) < 12.0 {
            continue;
        }
        let a = augment_frame(&f, &cfg).expect("synthetic frames are valid");
        let Some(ins) = a.outcome.insertion() else {
            continue;
        };
        if ins.agent.plan.role == Role::Threatening && ins.beta > 0.8 {
            continue;
        }
        // Show a refinement that visibly differs from the paper's β.
        if ins.relabel == RelabelKind::Refined
            && (ins.beta < 0.3 || ins.beta_paper - ins.beta < 0.1)
        {
            continue;
        }
        let key = (ins.agent.plan.role, ins.relabel);
        if let Some(k) = (0..wanted.len()).find(|&k| panels[k].is_none() && wanted[k] == key) {
            panels[k] = Some(render_svg(&f, &a));
        }
        if panels.iter().all(Option::is_some) {
            break;
        }
    }
    let panels: Vec<String> = panels.into_iter().flatten().collect();
    std::fs::create_dir_all(&out)?;
    let path = out.join("augmentation.svg");
    std::fs::write(&path, compose_grid(&panels, 2))?;
    println!("wrote {} ({} panels)", path.display(), panels.len());
    Ok(())
}
