//! The model stages as the processes run them, in one process: the contracts are the model's
//! own layouts, perception preprocesses native frames, the three split stages chain into a
//! valid plan with the temporal paths running, the weights commands validate the whole
//! official graph, and a virtual threat reaches the rule-based selection.

use aligndrive_config::Config;
use aligndrive_contracts::TensorLayout;
use aligndrive_contracts::layout::{features as f, paths as p, plan as q};
use aligndrive_contracts::messages::VehicleState;
use aligndrive_model::perception::OutputLayout;
use aligndrive_nn::WeightSource;
use aligndrive_runtime::Stage as _;
use aligndrive_runtime::scene::SyntheticScene;
use aligndrive_runtime::stage::FrameContext;
use aligndrive_services::scenario::{AgentSet, ScenarioInjector};
use aligndrive_services::stages::longitudinal::PlanInputs;
use aligndrive_services::stages::{DrivePathStage, LongitudinalStage, PerceptionStage, perception};
use aligndrive_services::weights;
use aligndrive_testkit::payloads::Payloads;

fn tiny() -> Config {
    Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap()
}

/// Frame `i` of a 10 Hz camera (the official rate: the banks see 0.1 s steps).
fn ctx(i: u64, speed: f32) -> FrameContext {
    FrameContext {
        frame_id: i,
        sensor_time_ns: 1_000_000_000 + i * 100_000_000,
        ego: [0.0, 0.0, 0.0, speed],
        learn: true,
    }
}

#[test]
fn contracts_are_the_models_own_layouts() {
    for cfg in [tiny(), Config::embedded_default()] {
        let model = OutputLayout::new(&cfg.model);
        let contract = TensorLayout::features(&cfg).unwrap();
        perception::check_contract(&model, &contract).unwrap();
        for l in [
            contract,
            TensorLayout::frame(&cfg).unwrap(),
            TensorLayout::paths(&cfg).unwrap(),
            TensorLayout::plan(&cfg).unwrap(),
        ] {
            assert!(l.specs().len() <= aligndrive_contracts::MAX_TENSORS);
        }
        let plan = TensorLayout::plan(&cfg).unwrap();
        for name in [
            q::MODE,
            q::CANDIDATE,
            q::WAYPOINTS,
            q::LIGHT_STATE,
            q::NAV_COMMAND,
        ] {
            plan.get(name).unwrap();
        }
    }
    assert_eq!(
        aligndrive_contracts::layout::BOX_DIM,
        aligndrive_model::perception::BOX_DIM
    );
}

#[test]
fn perception_preprocesses_native_frames_and_writes_the_network_projection() {
    use aligndrive_contracts::layout::frame;
    let cfg = tiny();
    let src = WeightSource::generator(cfg.weights.seed);
    let mut per = PerceptionStage::new(&cfg, &src.root()).unwrap();
    let mut b = Payloads::new(&cfg).unwrap();
    let mut scene = SyntheticScene::new(&cfg).unwrap();
    scene
        .render(0, &VehicleState::default(), &mut b.fr)
        .unwrap();
    per.process(&ctx(0, 0.0), &[&b.fr], &[&b.lf], &mut b.fx, &b.lx)
        .unwrap();
    // The features carry the native projection after the x0.4 scale and the 8 px crop.
    let native = b.lf.tensor(&b.fr, frame::PROJECTION).unwrap();
    let mut want = vec![0.0f32; native.len()];
    aligndrive_camera::ImageTransform::from_config(&cfg.input)
        .apply(native, &mut want)
        .unwrap();
    let got = b.lx.tensor(&b.fx, f::PROJECTION).unwrap();
    assert_eq!(got, &want[..]);
    assert_ne!(got, native);
    // A frame whose pixels change gives other features (the images reach the model).
    let fpn = b.lx.tensor(&b.fx, f::FPN).unwrap().to_vec();
    b.lf.tensor_u8_mut(&mut b.fr, frame::IMAGES)
        .unwrap()
        .fill(0);
    per.process(&ctx(1, 0.0), &[&b.fr], &[&b.lf], &mut b.fx, &b.lx)
        .unwrap();
    assert_ne!(b.lx.tensor(&b.fx, f::FPN).unwrap(), &fpn[..]);
}

