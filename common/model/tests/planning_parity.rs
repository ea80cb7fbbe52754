//! Parity of the planning graph with the torch reference (`tests/reference/export_planning.py`)
//! on the tiny fixtures over two consecutive frames: every float output (paths, path scores,
//! final path features, agent corners/embeddings, displacements per path and anchor and their
//! scores, the rescored logits, the trajectory, the displacement, the control command) within
//! `1e-4 · max|expected|`, every index and flag (agents, path, anchor, collisions, all_collide,
//! stopped) exact; plus the steady-state allocation check of `Planner::forward`.
//!
//! The planning inputs are the torch perception reference's outputs for the same two frames as
//! `perception_parity.rs` (`tests/fixtures/tiny/{inputs,expected}.safetensors`): one scene,
//! perception → planning. Frame 0 has agents on every speed profile of the selected path (all
//! collide → `stop`), frame 1 on the three fastest only (rescore to −999, anchor 1 selected).
//! The weights are regenerated in memory from tiny.toml's seed, perception and planning against
//! one generator exactly as `examples/gen_weights.rs` writes the checkpoint for the reference.
//!
//! Regenerate every tiny fixture: `tests/reference/parity.sh config/tiny.toml --write-fixtures`.

#[path = "../examples/common/mod.rs"]
mod common;

use std::path::PathBuf;

use aligndrive_config::Config;
use aligndrive_model::planning::{HEAD_PREFIX, PidController, Planner, PlanningBuffers};
use aligndrive_nn::WeightSource;
use common::planning::{PlanningFixtures, run_planning_parity};

#[global_allocator]
static GLOBAL: common::alloc_count::Counting = common::alloc_count::Counting;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

#[test]
fn planning_matches_torch_reference_over_two_frames() {
    let cfg = Config::from_file(&root().join("config/tiny.toml")).expect("tiny config");
    // The whole graph from one generator (what gen_weights saves and the reference loads).
    let mut g = common::load_graph(&cfg, None).expect("generated weights are complete");

    // Planning alone from a fresh generator gives the same tensors: the generator is
    // deterministic by name, so the shared tensors do not depend on which stage asked first
    // (a planning process that generates its own weights matches the one checkpoint).
    let alone = WeightSource::generator(cfg.weights.seed);
    Planner::from_config(&cfg, &alone.root().pp(HEAD_PREFIX)).expect("planner");
    alone.finish(false).expect("planning weights");
    let both: std::collections::HashMap<String, (Vec<usize>, Vec<f32>)> = g
        .source
        .resolved_tensors()
        .into_iter()
        .map(|(n, s, v)| (n, (s, v)))
        .collect();
    for (name, shape, values) in alone.resolved_tensors() {
        let (s, v) = both
            .get(&name)
            .unwrap_or_else(|| panic!("`{name}` missing from the combined checkpoint"));
        assert!(
            *s == shape && *v == values,
            "`{name}`: planning-only generation differs from the combined checkpoint"
        );
    }

    let fx = PlanningFixtures::open(&root().join("tests/fixtures/tiny")).expect("fixtures");
    assert_eq!(fx.frames(), 2, "two frames");
    let planner_at_start = g.planner.clone();
    let rows = run_planning_parity(&cfg, &mut g.planner, &fx).expect("planning parity run");
    let bad = common::print_rows(&rows, 1e-4);
    assert_eq!(
        bad, 0,
        "{bad} planning outputs above tolerance (table above)"
    );
    let worst = rows
        .iter()
        .filter(|r| !r.exact)
        .map(common::Row::rel)
        .fold(0.0f32, f32::max);
    println!("worst relative error {worst:.3e}");
    // The scene exercises both selection branches (see the module docs).
    let want = |n: &str| fx.expected[n].f32.clone();
    assert_eq!(want("f0.select.all_collide"), [1.0], "frame 0: all collide");
    let col1 = want("f1.dbg.select.collide");
    assert!(
        col1.contains(&1.0) && col1.contains(&0.0),
        "frame 1: some profiles collide, some do not ({col1:?})"
    );

    // Allocations: the first frames grow the scratch buffers; frame 1 once more (on a clone, so
    // the memory stays as it was) must not grow any planning buffer.
    let mut p = planner_at_start;
    let mut buf = PlanningBuffers::new(p.dims());
    let mut pid = PidController::new(&cfg.planning.pid);
    let (x0, _) = fx.frame(0).expect("frame 0");
    let (x1, speed) = fx.frame(1).expect("frame 1");
    let before = common::alloc_count::allocations();
    p.forward(&x0, &mut buf.view()).expect("forward");
    println!(
        "f0: forward made {} heap allocations",
        common::alloc_count::allocations() - before
    );
    p.forward(&x1, &mut buf.view()).expect("forward");
    let mut again = p.clone();
    let mut b2 = buf.clone();
    let before = common::alloc_count::allocations();
    again.forward(&x1, &mut b2.view()).expect("forward");
    let steady = common::alloc_count::allocations() - before;
    println!("f1: repeated forward made {steady} heap allocations");
    // What remains (3 with RAYON_NUM_THREADS=1, ~30 with 2 threads) comes from rayon's
    // cross-thread job injection inside the nn kernels, not from planning buffers.
    assert!(
        steady < 64,
        "steady-state forward made {steady} allocations"
    );
    let before = common::alloc_count::allocations();
    pid.step(&b2.displacement, &b2.path, speed);
    assert_eq!(
        common::alloc_count::allocations(),
        before,
        "PID step allocated"
    );
}
