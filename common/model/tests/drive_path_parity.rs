//! Rust vs torch parity of the drive-path predictor at `config/tiny.toml`, two frames 0.1 s apart
//! (the first without det memory, the second with it and with one frame of plan history), plus
//! the steady-state allocation check of `DrivePath::forward`.
//!
//! The weights are regenerated in memory from the seed in tiny.toml (the generator
//! `examples/gen_weights.rs` writes to disk for `tests/reference/export_drive_path.py`);
//! inputs and expected tensors are the committed fixtures
//! `tests/fixtures/tiny/drive_path_{inputs,expected}.safetensors`. Every expected key must be
//! produced and match to `1e-4 × max |expected|` (flags exactly); a key produced but not
//! expected, or expected but not produced, fails. Regenerate the fixtures with the commands in
//! `docs/drive-path.md` ("Parity").
//!
//! `ALIGNDRIVE_DP_PARITY_CONFIG=config/default.toml ALIGNDRIVE_DP_PARITY_DIR=DIR` runs the same
//! comparison on an export at another config (see docs/drive-path.md, "Parity").
//!
//! One `#[test]` only: the counting allocator is global, so nothing else may run concurrently.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use aligndrive_config::model::FPN_LEVELS;
use aligndrive_config::{Config, TINY_TOML};
use aligndrive_model::drive_path::{
    DrivePath, DrivePathInputs, DrivePathLayout, DrivePathShape, DrivePathTrace, FusionInputs,
    OUTPUT_NAMES,
};
use aligndrive_nn::{FeatureGeometry, WeightSource};
use aligndrive_testkit::planning::DRIVE_PATH_INPUTS;
use aligndrive_testkit::{alloc_count, read_f64};

#[global_allocator]
static GLOBAL: alloc_count::Counting = alloc_count::Counting;

/// The fixture directory: `tests/fixtures/tiny`, or `ALIGNDRIVE_DP_PARITY_DIR` (with
/// `ALIGNDRIVE_DP_PARITY_CONFIG`) for a run at another config, e.g. default.
fn fixtures() -> PathBuf {
    match std::env::var_os("ALIGNDRIVE_DP_PARITY_DIR") {
        Some(d) => PathBuf::from(d),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/tiny"),
    }
}

fn config() -> Config {
    match std::env::var_os("ALIGNDRIVE_DP_PARITY_CONFIG") {
        Some(p) => Config::from_file(Path::new(&p)).unwrap_or_else(|e| panic!("{e}")),
        None => Config::from_toml_str(TINY_TOML, "config/tiny.toml").expect("tiny config"),
    }
}

/// name → (shape, values as f64).
fn read(path: &Path) -> HashMap<String, (Vec<usize>, Vec<f64>)> {
    read_f64(path).unwrap_or_else(|e| panic!("{e}"))
}

/// The frame's inputs as owned f32 (and the f64 timestamp).
struct Frame {
    geometry: FeatureGeometry,
    /// The features as the perception sample holds them (channels-last, level-major).
    maps: Vec<f32>,
    t: HashMap<String, Vec<f32>>,
    timestamp: f64,
}

fn frame(cfg: &Config, inputs: &HashMap<String, (Vec<usize>, Vec<f64>)>, k: usize) -> Frame {
    let m = &cfg.model;
    let levels: Vec<(usize, usize)> = (0..FPN_LEVELS).map(|l| m.level_hw(l)).collect();
    let geometry = FeatureGeometry::new(m.cameras, m.embed_dims, &levels);
    let mut maps = vec![0.0; geometry.len()];
    let f32v = |name: &str| -> Vec<f32> {
        let (_, v) = inputs
            .get(name)
            .unwrap_or_else(|| panic!("fixture lacks input {name}"));
        v.iter().map(|&x| x as f32).collect()
    };
    // The export holds each level as the official `[Ncam, C, H_l, W_l]`.
    for (l, &(h, w)) in levels.iter().enumerate() {
        let level = f32v(&format!("f{k}.features.l{l}"));
        let n = m.embed_dims * h * w;
        for cam in 0..m.cameras {
            geometry.write_chw(&mut maps, cam, l, &level[cam * n..(cam + 1) * n]);
        }
    }
    let t = DRIVE_PATH_INPUTS
        .iter()
        .map(|n| (n.to_string(), f32v(&format!("f{k}.{n}"))))
        .chain(std::iter::once(("image_wh".to_string(), f32v("image_wh"))))
        .collect();
    let timestamp = inputs[&format!("f{k}.timestamp")].1[0];
    Frame {
        geometry,
        maps,
        t,
        timestamp,
    }
}

