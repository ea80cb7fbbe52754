//! Rust vs torch parity of the perception graph at `config/tiny.toml`, two consecutive frames,
//! plus the steady-state allocation check of `Perception::forward`.
//!
//! The weights are regenerated in memory from the seed in tiny.toml (the same generator that
//! `examples/gen_weights.rs` writes to disk for `tests/reference/export.py`); inputs and expected
//! outputs are the committed fixtures in `tests/fixtures/tiny/`. Every output and every per-layer
//! snapshot must match to `1e-4 × max |expected|`. Regenerate the fixtures with
//! `tests/reference/parity.sh config/tiny.toml --write-fixtures`.
//!
//! One `#[test]` only: the counting allocator is global, so nothing else may run concurrently.

#[path = "../examples/common/mod.rs"]
mod common;

use std::path::Path;

use aligndrive_config::{Config, TINY_TOML};
use aligndrive_model::perception::{OUTPUT_NAMES, Perception, PerceptionInput, PerceptionOptions};
use aligndrive_nn::WeightSource;

#[global_allocator]
static GLOBAL: common::alloc_count::Counting = common::alloc_count::Counting;

fn fixtures() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/tiny")
}

#[test]
fn tiny_two_frames_match_torch_and_steady_state_allocates_nothing() {
    let cfg = Config::from_toml_str(TINY_TOML, "config/tiny.toml").expect("tiny config");
    let rows = common::run_parity(&cfg, None, &fixtures())
        .unwrap_or_else(|e| panic!("parity run failed: {e}"));
    let bad = common::print_rows(&rows, 1e-4);
    assert_eq!(rows.len(), 2 * OUTPUT_NAMES.len());
    assert_eq!(bad, 0, "{bad} tensors above tolerance (table above)");

    // Steady state: the third and later frames allocate nothing.
    let inputs = common::read_safetensors(&fixtures().join("inputs.safetensors")).expect("inputs");
    let src = WeightSource::generator(cfg.weights.seed);
    let mut model = Perception::load_with(
        &cfg.model,
        &PerceptionOptions::from_planning(&cfg.planning),
        &src.root(),
    );
    src.finish(false).expect("weights");
    let layout = model.layout().clone();
    let mut buf = vec![0.0f32; layout.total_len()];
    let t = |k: &str| &inputs[k].f32;
    let mut run = |steps: std::ops::Range<usize>| -> Vec<usize> {
        let mut counts = Vec::new();
        for step in steps {
            let f = step.min(1);
            let input = PerceptionInput {
                images: t(&format!("f{f}.images")),
                projection: t(&format!("f{f}.projection")),
                lidar2global: t(&format!("f{f}.lidar2global")),
                timestamp: 0.5 * step as f64,
            };
            let mut out = layout.split(&mut buf).expect("layout");
            let before = common::alloc_count::allocations();
            model.forward(&input, &mut out).expect("forward");
            counts.push(common::alloc_count::allocations() - before);
        }
        counts
    };
    // With several threads faer's parallel GEMM allocates a few packing buffers per large
    // product (an aligndrive-nn/faer matter, not the graph's); a 1-thread pool runs every
    // kernel sequentially, which isolates the graph's own allocations.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let seq = pool.install(|| run(0..4));
    let par = run(4..6);
    println!("allocations per frame: 1 thread {seq:?}, default pool {par:?}");
    assert_eq!(
        seq[2..],
        [0, 0],
        "forward allocated in steady state: {seq:?}"
    );
}
