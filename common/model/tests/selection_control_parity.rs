//! Parity of the selection and the controller with our torch/numpy reference
//! (`tests/reference/export_selection_control.py`) over a seeded 16-frame drive: moving and
//! stopping selections, a red light, every fallback, the soft retry, a stuck episode with a
//! creep; the controller with the official defects (`f{k}.control.*`) and fixed
//! (`f{k}.control_fixed.*`); the official controller's creep state feeds the next frame's
//! selection as `is_stuck`, as in the official agent. The navigation (route planners,
//! `force_two_tp`, ego-frame target points, `extend_cmd`/`refine_cmd`) over a route with
//! sparse STRAIGHT nodes, a RIGHT turn, a VOID node and a lane change (`f{k}.nav.*`).
//!
//! Every exported key is compared (a key left uncompared fails the test): floats within
//! `1e-4 · max|expected|`, indices and flags exactly. `Selector::select` and
//! `Controller::step` and `Navigator::step` make no heap allocation in any frame (buffers are allocated at
//! construction).
//!
//! Regenerate: `cd tests/reference && OMP_NUM_THREADS=1 .venv/bin/python
//! export_selection_control.py --out ../fixtures/tiny`. At the SOTA size (30 agents):
//! `export_selection_control.py --agents 30 --out DIR` then
//! `ALIGNDRIVE_SC_FIXTURES=DIR cargo test --release -p aligndrive-model --test
//! selection_control_parity`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use aligndrive_config::{ControlConfig, SelectionConfig};
use aligndrive_model::control::navigation::{Navigator, RouteNode};
use aligndrive_model::control::{ControlInputs, ControlOutput, Controller};
use aligndrive_model::selection::{SelectionBuffers, SelectionDims, SelectionInputs, Selector};
use aligndrive_testkit::{alloc_count, read_safetensors};

#[global_allocator]
static GLOBAL: alloc_count::Counting = alloc_count::Counting;

/// The fixtures directory: `ALIGNDRIVE_SC_FIXTURES` (e.g. a SOTA-size export from
/// `parity.sh`) or the committed tiny fixtures.
fn fixtures_dir() -> PathBuf {
    std::env::var_os("ALIGNDRIVE_SC_FIXTURES").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/tiny"),
        PathBuf::from,
    )
}

fn load(name: &str) -> BTreeMap<String, Vec<f32>> {
    let path = fixtures_dir().join(name);
    read_safetensors(&path)
        .unwrap_or_else(|e| {
            panic!("{e}; regenerate with tests/reference/export_selection_control.py")
        })
        .into_iter()
        .map(|(n, t)| (n, t.f32))
        .collect()
}

/// Compares and records the keys; floats to 1e-4 of max|expected|, exact ones exactly.
struct Checker {
    expected: BTreeMap<String, Vec<f32>>,
    seen: BTreeSet<String>,
    failures: Vec<String>,
    worst: f32,
    worst_key: String,
}

impl Checker {
    fn cmp(&mut self, key: &str, got: &[f32], exact: bool) {
        let Some(want) = self.expected.get(key) else {
            self.failures.push(format!("{key}: not exported"));
            return;
        };
        self.seen.insert(key.to_string());
        if want.len() != got.len() {
            self.failures.push(format!(
                "{key}: {} values, expected {}",
                got.len(),
                want.len()
            ));
            return;
        }
        let scale = want.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        let err = want
            .iter()
            .zip(got)
            .fold(0.0f32, |m, (w, g)| m.max((w - g).abs()));
        let tol = if exact { 0.0 } else { 1e-4 * scale.max(1e-12) };
        if err > tol {
            self.failures.push(format!(
                "{key}: max |diff| {err:.3e} > {tol:.3e} (got {got:?}, expected {want:?})"
            ));
        }
        if !exact && scale > 0.0 && err / scale > self.worst {
            self.worst = err / scale;
            self.worst_key = key.to_string();
        }
    }

    fn flag(&mut self, key: &str, v: bool) {
        self.cmp(key, &[if v { 1.0 } else { 0.0 }], true);
    }

    fn index(&mut self, key: &str, v: usize) {
        self.cmp(key, &[v as f32], true);
    }
}

fn control_keys(c: &mut Checker, pre: &str, o: &ControlOutput) {
    c.cmp(&format!("{pre}.steer"), &[o.steer], false);
    c.cmp(&format!("{pre}.throttle"), &[o.throttle], false);
    c.cmp(&format!("{pre}.brake"), &[o.brake], true);
    c.cmp(
        &format!("{pre}.throttle_pid"),
        &[o.throttle_pid as f32],
        false,
    );
    c.cmp(
        &format!("{pre}.desired_speed"),
        &[o.desired_speed as f32],
        false,
    );
    c.cmp(&format!("{pre}.angle"), &[o.angle as f32], false);
    c.cmp(&format!("{pre}.delta"), &[o.delta as f32], false);
    c.flag(&format!("{pre}.is_stuck"), o.is_stuck);
    c.flag(&format!("{pre}.stuck_range"), o.stuck_range);
    c.flag(&format!("{pre}.window_reset"), o.window_reset);
    c.index(&format!("{pre}.stuck_counter"), o.stuck_counter as usize);
    c.index(&format!("{pre}.creep_frame"), o.creep_frame as usize);
}