#[test]
fn split_stages_chain_into_a_valid_plan_with_temporal_memory() {
    let cfg = tiny();
    let src = WeightSource::generator(cfg.weights.seed);
    let root = src.root();
    let mut per = PerceptionStage::new(&cfg, &root).unwrap();
    let mut dp = DrivePathStage::new(&cfg, &root).unwrap();
    let mut long = LongitudinalStage::new(&cfg, &root, None).unwrap();
    // The three stages together load the whole official tree, nothing else.
    assert!(weights::finish_stage(&src).unwrap().unexpected.is_empty());
    let mut b = Payloads::new(&cfg).unwrap();
    let mut scene = SyntheticScene::new(&cfg).unwrap();
    for i in 0..2u64 {
        let ego = VehicleState {
            x: i as f32 * 0.5,
            speed: 5.0,
            ..VehicleState::default()
        };
        scene.render(i, &ego, &mut b.fr).unwrap();
        let c = ctx(i, 5.0);
        per.process(&c, &[&b.fr], &[&b.lf], &mut b.fx, &b.lx)
            .unwrap();
        dp.process(&c, &[&b.fx], &[&b.lx], &mut b.fp, &b.lp)
            .unwrap();
        long.process(&c, &[&b.fp, &b.fx], &[&b.lp, &b.lx], &mut b.fq, &b.lq)
            .unwrap();
        // Frame 1 sees frame 0 in the det bank (0.1 s later).
        let temp = b.lx.tensor(&b.fx, f::FUSION_TEMP_VALID).unwrap()[0];
        assert_eq!(temp, if i == 0 { 0.0 } else { 1.0 }, "frame {i}");
        for l in [(&b.lx, &b.fx), (&b.lp, &b.fp), (&b.lq, &b.fq)] {
            assert!(l.1.iter().all(|x| x.is_finite()));
        }
        let one = |n: &str| b.lq.tensor(&b.fq, n).unwrap()[0];
        let (m, k) = (one(q::MODE), one(q::CANDIDATE));
        assert!(m >= 0.0 && (m as usize) < cfg.longitudinal.modes && m.fract() == 0.0);
        assert!(k >= 0.0 && (k as usize) < cfg.longitudinal.speed_range.len());
        // The command and the ego status travel with the frame to control.
        assert_eq!(one(q::NAV_COMMAND), cfg.runtime.sensor.command as f32);
        assert_eq!(b.lq.tensor(&b.fq, q::EGO_STATUS).unwrap()[0], ego.x);
        let s = long.last_selection().unwrap();
        assert_eq!((s.mode, s.candidate), (m as usize, k as usize));
    }
    assert_eq!(b.lp.tensor(&b.fp, p::PATH_LOGITS).unwrap().len(), 6);
}

#[test]
fn an_invalid_frame_is_not_learned_from_by_any_stage() {
    let cfg = tiny();
    let mut b = Payloads::new(&cfg).unwrap();
    // Four frames of a vehicle driving at 5 m/s, rendered once (the route planners are stateful).
    let mut scene = SyntheticScene::new(&cfg).unwrap();
    let frames: Vec<Vec<f32>> = (0..4u64)
        .map(|i| {
            let ego = VehicleState {
                x: i as f32 * 0.5,
                speed: 5.0,
                ..VehicleState::default()
            };
            scene.render(i, &ego, &mut b.fr).unwrap();
            b.fr.clone()
        })
        .collect();
    // Runs fresh stages over `(frame, learn)` and returns the last frame's three outputs.
    let mut run = |seq: &[(u64, bool)]| {
        let src = WeightSource::generator(cfg.weights.seed);
        let root = src.root();
        let mut per = PerceptionStage::new(&cfg, &root).unwrap();
        let mut dp = DrivePathStage::new(&cfg, &root).unwrap();
        let mut long = LongitudinalStage::new(&cfg, &root, None).unwrap();
        for &(i, learn) in seq {
            let c = FrameContext {
                learn,
                ..ctx(i, 5.0)
            };
            per.process(&c, &[&frames[i as usize]], &[&b.lf], &mut b.fx, &b.lx)
                .unwrap();
            dp.process(&c, &[&b.fx], &[&b.lx], &mut b.fp, &b.lp)
                .unwrap();
            long.process(&c, &[&b.fp, &b.fx], &[&b.lp, &b.lx], &mut b.fq, &b.lq)
                .unwrap();
        }
        (b.fx.clone(), b.fp.clone(), b.fq.clone())
    };
    // Frame 2 invalid (every stage computes on it, none learns): frame 3 is as if 2 was dropped.
    let skipped = run(&[(0, true), (1, true), (2, false), (3, true)]);
    let dropped = run(&[(0, true), (1, true), (3, true)]);
    assert!(skipped.0 == dropped.0, "features differ");
    assert!(skipped.1 == dropped.1, "drive paths differ");
    assert!(skipped.2 == dropped.2, "plans differ");
    // The check can fail: learning frame 2 changes frame 3 (the det bank and the history).
    let learned = run(&[(0, true), (1, true), (2, true), (3, true)]);
    assert!(learned.0 != dropped.0 && learned.1 != dropped.1);
}

