//! `model.precision = "bf16"` against fp32 at `config/tiny.toml`: the whole graph (perception
//! → drive path → longitudinal) built twice from the config's generated weights, run on the
//! two fixture frames (`tests/fixtures/tiny/inputs.safetensors`, the second one with the det
//! bank's temporal path), every output's largest error printed and bounded; then the bf16
//! perception's steady state must allocate nothing.
//!
//! The same table at any configuration: `cargo run --release -p aligndrive-model --example
//! bf16_accuracy -- --config config/default.toml`.
//!
//! One `#[test]` only: the counting allocator is global, so nothing else may run concurrently.

use std::path::Path;

use aligndrive_config::{Config, Precision, TINY_TOML};
use aligndrive_model::perception::Perception;
use aligndrive_nn::WeightSource;
use aligndrive_nn::precision::bf16_kernel;
use aligndrive_testkit::alloc_count;
use aligndrive_testkit::precision::{compare_precisions, fixture_frames, format_error_rows};

#[global_allocator]
static GLOBAL: alloc_count::Counting = alloc_count::Counting;

/// Largest `max |bf16 − fp32| / max |fp32|` allowed for any real-valued output. bf16 rounds
/// each input of every conv by ≤ 2⁻⁹ relative; measured at tiny: 2.5e-2 at most
/// (`det.final_embed`), most outputs below 5e-3 (the printed table; the docs list it).
const REL_BOUND: f32 = 5e-2;

#[test]
fn tiny_bf16_outputs_stay_close_to_fp32_and_steady_state_allocates_nothing() {
    let cfg = Config::from_toml_str(TINY_TOML, "config/tiny.toml").expect("tiny config");
    if bf16_kernel().is_none() {
        eprintln!(
            "bf16_accuracy: THIS CPU HAS NO bf16 KERNEL (x86-64 without AVX512-BF16): bf16 \
             runs as fp32 here, so the comparison below is fp32 against fp32"
        );
    }
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/tiny");
    let frames = fixture_frames(&fixtures.join("inputs.safetensors")).expect("fixture frames");
    assert!(
        frames.len() >= 2,
        "the fixture holds {} frame(s)",
        frames.len()
    );
    let rows = compare_precisions(&cfg, &frames).expect("both graphs run");
    println!(
        "bf16 vs fp32 at tiny, {} frames:\n{}",
        frames.len(),
        format_error_rows(&rows)
    );
    assert!(rows.len() > 40, "only {} outputs compared", rows.len());
    let bf16_on = bf16_kernel().is_some();
    let mut moved = 0;
    for r in &rows {
        assert!(r.max_abs.is_finite(), "{}: non-finite bf16 error", r.name);
        if r.discrete {
            // Indices, classes, the light state: a rounding could flip a near-tie of a top-k
            // or an argmax; at tiny none does (checked below).
            moved += usize::from(r.max_abs > 0.0);
            continue;
        }
        assert!(
            r.rel() <= REL_BOUND,
            "{}: bf16 relative error {:.3e}",
            r.name,
            r.rel()
        );
    }
    assert_eq!(moved, 0, "bf16 changed an integer output (a selection)");
    if bf16_on {
        let features = rows
            .iter()
            .find(|r| r.name == "features")
            .expect("features");
        // The run really was bf16: the FPN maps differ from fp32 (by roundings).
        assert!(
            features.rel() > 1e-4,
            "features identical to fp32: bf16 did not run"
        );
    }

    // Steady state of the bf16 perception: the third and later frames allocate nothing.
    let mut bcfg = cfg.clone();
    bcfg.model.precision = Precision::Bf16;
    let src = WeightSource::generator(bcfg.weights.seed);
    let mut model = Perception::load(&src.root(), &bcfg.model).expect("load");
    src.finish(false).expect("weights");
    let layout = model.layout().clone();
    let mut buf = vec![0.0f32; layout.total_len()];
    let mut run = |steps: std::ops::Range<usize>| -> Vec<usize> {
        steps
            .map(|step| {
                let mut input = frames[step.min(1)].input();
                input.timestamp = 0.1 * step as f64;
                let mut out = layout.split(&mut buf).expect("layout");
                let before = alloc_count::allocations();
                model.forward(&input, &mut out).expect("forward");
                alloc_count::allocations() - before
            })
            .collect()
    };
    // A 1-thread pool isolates the graph's own allocations (faer's parallel GEMM allocates
    // packing buffers; see perception_parity.rs).
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let seq = pool.install(|| run(0..4));
    println!("bf16 allocations per frame (1 thread): {seq:?}");
    assert_eq!(
        seq[2..],
        [0, 0],
        "bf16 forward allocated in steady state: {seq:?}"
    );
}