#[test]
fn selection_and_control_match_the_reference_over_a_drive() {
    let inp = load("selection_control_inputs.safetensors");
    let mut c = Checker {
        expected: load("selection_control_expected.safetensors"),
        seen: BTreeSet::new(),
        failures: Vec::new(),
        worst: 0.0,
        worst_key: String::new(),
    };
    let dims_v = &inp["dims"];
    let dims = SelectionDims {
        modes: dims_v[0] as usize,
        candidates: dims_v[1] as usize,
        steps: dims_v[2] as usize,
        path_points: dims_v[3] as usize,
        agents: dims_v[4] as usize,
    };
    let frames = inp["frames"][0] as usize;
    let over = |k: &str| inp[&format!("cfg.control.{k}")][0] as u32;
    let official_cfg = ControlConfig {
        stuck_frames: over("stuck_frames"),
        stuck_frames_light: over("stuck_frames_light"),
        creep_frames: over("creep_frames"),
        creep_frames_light: over("creep_frames_light"),
        ..ControlConfig::default()
    };
    let fixed_cfg = ControlConfig {
        official_state_bugs: false,
        ..official_cfg.clone()
    };
    let mut selector = Selector::new(&SelectionConfig::default(), dims).expect("selector");
    let mut bufs = SelectionBuffers::new(dims);
    let mut official = Controller::new(&official_cfg).expect("controller");
    let mut fixed = Controller::new(&fixed_cfg).expect("controller");
    let route: Vec<RouteNode> = inp["nav.route"]
        .chunks_exact(3)
        .map(|r| RouteNode {
            position: [f64::from(r[0]), f64::from(r[1])],
            road_option: r[2] as i32,
        })
        .collect();
    let mut nav = Navigator::new(&route, &ControlConfig::default()).expect("navigator");
    let mut is_stuck = false;
    let mut hot_allocs = 0;
    let (mut moving, mut stopping) = (0, 0);
    let mut fallbacks = BTreeSet::new();
    for k in 0..frames {
        let g = |n: &str| inp[&format!("f{k}.{n}")].as_slice();
        let light = g("light_state")[0] as u8;
        let si = SelectionInputs {
            mode_logits: g("mode_logits"),
            candidates: g("candidates"),
            scores: g("scores"),
            drive_paths: g("drive_paths"),
            agent_corners: g("agent_corners"),
            agent_confidence: g("agent_confidence"),
            agent_class: g("agent_class"),
            light_state: light,
            ego_speed: g("ego_speed")[0],
            is_stuck,
        };
        let before = alloc_count::thread_allocations();
        let selected = selector.select(&si, &mut bufs.outputs());
        hot_allocs += alloc_count::thread_allocations() - before;
        let summary = selected.expect("select");
        // Every tensor of the layout is an exported key.
        for e in bufs.layout().entries() {
            let exact = !matches!(
                e.name,
                "waypoints" | "fastest_waypoints" | "reference_scores" | "min_gap"
            );
            let got = bufs.get(e.name).expect("layout name").to_vec();
            c.cmp(&format!("f{k}.select.{}", e.name), &got, exact);
        }
        fallbacks.insert(summary.fallback.code());
        let w = bufs.get("waypoints").expect("waypoints");
        let travel = w[w.len() - 2].hypot(w[w.len() - 1]);
        moving += usize::from(travel > 5.0);
        stopping += usize::from(travel < 2.0);

        let ci = ControlInputs {
            waypoints: bufs.get("waypoints").expect("waypoints"),
            fastest_waypoints: bufs.get("fastest_waypoints").expect("fastest"),
            speed: g("ego_speed")[0],
            command: g("command")[0] as u8,
            light_state: light,
        };
        let before = alloc_count::thread_allocations();
        let (o, f) = (official.step(&ci), fixed.step(&ci));
        hot_allocs += alloc_count::thread_allocations() - before;
        let o = o.expect("control");
        control_keys(&mut c, &format!("f{k}.control"), &o);
        let f = f.expect("control (fixed)");
        control_keys(&mut c, &format!("f{k}.control_fixed"), &f);
        is_stuck = o.is_stuck;

        let pos = g("nav.pos");
        let compass = f64::from(g("nav.compass")[0]);
        let before = alloc_count::thread_allocations();
        let frame = nav.step([f64::from(pos[0]), f64::from(pos[1])], compass);
        hot_allocs += alloc_count::thread_allocations() - before;
        let frame = frame.expect("navigation");
        c.index(&format!("f{k}.nav.command"), usize::from(frame.command));
        let f32s = |v: [f64; 2]| [v[0] as f32, v[1] as f32];
        c.cmp(&format!("f{k}.nav.tp_near"), &f32s(frame.tp_near), false);
        c.cmp(&format!("f{k}.nav.tp_far"), &f32s(frame.tp_far), false);
    }
    let unseen: Vec<&String> = c.expected.keys().filter(|k| !c.seen.contains(*k)).collect();
    assert!(unseen.is_empty(), "exported but not compared: {unseen:?}");
    assert!(
        c.failures.is_empty(),
        "{} mismatches:\n{}",
        c.failures.len(),
        c.failures.join("\n")
    );
    assert_eq!(
        hot_allocs, 0,
        "Selector::select, Controller::step or Navigator::step allocate per frame"
    );
    assert!(
        moving > 0 && stopping > 0,
        "both a moving and a stopping selection"
    );
    assert_eq!(
        fallbacks.len(),
        4,
        "every fallback is exercised: {fallbacks:?}"
    );
    eprintln!(
        "{} keys compared over {frames} frames, worst relative error {:.2e} ({})",
        c.seen.len(),
        c.worst,
        c.worst_key
    );
}