#[test]
fn gen_weights_round_trips_through_check_weights_and_names_every_problem() {
    let cfg = tiny();
    let dir = std::env::temp_dir().join(format!("aligndrive-w-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("tiny.safetensors");
    let r = weights::generate(&cfg, &out).unwrap();
    assert!(r.tensors > 100 && r.parameters > 1_000_000);
    let mut with_file = cfg.clone();
    with_file.weights.path = Some(out.clone());
    let c = weights::check(&with_file).unwrap();
    assert_eq!((c.tensors, c.parameters), (r.tensors, r.parameters));
    // Every stage loads only its own part of the shared checkpoint, and agrees with it.
    let src = weights::open(&with_file).unwrap();
    let _dp = DrivePathStage::new(&with_file, &src.root()).unwrap();
    let part = weights::finish_stage(&src).unwrap();
    assert!(part.tensors < r.tensors && !part.unexpected.is_empty());
    // A checkpoint of another config: one error listing the problems.
    let mut other = cfg.clone();
    other.model.embed_dims = 64;
    other.weights.path = Some(out);
    let e = weights::check(&other).unwrap_err().to_string();
    assert!(e.contains("problem(s)") && e.contains("has shape"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_threatening_virtual_agent_reaches_the_selection() {
    let cfg = tiny();
    let src = WeightSource::generator(cfg.weights.seed);
    let root = src.root();
    let mut per = PerceptionStage::new(&cfg, &root).unwrap();
    let mut dp = DrivePathStage::new(&cfg, &root).unwrap();
    let plan = "insert@frame=0,role=threat,start=near,speed=6,waypoint=8,arrival=1.2,side=left"
        .parse()
        .unwrap();
    let inj = ScenarioInjector::new(plan, &cfg).unwrap();
    let mut base = LongitudinalStage::new(&cfg, &root, None).unwrap();
    let mut what_if = LongitudinalStage::new(&cfg, &root, Some(inj)).unwrap();
    weights::finish_stage(&src).unwrap();
    let mut b = Payloads::new(&cfg).unwrap();
    let mut scene = SyntheticScene::new(&cfg).unwrap();
    let speed = 6.0;
    let ego = VehicleState {
        speed,
        ..VehicleState::default()
    };
    scene.render(0, &ego, &mut b.fr).unwrap();
    let c = ctx(0, speed);
    per.process(&c, &[&b.fr], &[&b.lf], &mut b.fx, &b.lx)
        .unwrap();
    dp.process(&c, &[&b.fx], &[&b.lx], &mut b.fp, &b.lp)
        .unwrap();
    // An empty road as the baseline: generated weights hallucinate agents anywhere, so every
    // class logit is pushed below the selection's confidence threshold.
    let empty_cls = vec![-10.0f32; b.lx.get(f::DET_CLS).unwrap().len];
    let t = |n: &str| b.lx.tensor(&b.fx, n).unwrap();
    let pt = |n: &str| b.lp.tensor(&b.fp, n).unwrap();
    let x = PlanInputs {
        frame: 0,
        ego_speed: speed,
        learn: true,
        path_step: pt(p::PATH_STEP),
        path_abs: pt(p::PATH_ABS),
        path_logits: pt(p::PATH_LOGITS),
        mode_feat: pt(p::PATH_MODE_FEAT),
        agents: AgentSet {
            anchor: t(f::DET_ANCHOR),
            cls: &empty_cls,
            traj: t(f::DET_TRAJ),
        },
        map_anchor: t(f::MAP_ANCHOR),
        map_cls: t(f::MAP_CLS),
        map_feat: t(f::MAP_FINAL_FEAT),
        map_embed: t(f::MAP_FINAL_EMBED),
    };
    let mut out_base = b.fq.clone();
    let mut out_threat = b.fq.clone();
    let rb = base.plan(&x, &mut out_base, &b.lq).unwrap();
    let rt = what_if.plan(&x, &mut out_threat, &b.lq).unwrap();
    assert_eq!(what_if.scenario().unwrap().injected(), 1);
    let v = |o: &[f32], n: &str| b.lq.tensor(o, n).unwrap().to_vec();
    // Travel of the final 5 Hz waypoints in 3 s.
    let travel = |o: &[f32]| {
        let w = v(o, q::WAYPOINTS);
        w[w.len() - 1].hypot(w[w.len() - 2])
    };
    let conf = |o: &[f32]| {
        v(o, "long.agent_confidence")
            .into_iter()
            .fold(0.0f32, f32::max)
    };
    eprintln!(
        "baseline: candidate {} travel {:.2} m collides {:?}; threat: candidate {} travel {:.2} m \
         collides {:?} fallback {:?}",
        rb.candidate,
        travel(&out_base),
        v(&out_base, q::COLLIDES),
        rt.candidate,
        travel(&out_threat),
        v(&out_threat, q::COLLIDES),
        rt.fallback
    );
    // The baseline sees no agent; the what-if's head selects the virtual one, confidently.
    assert!(conf(&out_base) < 0.3 && conf(&out_threat) > 0.99);
    assert!(v(&out_base, q::COLLIDES).iter().all(|&c| c == 0.0));
    assert!(
        v(&out_threat, q::COLLIDES).contains(&1.0),
        "the threat must collide with some candidate"
    );
    assert!(travel(&out_threat) <= travel(&out_base) + 1e-3);
    // The next frame is not in the plan: no injection, the baseline again.
    let mut again = b.fq.clone();
    let x1 = PlanInputs { frame: 1, ..x };
    what_if.plan(&x1, &mut again, &b.lq).unwrap();
    assert_eq!(what_if.scenario().unwrap().injected(), 1);
    assert!(conf(&again) < 0.3);
}

/// The scene shows a red light to the cameras and says so in `scene.light`; a perceived red
/// light there (the official head reads the light state from perceived agents, and the
/// generated weights detect nothing real, so the detection is written at the light's true
/// place) makes the real longitudinal stage find `light_state` 1 and the selection boost its
/// two slowest candidates; the same light perceived green does not.
#[test]
fn a_red_light_in_the_scene_boosts_the_slowest_candidates() {
    use aligndrive_contracts::layout::{BOX_DIM, frame};
    use aligndrive_runtime::traffic_light::{HEAD_HEIGHT_M, LightState, SIDE_OFFSET_M};
    let cfg = tiny();
    let src = WeightSource::generator(cfg.weights.seed);
    let root = src.root();
    let mut per = PerceptionStage::new(&cfg, &root).unwrap();
    let mut dp = DrivePathStage::new(&cfg, &root).unwrap();
    let mut red_stage = LongitudinalStage::new(&cfg, &root, None).unwrap();
    let mut green_stage = LongitudinalStage::new(&cfg, &root, None).unwrap();
    weights::finish_stage(&src).unwrap();
    let mut b = Payloads::new(&cfg).unwrap();
    let mut scene = SyntheticScene::new(&cfg).unwrap();
    let lights = scene.lights().clone();
    // The first light stands at 40 m: the ego 25 m before it, at the first red frame.
    let ego = VehicleState {
        x: cfg.runtime.sensor.lights.first_m - 25.0,
        speed: 4.0,
        ..VehicleState::default()
    };
    let red = (0..10_000u64)
        .find(|&i| lights.state_at(lights.sim_time_s(i)) == LightState::Red)
        .expect("a red phase");
    scene.render(red, &ego, &mut b.fr).unwrap();
    assert_eq!(
        b.lf.tensor(&b.fr, frame::SCENE_LIGHT).unwrap(),
        &[1.0, 25.0]
    );
    // The red lamp is in the front camera's image, the green one is dark.
    let img = b.lf.tensor_u8(&b.fr, frame::IMAGES).unwrap();
    let (w, h) = (cfg.input.native_width, cfg.input.native_height);
    let front = &img[..w * h * 3];
    let lit = |bgr: [u8; 3]| front.chunks_exact(3).filter(|p| *p == bgr).count();
    assert!(lit([20, 20, 250]) > 0 && lit([60, 230, 40]) == 0);
    let c = ctx(red, ego.speed);
    per.process(&c, &[&b.fr], &[&b.lf], &mut b.fx, &b.lx)
        .unwrap();
    dp.process(&c, &[&b.fx], &[&b.lx], &mut b.fp, &b.lp)
        .unwrap();
    // The ground truth travels with the frame to the plan (record only).
    assert_eq!(b.lx.tensor(&b.fx, f::SCENE_LIGHT).unwrap(), &[1.0, 25.0]);
    assert_eq!(b.lp.tensor(&b.fp, p::SCENE_LIGHT).unwrap(), &[1.0, 25.0]);
    // The red-light rule applies on a path that is not turning: every mode straight ahead.
    let steps = b.lp.get(p::PATH_STEP).unwrap().len / 2 / cfg.longitudinal.modes;
    let mut path_step = vec![0.0f32; steps * 2 * cfg.longitudinal.modes];
    let mut path_abs = path_step.clone();
    for (k, (s, a)) in path_step
        .chunks_exact_mut(2)
        .zip(path_abs.chunks_exact_mut(2))
        .enumerate()
    {
        s[1] = 2.0;
        a[1] = 2.0 * (k % steps + 1) as f32;
    }
    // One confident detection of class `light_classes[k]` where the light stands (lidar
    // frame: right of the road, ahead, the head's height above the lidar); the rest of the
    // road empty (every other class logit far below the confidence threshold).
    let classes = cfg.model.det_classes;
    let mut anchor = b.lx.tensor(&b.fx, f::DET_ANCHOR).unwrap().to_vec();
    anchor[..BOX_DIM].copy_from_slice(&[
        SIDE_OFFSET_M,
        25.0,
        HEAD_HEIGHT_M - 1.84,
        0.5f32.ln(),
        0.5f32.ln(),
        1.5f32.ln(),
        0.0,
        1.0,
        0.0,
        0.0,
        0.0,
    ]);
    let perceived = |state: usize| {
        let mut cls = vec![-10.0f32; b.lx.get(f::DET_CLS).unwrap().len];
        cls[cfg.longitudinal.light_classes[state - 1]] = 8.0;
        assert_eq!(cls.len() % classes, 0);
        cls
    };
    let (red_cls, green_cls) = (perceived(1), perceived(3));
    let t = |n: &str| b.lx.tensor(&b.fx, n).unwrap();
    let pt = |n: &str| b.lp.tensor(&b.fp, n).unwrap();
    let inputs = |cls| PlanInputs {
        frame: red,
        ego_speed: ego.speed,
        path_step: &path_step,
        path_abs: &path_abs,
        path_logits: pt(p::PATH_LOGITS),
        mode_feat: pt(p::PATH_MODE_FEAT),
        agents: AgentSet {
            anchor: &anchor,
            cls,
            traj: t(f::DET_TRAJ),
        },
        map_anchor: t(f::MAP_ANCHOR),
        map_cls: t(f::MAP_CLS),
        map_feat: t(f::MAP_FINAL_FEAT),
        map_embed: t(f::MAP_FINAL_EMBED),
        learn: true,
    };
    let (mut out_red, mut out_green) = (b.fq.clone(), b.fq.clone());
    red_stage
        .plan(&inputs(&red_cls), &mut out_red, &b.lq)
        .unwrap();
    green_stage
        .plan(&inputs(&green_cls), &mut out_green, &b.lq)
        .unwrap();
    let v = |o: &[f32], n: &str| b.lq.tensor(o, n).unwrap().to_vec();
    assert_eq!(v(&out_red, q::LIGHT_STATE), [1.0]);
    assert_eq!(v(&out_green, q::LIGHT_STATE), [3.0]);
    assert_eq!(v(&out_red, "red_light_boost"), [1.0]);
    assert_eq!(v(&out_green, "red_light_boost"), [0.0]);
    assert_eq!(v(&out_red, "is_stuck"), [0.0]);
    // Lights are not obstacles: no candidate collides with either. The reference scores are
    // the head's logits of the selected path, +light_boost on exactly the
    // `light_boost_candidates` slowest ones at red, unchanged at green.
    assert!(v(&out_red, q::COLLIDES).iter().all(|&c| c == 0.0));
    assert!(v(&out_green, q::COLLIDES).iter().all(|&c| c == 0.0));
    let n = cfg.selection.light_boost_candidates;
    let speeds = cfg.longitudinal.speed_range.len();
    for (out, boost) in [(&out_red, cfg.selection.light_boost), (&out_green, 0.0)] {
        let mode = v(out, q::MODE)[0] as usize;
        let logits = v(out, "long.scores");
        let rs = v(out, "reference_scores");
        for (k, r) in rs.iter().enumerate() {
            let want = logits[mode * speeds + k] + if k < n { boost } else { 0.0 };
            assert!((r - want).abs() < 1e-5, "candidate {k}: {r} vs {want}");
        }
        eprintln!(
            "light {}: candidate {} reference {rs:?}",
            v(out, q::LIGHT_STATE)[0],
            v(out, q::CANDIDATE)[0]
        );
    }
}
