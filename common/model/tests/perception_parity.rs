//! Rust vs torch parity of the perception graph at `config/tiny.toml`, two consecutive frames
//! 0.1 s apart (the official 10 Hz, so the det bank's temporal path runs in frame 1), plus the
//! steady-state allocation check of `Perception::forward`.
//!
//! The weights are regenerated in memory from the seed in tiny.toml (the same generator that
//! `examples/gen_weights.rs` writes to disk for `tests/reference/export.py`); inputs and expected
//! outputs are the committed fixtures in `tests/fixtures/tiny/`. Every exported key must be
//! compared and match to `1e-4 × max |expected|`. Regenerate the fixtures with
//! `tests/reference/parity.sh config/tiny.toml --write-fixtures`.
//!
//! One `#[test]` only: the counting allocator is global, so nothing else may run concurrently.

use std::path::Path;

use aligndrive_config::{Config, TINY_TOML};
use aligndrive_model::perception::{OUTPUT_NAMES, Perception, PerceptionInput};
use aligndrive_nn::WeightSource;
use aligndrive_testkit::{alloc_count, perception, read_safetensors};

#[global_allocator]
static GLOBAL: alloc_count::Counting = alloc_count::Counting;

fn fixtures() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/tiny")
}

#[test]
fn tiny_two_frames_match_torch_and_steady_state_allocates_nothing() {
    let cfg = Config::from_toml_str(TINY_TOML, "config/tiny.toml").expect("tiny config");
    let inputs = read_safetensors(&fixtures().join("inputs.safetensors")).expect("inputs");
    let ts: Vec<f64> = (0..)
        .map_while(|k| inputs.get(&format!("f{k}.timestamp")).map(|t| t.f64[0]))
        .collect();
    assert!(ts.len() >= 2, "the fixtures need two frames, got {ts:?}");
    assert!(
        (ts[1] - ts[0] - 0.1).abs() < 1e-9,
        "frames must be 0.1 s apart (10 Hz): {ts:?}"
    );
    let rows = perception::run_parity(&cfg, None, &fixtures())
        .unwrap_or_else(|e| panic!("parity run failed: {e}"));
    let (table, bad) = perception::format_rows(&rows, 1e-4);
    print!("{table}");
    let outputs = rows.iter().filter(|r| !r.name.contains(".dbg.")).count();
    assert_eq!(outputs, ts.len() * OUTPUT_NAMES.len());
    println!("{} per-layer dbg tensors compared", rows.len() - outputs);
    assert_eq!(bad, 0, "{bad} tensors above tolerance (table above)");
    // Frame 1 must have used the bank's memory (else the temporal path went untested).
    let valid = read_safetensors(&fixtures().join("expected.safetensors"))
        .expect("expected")
        .get("f1.fusion.temp_valid")
        .map(|t| t.f32[0]);
    assert_eq!(valid, Some(1.0), "frame 1 ran without temporal memory");

    // Steady state: the third and later frames allocate nothing.
    let src = WeightSource::generator(cfg.weights.seed);
    let mut model = Perception::load(&src.root(), &cfg.model).expect("load");
    src.finish(false).expect("weights");
    let layout = model.layout().clone();
    let mut buf = vec![0.0f32; layout.total_len()];
    let mut run = |steps: std::ops::Range<usize>| -> Vec<usize> {
        let mut counts = Vec::new();
        for step in steps {
            let base = perception::frame_input(&inputs, step.min(1))
                .expect("inputs")
                .expect("frame");
            let input = PerceptionInput {
                timestamp: 0.1 * step as f64,
                ..base
            };
            let mut out = layout.split(&mut buf).expect("layout");
            let before = alloc_count::thread_allocations();
            model.forward(&input, &mut out).expect("forward");
            counts.push(alloc_count::thread_allocations() - before);
        }
        counts
    };
    // With several threads faer's parallel GEMM allocates a few packing buffers per large
    // product (an aligndrive-nn/faer matter, not the graph's); a 1-thread pool runs every
    // kernel sequentially, which isolates the graph's own allocations. They are counted on
    // the thread that runs the forward: the kernel pool's worker starts (and warms up, with a
    // few allocations, `matmul::warm_up_thread`) on its own schedule, which under load (qemu
    // on a busy host) fell into a steady-state step. (The default-pool line is the caller
    // thread's count; every thread of a process is counted in services/tests/allocations.rs.)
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