fn model_inputs(fr: &Frame) -> DrivePathInputs<'_> {
    let t = |n: &str| fr.t[n].as_slice();
    DrivePathInputs {
        features: fr.geometry.view(&fr.maps).expect("sized by the geometry"),
        projection: t("projection"),
        image_wh: (t("image_wh")[0], t("image_wh")[1]),
        fusion: FusionInputs {
            agent_feat: t("fusion.agent_feat"),
            agent_embed: t("fusion.agent_embed"),
            agent_dist: t("fusion.agent_dist"),
            map_feat: t("fusion.map_feat"),
            map_embed: t("fusion.map_embed"),
            map_dist: t("fusion.map_dist"),
            temp_feat: t("fusion.temp_feat"),
            temp_embed: t("fusion.temp_embed"),
            temp_dist: t("fusion.temp_dist"),
            temp_valid: t("fusion.temp_valid")[0] > 0.5,
        },
        command: t("nav.command")[0] as usize,
        tp_near: [t("nav.tp_near")[0], t("nav.tp_near")[1]],
        tp_far: [t("nav.tp_far")[0], t("nav.tp_far")[1]],
        timestamp: fr.timestamp,
    }
}

/// Everything one frame produced, under the fixture's names.
fn produced(
    k: usize,
    layout: &DrivePathLayout,
    buf: &[f32],
    cleared: bool,
    tr: &DrivePathTrace,
) -> BTreeMap<String, Vec<f32>> {
    let mut got = BTreeMap::new();
    for e in layout.entries() {
        got.insert(
            format!("f{k}.{}", e.name),
            buf[e.offset..e.offset + e.len].to_vec(),
        );
    }
    got.insert(
        format!("f{k}.history_cleared"),
        vec![if cleared { 1.0 } else { 0.0 }],
    );
    let d = |n: &str| format!("f{k}.dbg.{n}");
    got.insert(d("tp_line"), tr.tp_line.clone());
    got.insert(d("nav_embed"), tr.nav_embed.clone());
    got.insert(d("history_value"), tr.history_value.clone());
    got.insert(d("history_embed"), tr.history_embed.clone());
    for (i, l) in tr.layers.iter().enumerate() {
        let p = |n: &str| d(&format!("l{i}.{n}"));
        got.insert(p("stage0"), l.stage0.clone());
        if i > 0 {
            got.insert(p("temp_cross"), l.temp_cross.clone());
            got.insert(p("cross"), l.cross.clone());
        }
        got.insert(p("dfa"), l.dfa.clone());
        got.insert(p("feature"), l.feature.clone());
        got.insert(p("prediction"), l.prediction.clone());
        got.insert(p("cls"), l.cls.clone());
        got.insert(p("status"), l.status.clone());
        got.insert(p("anchor_embed"), l.anchor_embed.clone());
    }
    got
}

