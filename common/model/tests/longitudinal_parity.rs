//! Parity of the longitudinal head with the torch reference
//! (`tests/reference/aligndrive_ref/longitudinal.py`, fixtures written by
//! `tests/reference/export_longitudinal.py`) on the tiny fixtures over two frames: every
//! exported key is compared (an exported key this test cannot produce is a failure), including
//! the outputs with both quirk switches on "fixed" (`f{k}.fixed.long.*`), floats
//! within `1e-4 · max|expected|`, indices and the light state exactly; plus the steady-state
//! allocation check of `LongitudinalHead::forward`.
//!
//! The weights are regenerated in memory from tiny.toml's seed (the generator is deterministic
//! by name, as `examples/gen_weights.rs` writes them for the reference).
//! Regenerate the fixtures:
//! `cargo run --release -p aligndrive-model --example gen_weights -- --config
//! config/tiny.toml --out /tmp/w.safetensors && (cd tests/reference && python
//! export_longitudinal.py --config ../../config/tiny.toml --weights /tmp/w.safetensors --out
//! ../fixtures/tiny)`.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use aligndrive_config::{AnchorSegments, Config, PathProjection};
use aligndrive_model::longitudinal::{
    LongitudinalDims, LongitudinalHead, LongitudinalInputs, LongitudinalLayout,
    LongitudinalOutputs, LongitudinalTrace,
};
use aligndrive_nn::WeightSource;
use aligndrive_testkit::planning::LONGITUDINAL_INPUTS;
use aligndrive_testkit::{alloc_count, read_f64};

#[global_allocator]
static GLOBAL: alloc_count::Counting = alloc_count::Counting;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Every tensor of a fixture file as f64 values (F32 and I64).
fn read(dir: &Path, name: &str) -> HashMap<String, (Vec<usize>, Vec<f64>)> {
    read_f64(&dir.join(name)).unwrap_or_else(|e| panic!("{e}"))
}

/// A Rust value to compare: floats, or exact integers.
enum Got {
    F(Vec<f32>),
    I(Vec<u32>),
}

fn produced(out: &LongitudinalOutputs<'_>, tr: &LongitudinalTrace) -> BTreeMap<String, Got> {
    let mut m = BTreeMap::new();
    let mut f = |k: &str, v: &[f32]| {
        m.insert(k.to_string(), Got::F(v.to_vec()));
    };
    f("long.candidates", out.candidates);
    f("long.candidates_abs", out.candidates_abs);
    f("long.scores", out.scores);
    f("long.distances", out.distances);
    f("long.anchors", out.anchors);
    f("long.agent_confidence", out.agent_confidence);
    f("long.agent_corners", out.agent_corners);
    f("long.agent_centers", out.agent_centers);
    f("dbg.agent_embed", &tr.agent_embed);
    f("dbg.agent_dist", &tr.agent_dist);
    f("dbg.map_dist", &tr.map_dist);
    f("dbg.path_embed", &tr.path_embed);
    let stages = ["ref", "cross", "map", "temporal", "ffn"];
    for (l, feats) in tr.feat.iter().enumerate() {
        for (s, v) in stages.iter().zip(feats) {
            f(&format!("dbg.layer{l}.feat_{s}"), v);
        }
        f(&format!("dbg.layer{l}.prediction"), &tr.prediction[l]);
        f(&format!("dbg.layer{l}.scores"), &tr.scores[l]);
        f(&format!("dbg.layer{l}.distance"), &tr.distance[l]);
    }
    let ints = |v: &[f32]| Got::I(v.iter().map(|&a| a as u32).collect());
    m.insert("long.agent_index".into(), ints(out.agent_index));
    m.insert("long.agent_class".into(), ints(out.agent_class));
    m.insert("long.light_state".into(), ints(out.light_state));
    m.insert("dbg.map_index".into(), Got::I(tr.map_index.clone()));
    m
}

fn input(x: &HashMap<String, (Vec<usize>, Vec<f64>)>, k: usize, name: &str) -> Vec<f32> {
    let key = format!("f{k}.{name}");
    let (_, v) = x
        .get(&key)
        .unwrap_or_else(|| panic!("input `{key}` missing"));
    v.iter().map(|&a| a as f32).collect()
}

struct Frame {
    v: Vec<Vec<f32>>,
}

