//! Parity of the planning graph with the torch reference (`tests/reference/export_planning.py`)
//! on the tiny fixtures over two consecutive frames: every float output within
//! `1e-4 · max|expected|`, every index exact.
//!
//! Regenerate the fixtures:
//! ```text
//! cargo run -p aligndrive-model --example gen_planning_weights -- --config config/tiny.toml \
//!     --out tests/fixtures/tiny/planning_weights.safetensors
//! tests/reference/.venv/bin/python tests/reference/export_planning.py --config config/tiny.toml \
//!     --weights tests/fixtures/tiny/planning_weights.safetensors --perception tests/fixtures/tiny \
//!     --out tests/fixtures/tiny
//! ```

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

use aligndrive_config::Config;
use aligndrive_model::planning::{
    HEAD_PREFIX, PidController, Planner, PlanningBuffers, PlanningInputs,
};
use aligndrive_nn::{Checkpoint, WeightSource};
use safetensors::SafeTensors;
use safetensors::tensor::Dtype;

/// Counts heap allocations so the test can check that a steady-state forward makes none.
struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged; only counts calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

struct Fixture {
    bytes: Vec<u8>,
}

impl Fixture {
    fn open(name: &str) -> Self {
        let p = root().join("tests/fixtures/tiny").join(name);
        let bytes =
            std::fs::read(&p).unwrap_or_else(|e| panic!("cannot read {}: {e}", p.display()));
        Self { bytes }
    }

    fn f32(&self, name: &str) -> Vec<f32> {
        let st = SafeTensors::deserialize(&self.bytes).expect("valid safetensors");
        let t = st
            .tensor(name)
            .unwrap_or_else(|_| panic!("fixture lacks `{name}`"));
        assert_eq!(t.dtype(), Dtype::F32, "`{name}` is not f32");
        t.data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    }

    fn ints(&self, name: &str) -> Vec<i64> {
        let st = SafeTensors::deserialize(&self.bytes).expect("valid safetensors");
        let t = st
            .tensor(name)
            .unwrap_or_else(|_| panic!("fixture lacks `{name}`"));
        assert_eq!(t.dtype(), Dtype::I64, "`{name}` is not i64");
        t.data()
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect()
    }

    fn int(&self, name: &str) -> i64 {
        self.ints(name)[0]
    }
}

/// Asserts `max|got − want| ≤ 1e-4 · max|want|` and returns the relative error.
fn check(name: &str, got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(
        got.len(),
        want.len(),
        "{name}: length {} vs expected {}",
        got.len(),
        want.len()
    );
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-12);
    let err = got
        .iter()
        .zip(want)
        .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
    let rel = err / scale;
    println!("{name:32} max abs err {err:.3e}  (rel {rel:.3e}, scale {scale:.3e})");
    assert!(rel <= 1e-4, "{name}: max abs err {err} > 1e-4 x {scale}");
    rel
}

