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

/// Largest `max |bf16 − fp32| / max(max |fp32|, SCALE_FLOOR)` allowed for any real-valued
/// output (over the rows both runs selected, for the longitudinal head's agents). bf16 rounds
/// each input of every conv and large linear by ≤ 2⁻⁹ relative; measured at tiny: 2.3e-2 at
/// most (`det.final_embed`), most outputs below 5e-3 (the printed table; the docs list it).
const REL_BOUND: f32 = 5e-2;
/// The smallest scale an output's error is taken relative to: the mode logits of generated
/// weights hover near zero (`path.logits` peaks at 3e-2 at tiny, where its bf16 error is
/// 1.6e-3), and an error relative to such a peak says nothing about the model.
const SCALE_FLOOR: f32 = 0.1;
/// Largest share of the longitudinal head's selected agents (over the frames) that bf16 may
/// replace by others: its top-k over generated, near-equal confidences can break a tie the
/// other way (at tiny none is replaced, two swap places; at default more, see the docs). The
/// agents' rows are compared agent by agent (matched by index).
const MAX_RESELECTED: f32 = 0.1;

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
    let agents = rows
        .iter()
        .find(|r| r.name == "long.agent_index")
        .expect("long.agent_index");
    assert!(
        agents.max_ref > 0.0,
        "the longitudinal head selected no agent"
    );
    let picks = cfg.longitudinal.agents_top_k * frames.len();
    assert!(
        agents.unmatched as f32 <= MAX_RESELECTED * picks as f32,
        "bf16 replaced {} of the longitudinal head's {picks} selected agents",
        agents.unmatched
    );
    for r in &rows {
        assert!(r.max_abs.is_finite(), "{}: non-finite bf16 error", r.name);
        let err = r.aligned_abs.unwrap_or(r.max_abs);
        if r.discrete {
            // Indices and classes over the agents both runs selected, the light state: exact.
            assert_eq!(err, 0.0, "{}: bf16 changed an integer output", r.name);
            continue;
        }
        let rel = err / r.max_ref.max(SCALE_FLOOR);
        assert!(
            rel <= REL_BOUND,
            "{}: bf16 relative error {rel:.3e}",
            r.name
        );
    }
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
                let before = alloc_count::thread_allocations();
                model.forward(&input, &mut out).expect("forward");
                alloc_count::thread_allocations() - before
            })
            .collect()
    };
    // A 1-thread pool isolates the graph's own allocations (faer's parallel GEMM allocates
    // packing buffers; see perception_parity.rs), counted on the thread that runs the forward.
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