impl Frame {
    fn load(x: &HashMap<String, (Vec<usize>, Vec<f64>)>, k: usize) -> Self {
        Self {
            v: LONGITUDINAL_INPUTS.iter().map(|n| input(x, k, n)).collect(),
        }
    }

    fn inputs(&self) -> LongitudinalInputs<'_> {
        let v = &self.v;
        LongitudinalInputs {
            det_anchor: &v[0],
            det_cls: &v[1],
            det_traj: &v[2],
            map_anchor: &v[3],
            map_cls: &v[4],
            map_feat: &v[5],
            map_embed: &v[6],
            drive_paths: &v[7],
            mode_feature: &v[8],
        }
    }
}

#[test]
fn longitudinal_head_matches_torch_reference_over_two_frames() {
    let compared = run_parity(
        &root().join("config/tiny.toml"),
        &root().join("tests/fixtures/tiny"),
        true,
    );
    assert!(compared >= 70, "only {compared} tensors compared");
}

/// The same comparison at another size: `LONG_PARITY_CONFIG` (a config file) and
/// `LONG_PARITY_DIR` (written by `export_longitudinal.py` with weights from
/// `gen_weights` for that config; `LONG_PARITY_CHAINED=1` when its inputs are the chained
/// graph's, as `parity.sh` writes them). Run with `--ignored`; fails if either is unset.
#[test]
#[ignore = "needs LONG_PARITY_CONFIG and LONG_PARITY_DIR (e.g. the default config, exported to /tmp)"]
fn longitudinal_parity_at_another_config() {
    let var = |k: &str| {
        std::env::var(k).unwrap_or_else(|_| panic!("{k} is not set: this check cannot run"))
    };
    let compared = run_parity(
        Path::new(&var("LONG_PARITY_CONFIG")),
        Path::new(&var("LONG_PARITY_DIR")),
        std::env::var_os("LONG_PARITY_CHAINED").is_none(),
    );
    assert!(compared >= 70, "only {compared} tensors compared");
}