#[test]
fn tiny_two_frames_match_torch_and_steady_state_allocates_nothing() {
    let cfg = config();
    let inputs = read(&fixtures().join("drive_path_inputs.safetensors"));
    let expected = read(&fixtures().join("drive_path_expected.safetensors"));
    let shape = DrivePathShape::new(&cfg.model, &cfg.drive_path);
    let src = WeightSource::generator(cfg.weights.seed);
    let mut model = DrivePath::load(&src.root(), &shape);
    src.finish(false).expect("generated weights load strictly");
    let layout = DrivePathLayout::new(&shape);
    let mut buf = vec![0.0f32; layout.len()];

    let frames = 2;
    let mut got = BTreeMap::new();
    for k in 0..frames {
        let fr = frame(&cfg, &inputs, k);
        let mut tr = DrivePathTrace::default();
        let mut out = layout.split(&mut buf).expect("layout");
        let info = model
            .forward_traced(&model_inputs(&fr), &mut out, &mut tr)
            .unwrap_or_else(|e| panic!("frame {k}: {e}"));
        got.append(&mut produced(k, &layout, &buf, info.history_cleared, &tr));
    }

    // Every expected key produced and every produced key expected.
    let missing: Vec<_> = expected.keys().filter(|k| !got.contains_key(*k)).collect();
    let unexpected: Vec<_> = got.keys().filter(|k| !expected.contains_key(*k)).collect();
    assert!(missing.is_empty(), "expected but not produced: {missing:?}");
    assert!(
        unexpected.is_empty(),
        "produced but not in the fixture: {unexpected:?}"
    );
    assert_eq!(
        expected.len(),
        frames * (OUTPUT_NAMES.len() + 1 + 4) + frames * (9 * cfg.model.decoder_layers - 2),
        "fixture key count"
    );
    let mut bad = 0;
    let mut worst = (0.0f64, String::new());
    let mut table =
        aligndrive_table::TextTable::plain(["tensor", "max|diff|", "max|exp|", "rel", ""])
            .right_from(1);
    table.set_align(4, aligndrive_table::Align::Left);
    for (name, (shape, want)) in &expected {
        let have = &got[name];
        assert_eq!(
            have.len(),
            want.len(),
            "{name}: {} values, expected {} (shape {shape:?})",
            have.len(),
            want.len()
        );
        let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let diff = have
            .iter()
            .zip(want)
            .fold(0.0f64, |m, (a, b)| m.max((f64::from(*a) - b).abs()));
        let exact = name.ends_with("history_cleared");
        let ok = if exact {
            diff == 0.0
        } else {
            diff <= 1e-4 * scale.max(f64::MIN_POSITIVE)
        };
        let rel = diff / scale.max(f64::MIN_POSITIVE);
        table.row([
            name.clone(),
            format!("{diff:.3e}"),
            format!("{scale:.3e}"),
            format!("{rel:.1e}"),
            if ok { "" } else { "FAIL" }.to_owned(),
        ]);
        if !ok {
            bad += 1;
        }
        if !exact && rel > worst.0 {
            worst = (rel, name.clone());
        }
    }
    print!("{table}");
    println!(
        "{} tensors compared, worst relative error {:.3e} ({})",
        expected.len(),
        worst.0,
        worst.1
    );
    assert_eq!(bad, 0, "{bad} tensors above tolerance (table above)");

    // Steady state: frames after the first two allocate nothing. Measured on a one-thread rayon
    // pool: faer's multi-threaded gemm (`Par::rayon`, chosen by `aligndrive_nn::matmul` for large
    // products such as the DFA's `weights_fc`) sets up its spindle workers with ~10 heap
    // allocations per call, independent of this module (reported to the lead: an nn fix). On one
    // thread every product runs `Par::Seq`, so this checks the drive path's own buffers,
    // counted on the thread that runs them (see perception_parity.rs).
    let frs: Vec<Frame> = (0..frames).map(|k| frame(&cfg, &inputs, k)).collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("one-thread pool");
    let counts = pool.install(|| {
        let mut counts = Vec::new();
        for step in 0..6 {
            let fr = &frs[step.min(1)];
            let mut inp = model_inputs(fr);
            inp.timestamp = 0.2 + 0.1 * step as f64;
            let mut out = layout.split(&mut buf).expect("layout");
            let before = alloc_count::thread_allocations();
            model.forward(&inp, &mut out).expect("frame");
            counts.push(alloc_count::thread_allocations() - before);
        }
        counts
    });
    assert!(
        counts[1..].iter().all(|&n| n == 0),
        "DrivePath::forward allocated in steady state: {counts:?}"
    );
}