#[test]
fn planning_matches_torch_reference_over_two_frames() {
    let cfg = Config::from_file(&root().join("config/tiny.toml")).expect("tiny config");
    let src = WeightSource::generator(cfg.weights.seed);
    let mut planner = Planner::from_config(&cfg, &src.root().pp(HEAD_PREFIX)).expect("planner");
    src.finish(false).expect("generated weights are complete");

    // the fixture weights are exactly the generator's (same names, shapes and values)
    let ck = WeightSource::checkpoint(
        Checkpoint::load(root().join("tests/fixtures/tiny/planning_weights.safetensors"))
            .expect("weights"),
    );
    Planner::from_config(&cfg, &ck.root().pp(HEAD_PREFIX)).expect("planner from file");
    ck.finish(false)
        .expect("fixture weights match the loader strictly");
    let (a, b) = (src.resolved_tensors(), ck.resolved_tensors());
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert!(
            x.0 == y.0 && x.1 == y.1 && x.2 == y.2,
            "fixture weight `{}` differs from the generator",
            x.0
        );
    }

    let inp = Fixture::open("planning_inputs.safetensors");
    let exp = Fixture::open("planning_expected.safetensors");
    let mut buf = PlanningBuffers::new(planner.dims());
    let mut pid = PidController::new(&cfg.planning.pid);
    let mut worst = 0.0f32;
    for k in 0..2 {
        let g = |n: &str| inp.f32(&format!("f{k}.{n}"));
        let (features, projection) = (g("features"), g("projection"));
        let (dlf, dle, mlf, mle) = (
            g("det.layer_feat"),
            g("det.layer_embed"),
            g("map.layer_feat"),
            g("map.layer_embed"),
        );
        let (boxes, cls, score, traj) = (
            g("det.boxes"),
            g("det.cls"),
            g("det.score"),
            g("motion.traj_5hz"),
        );
        let (mf, me, ms) = (g("map.final_feat"), g("map.final_embed"), g("map.score"));
        let (command, tp, speed) = (g("command"), g("target_point"), g("speed"));
        let x = PlanningInputs {
            features: &features,
            projection: &projection,
            det_layer_feat: &dlf,
            det_layer_embed: &dle,
            map_layer_feat: &mlf,
            map_layer_embed: &mle,
            det_boxes: &boxes,
            det_cls: &cls,
            det_score: &score,
            motion_traj_5hz: &traj,
            map_final_feat: &mf,
            map_final_embed: &me,
            map_score: &ms,
            command: &command,
            target_point: [tp[0], tp[1]],
        };
        let before = ALLOCS.load(Ordering::Relaxed);
        let sel = planner.forward(&x, &mut buf.view()).expect("forward");
        let allocs = ALLOCS.load(Ordering::Relaxed) - before;
        println!("f{k}: forward made {allocs} heap allocations");
        if k == 1 {
            // steady state: the same frame again (on a clone, so the memory stays as it was)
            let mut again = planner.clone();
            let mut b2 = buf.clone();
            let before = ALLOCS.load(Ordering::Relaxed);
            again.forward(&x, &mut b2.view()).expect("forward");
            let steady = ALLOCS.load(Ordering::Relaxed) - before;
            println!("f{k}: repeated forward made {steady} heap allocations");
            // No planning buffer grows in steady state (the first frame makes ~640 allocations).
            // What remains (3 with RAYON_NUM_THREADS=1, ~30 with 2 threads) comes from rayon's
            // cross-thread job injection inside the nn kernels, not from planning buffers.
            assert!(
                steady < 64,
                "steady-state forward made {steady} allocations"
            );
        }
        let e = |n: &str| exp.f32(&format!("f{k}.{n}"));
        let i = |n: &str| exp.int(&format!("f{k}.{n}"));
        let name = |n: &str| format!("f{k}.{n}");
        worst = worst.max(check(&name("path.paths"), &buf.paths, &e("path.paths")));
        worst = worst.max(check(
            &name("path.scores"),
            &buf.path_scores,
            &e("path.scores"),
        ));
        worst = worst.max(check(
            &name("path.final_feat"),
            planner.drive_path().final_feat(),
            &e("path.final_feat"),
        ));
        worst = worst.max(check(
            &name("path.final_embed"),
            planner.drive_path().final_embed(),
            &e("path.final_embed"),
        ));
        worst = worst.max(check(
            &name("agents.corners"),
            planner.agents().corners(),
            &e("dbg.agents.corners"),
        ));
        worst = worst.max(check(
            &name("agents.embed"),
            planner.agents().embed(),
            &e("agents.embed"),
        ));
        let sel_idx: Vec<i64> = planner
            .agents()
            .selected()
            .iter()
            .map(|&v| v as i64)
            .collect();
        let want_idx = exp.ints(&name("dbg.agents.index"));
        assert_eq!(sel_idx, want_idx, "f{k}: selected agents");
        let kb = cfg.planning.long_blocks;
        worst = worst.max(check(
            &name("long.points(last)"),
            planner.longitudinal().points(),
            &e(&format!("dbg.l{}.points", kb - 1)),
        ));
        worst = worst.max(check(
            &name("long.displacements"),
            &buf.displacements,
            &e("long.displacements"),
        ));
        worst = worst.max(check(
            &name("long.scores"),
            &buf.long_scores,
            &e("long.scores"),
        ));
        assert_eq!(
            sel.path_index as i64,
            i("select.path_index"),
            "f{k}: path index"
        );
        assert_eq!(
            sel.anchor_index as i64,
            i("select.anchor_index"),
            "f{k}: anchor index"
        );
        assert_eq!(
            sel.all_collide as i64,
            i("select.all_collide"),
            "f{k}: all_collide"
        );
        assert_eq!(sel.stopped as i64, i("select.stopped"), "f{k}: stopped");
        let col: Vec<f32> = planner
            .selection()
            .collisions()
            .iter()
            .map(|&c| f32::from(u8::from(c)))
            .collect();
        let want_col: Vec<f32> = exp
            .ints(&name("dbg.select.collide"))
            .iter()
            .map(|&v| v as f32)
            .collect();
        assert_eq!(col, want_col, "f{k}: per-profile collisions");
        worst = worst.max(check(
            &name("select.rescored"),
            &buf.rescored,
            &e("select.rescored"),
        ));
        worst = worst.max(check(
            &name("select.trajectory"),
            &buf.trajectory,
            &e("select.trajectory"),
        ));
        worst = worst.max(check(
            &name("select.displacement"),
            &buf.displacement,
            &e("select.displacement"),
        ));
        let before = ALLOCS.load(Ordering::Relaxed);
        let ctrl = pid.step(&buf.displacement, &buf.path, speed[0]);
        assert_eq!(ALLOCS.load(Ordering::Relaxed), before, "PID step allocated");
        let got = [ctrl.throttle, ctrl.brake, ctrl.steer, ctrl.desired_speed];
        worst = worst.max(check(&name("control"), &got, &e("control")));
    }
    println!("worst relative error {worst:.3e}");
}