/// Serialises the parity runs: the allocation counter is process-wide.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Runs both frames of the fixtures in `dir` at `config`; returns the tensors compared. With
/// `scene`, the fixtures are `export_longitudinal.py`'s synthetic scene and its facts are checked
/// too (the light states, the fixed anchors moving); the chained graph (`parity.sh`) has others.
fn run_parity(config: &Path, dir: &Path, scene: bool) -> usize {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let cfg = Config::from_file(config).expect("config");
    let src = WeightSource::generator(cfg.weights.seed);
    let dims = LongitudinalDims::from_config(&cfg.model);
    let mut head = LongitudinalHead::load(&src.root(), &cfg.longitudinal, dims).expect("head");
    src.finish(false)
        .expect("every longitudinal tensor generated");
    let fresh = head.clone();
    // The same weights with both quirk switches on "fixed" (exported as `f{k}.fixed.long.*`).
    let mut fixed_cfg = cfg.longitudinal.clone();
    fixed_cfg.anchor_segments = AnchorSegments::Fixed;
    fixed_cfg.path_projection = PathProjection::Fixed;
    let fixed_src = WeightSource::generator(cfg.weights.seed);
    let mut fixed_head =
        LongitudinalHead::load(&fixed_src.root(), &fixed_cfg, dims).expect("fixed head");

    let x = read(dir, "longitudinal_inputs.safetensors");
    let want = read(dir, "longitudinal_expected.safetensors");
    let layout = LongitudinalLayout::new(&head);
    let mut buf = vec![0.0f32; layout.len()];
    let mut out = layout.split(&mut buf).expect("layout");
    let mut tr = LongitudinalTrace::new(&head);
    let mut ftr = LongitudinalTrace::new(&head);
    let (mut bad, mut compared, mut worst) = (Vec::new(), 0usize, 0.0f64);
    let mut worst_key = String::new();
    // `LONG_PARITY_DUMP=FILE`: every compared float tensor of the Rust head, for offline
    // analysis (e.g. against a float64 run of the reference).
    let mut dumped: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    let mut frames = Vec::new();
    for k in 0..2 {
        let fr = Frame::load(&x, k);
        head.forward_traced(&fr.inputs(), &mut out, Some(&mut tr))
            .expect("forward");
        let mut got = produced(&out, &tr);
        let mut fbuf = vec![0.0f32; layout.len()];
        let mut fout = layout.split(&mut fbuf).expect("layout");
        fixed_head
            .forward_traced(&fr.inputs(), &mut fout, Some(&mut ftr))
            .expect("fixed forward");
        for (name, v) in produced(&fout, &ftr) {
            if name.starts_with("long.") {
                got.insert(format!("fixed.{name}"), v);
            }
        }
        let moved = fout
            .anchors
            .iter()
            .zip(out.anchors.iter())
            .fold(0.0f32, |a, (x, y)| a.max((x - y).abs()));
        assert!(
            !scene || moved > 0.1,
            "frame {k}: the fixed anchors should differ ({moved})"
        );
        let prefix = format!("f{k}.");
        for (key, (shape, exp)) in want.iter().filter(|(n, _)| n.starts_with(&prefix)) {
            let name = &key[prefix.len()..];
            let Some(g) = got.get(name) else {
                bad.push(format!("{key}: exported but not produced by the Rust head"));
                continue;
            };
            compared += 1;
            if let Got::F(v) = g {
                dumped.push((key.clone(), shape.clone(), v.clone()));
            }
            match g {
                Got::I(v) => {
                    let e: Vec<u32> = exp.iter().map(|&a| a as u32).collect();
                    if *v != e {
                        bad.push(format!("{key}: indices differ: rust {v:?} torch {e:?}"));
                    }
                }
                Got::F(v) => {
                    if v.len() != exp.len() {
                        bad.push(format!(
                            "{key}: {} values, expected {} {shape:?}",
                            v.len(),
                            exp.len()
                        ));
                        continue;
                    }
                    let scale = exp.iter().fold(0.0f64, |a, b| a.max(b.abs())).max(1e-12);
                    let err = v
                        .iter()
                        .zip(exp)
                        .fold(0.0f64, |a, (r, t)| a.max((f64::from(*r) - t).abs()));
                    let rel = err / scale;
                    if rel > worst {
                        worst = rel;
                        worst_key = key.clone();
                    }
                    println!("{key:40} max|err| {err:.3e}  rel {rel:.3e}");
                    if rel > 1e-4 {
                        bad.push(format!(
                            "{key}: max|err| {err:.3e} = {rel:.3e} of max|expected|"
                        ));
                    }
                }
            }
        }
        frames.push(fr);
    }
    println!("{compared} tensors compared, worst relative error {worst:.3e} ({worst_key})");
    if let Some(path) = std::env::var_os("LONG_PARITY_DUMP") {
        let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = dumped
            .into_iter()
            .map(|(n, s, v)| (n, s, v.iter().flat_map(|x| x.to_le_bytes()).collect()))
            .collect();
        let views = bytes.iter().map(|(n, s, b)| {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                .expect("dump view");
            (n.clone(), view)
        });
        safetensors::tensor::serialize_to_file(views, None, Path::new(&path)).expect("dump");
    }
    assert!(bad.is_empty(), "parity failures:\n{}", bad.join("\n"));
    if scene {
        // The scene: a light ahead in frame 0 (state 1), none in range in frame 1; the
        // sub-threshold agent is zeroed (all corners at the origin).
        assert_eq!(want["f0.long.light_state"].1, [1.0]);
        assert_eq!(want["f1.long.light_state"].1, [0.0]);
    }

    // Steady state: a repeated frame on a warmed clone must not grow any buffer. Run on a
    // one-thread pool: with more threads rayon's cross-thread job injection inside the nn
    // kernels allocates (about 40 per frame with 2 threads), the head itself never does.
    // Counted on the thread that runs the forward (see perception_parity.rs: the kernel
    // pool's worker warms up on its own schedule).
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("one-thread pool");
    let steady = pool.install(|| {
        let mut h = fresh;
        let mut b = vec![0.0f32; layout.len()];
        let Ok(mut o) = layout.split(&mut b) else {
            panic!("layout");
        };
        h.forward(&frames[0].inputs(), &mut o).expect("forward");
        h.forward(&frames[1].inputs(), &mut o).expect("forward");
        let before = alloc_count::thread_allocations();
        h.forward(&frames[1].inputs(), &mut o).expect("forward");
        alloc_count::thread_allocations() - before
    });
    println!("steady-state forward made {steady} heap allocations");
    assert_eq!(steady, 0, "steady-state forward allocated");
    compared
}
