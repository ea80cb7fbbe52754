//! The model stages as the processes run them, in one process: the contracts match the model,
//! the three split stages compute exactly what the whole `Planner` computes, the weights
//! commands validate the whole graph, and a virtual threat makes the planner slow down.

use aligndrive_config::Config;
use aligndrive_contracts::TensorLayout;
use aligndrive_contracts::layout::{features as f, paths as p, plan as q};
use aligndrive_contracts::messages::VehicleState;
use aligndrive_model::perception::OutputLayout;
use aligndrive_model::planning::{HEAD_PREFIX, Planner, PlanningBuffers, PlanningInputs};
use aligndrive_nn::WeightSource;
use aligndrive_runtime::Stage as _;
use aligndrive_runtime::scene::SyntheticScene;
use aligndrive_runtime::stage::FrameContext;
use aligndrive_services::scenario::{AgentSet, ScenarioInjector};
use aligndrive_services::stages::longitudinal::PlanInputs;
use aligndrive_services::stages::{DrivePathStage, LongitudinalStage, PerceptionStage, perception};
use aligndrive_services::weights;

fn tiny() -> Config {
    Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap()
}

struct Frames {
    lf: TensorLayout,
    lx: TensorLayout,
    lp: TensorLayout,
    lq: TensorLayout,
    fr: Vec<f32>,
    fx: Vec<f32>,
    fp: Vec<f32>,
    fq: Vec<f32>,
}

fn buffers(cfg: &Config) -> Frames {
    let (lf, lx, lp, lq) = (
        TensorLayout::frame(cfg).unwrap(),
        TensorLayout::features(cfg).unwrap(),
        TensorLayout::paths(cfg).unwrap(),
        TensorLayout::plan(cfg).unwrap(),
    );
    Frames {
        fr: vec![0.0; lf.len()],
        fx: vec![0.0; lx.len()],
        fp: vec![0.0; lp.len()],
        fq: vec![0.0; lq.len()],
        lf,
        lx,
        lp,
        lq,
    }
}

fn ctx(i: u64, speed: f32) -> FrameContext {
    FrameContext {
        frame_id: i,
        sensor_time_ns: 1_000_000_000 + i * 200_000_000,
        ego: [0.0, 0.0, 0.0, speed],
        learn: true,
    }
}

#[test]
fn features_contract_is_the_models_output_layout() {
    for cfg in [tiny(), Config::embedded_default()] {
        let model = OutputLayout::new(&cfg.model, &weights::perception_options(&cfg));
        let contract = TensorLayout::features(&cfg).unwrap();
        perception::check_contract(&model, &contract).unwrap();
        assert_eq!(
            &f::MODEL_OUTPUTS[..],
            &aligndrive_model::perception::OUTPUT_NAMES[..]
        );
        assert!(contract.specs().len() <= aligndrive_contracts::MAX_TENSORS);
    }
    assert_eq!(
        aligndrive_contracts::layout::BOX_DIM,
        aligndrive_model::perception::BOX_DIM
    );
    assert_eq!(
        aligndrive_contracts::layout::DECODED_BOX_DIM,
        aligndrive_model::perception::DECODED_BOX_DIM
    );
}

#[test]
fn perception_preprocesses_native_frames_and_writes_the_network_projection() {
    use aligndrive_contracts::layout::frame;
    let cfg = tiny();
    let src = WeightSource::generator(cfg.weights.seed);
    let mut per = PerceptionStage::new(&cfg, &src.root()).unwrap();
    let mut b = buffers(&cfg);
    let scene = SyntheticScene::new(&cfg).unwrap();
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
fn split_stages_compute_what_the_whole_planner_computes() {
    let cfg = tiny();
    let src = WeightSource::generator(cfg.weights.seed);
    let root = src.root();
    let mut per = PerceptionStage::new(&cfg, &root).unwrap();
    let mut dp = DrivePathStage::new(&cfg, &root).unwrap();
    let mut lo = LongitudinalStage::new(&cfg, &root, None).unwrap();
    let mut planner = Planner::from_config(&cfg, &root.pp(HEAD_PREFIX)).unwrap();
    weights::finish_stage(&src).unwrap();
    let mut b = buffers(&cfg);
    let mut pb = PlanningBuffers::new(planner.dims());
    let scene = SyntheticScene::new(&cfg).unwrap();
    for i in 0..3u64 {
        let ego = VehicleState {
            x: 2.0 * i as f32,
            speed: 4.0,
            ..VehicleState::default()
        };
        scene.render(i, &ego, &mut b.fr).unwrap();
        let c = ctx(i, 4.0);
        per.process(&c, &[&b.fr], &[&b.lf], &mut b.fx, &b.lx)
            .unwrap();
        assert!(b.fx.iter().all(|x| x.is_finite()));
        dp.process(&c, &[&b.fx], &[&b.lx], &mut b.fp, &b.lp)
            .unwrap();
        lo.process(&c, &[&b.fp, &b.fx], &[&b.lp, &b.lx], &mut b.fq, &b.lq)
            .unwrap();
        let t = |n: &str| b.lx.tensor(&b.fx, n).unwrap();
        let tp = t(f::TARGET_POINT);
        let r = planner
            .forward(
                &PlanningInputs {
                    features: t(f::FPN),
                    projection: t(f::PROJECTION),
                    det_layer_feat: t(f::DET_LAYER_FEAT),
                    det_layer_embed: t(f::DET_LAYER_EMBED),
                    map_layer_feat: t(f::MAP_LAYER_FEAT),
                    map_layer_embed: t(f::MAP_LAYER_EMBED),
                    det_boxes: t(f::DET_BOXES),
                    det_cls: t(f::DET_CLS),
                    det_score: t(f::DET_SCORE),
                    motion_traj_5hz: t(f::MOTION_TRAJ_5HZ),
                    map_final_feat: t(f::MAP_FINAL_FEAT),
                    map_final_embed: t(f::MAP_FINAL_EMBED),
                    map_score: t(f::MAP_SCORE),
                    command: t(f::COMMAND),
                    target_point: [tp[0], tp[1]],
                },
                &mut pb.view(),
            )
            .unwrap();
        let eq = |a: &[f32], b: &[f32], what: &str| {
            assert_eq!(a.len(), b.len(), "{what}");
            let d = a
                .iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            assert!(d <= 1e-5, "{what}: max diff {d} at frame {i}");
        };
        let pt = |n: &str| b.lp.tensor(&b.fp, n).unwrap();
        let qt = |n: &str| b.lq.tensor(&b.fq, n).unwrap();
        eq(pt(p::PATHS), &pb.paths, "paths");
        eq(pt(p::PATH_SCORES), &pb.path_scores, "path scores");
        eq(
            pt(p::PATH_FEAT),
            planner.drive_path().final_feat(),
            "path feat",
        );
        eq(qt(q::DISPLACEMENTS), &pb.displacements, "displacements");
        eq(qt(q::LONG_SCORES), &pb.long_scores, "long scores");
        eq(qt(q::TRAJECTORY), &pb.trajectory, "trajectory");
        eq(qt(q::SELECTED_PROFILE), &pb.displacement, "profile");
        eq(qt(q::SELECTED_PATH), &pb.path, "path");
        let sel = qt(q::SELECTION);
        assert_eq!(
            (sel[0] as usize, sel[1] as usize, sel[4]),
            (r.path_index, r.anchor_index, 0.0)
        );
        eprintln!(
            "frame {i}: path {} profile {} stopped {} s_T {:.2} m",
            r.path_index,
            r.anchor_index,
            r.stopped,
            qt(q::SELECTED_PROFILE).last().unwrap()
        );
    }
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
fn a_threatening_virtual_agent_makes_the_planner_slow_down() {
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
    let mut b = buffers(&cfg);
    let scene = SyntheticScene::new(&cfg).unwrap();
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
    // The same run on an empty road: generated weights hallucinate confident agents on the
    // ego's own box (every profile collides, the plan stops), so the baseline drops them
    // below the selection's confidence threshold and keeps everything else perception gave.
    let empty_cls = vec![-10.0f32; b.lx.get(f::DET_CLS).unwrap().len];
    let t = |n: &str| b.lx.tensor(&b.fx, n).unwrap();
    let pt = |n: &str| b.lp.tensor(&b.fp, n).unwrap();
    let x = PlanInputs {
        frame: 0,
        ego_speed: speed,
        paths: pt(p::PATHS),
        path_scores: pt(p::PATH_SCORES),
        path_feat: pt(p::PATH_FEAT),
        path_embed: pt(p::PATH_EMBED),
        agents: AgentSet {
            boxes: t(f::DET_BOXES),
            cls: &empty_cls,
            score: t(f::DET_SCORE),
            traj: t(f::MOTION_TRAJ_5HZ),
        },
        map_feat: t(f::MAP_FINAL_FEAT),
        map_embed: t(f::MAP_FINAL_EMBED),
        map_score: t(f::MAP_SCORE),
    };
    let mut out_base = b.fq.clone();
    let mut out_threat = b.fq.clone();
    let rb = base.plan(&x, &mut out_base, &b.lq).unwrap();
    let rt = what_if.plan(&x, &mut out_threat, &b.lq).unwrap();
    let s_t = |o: &[f32]| *b.lq.tensor(o, q::SELECTED_PROFILE).unwrap().last().unwrap();
    eprintln!(
        "baseline: profile {} stopped {} s_T {:.2}; threat: profile {} stopped {} all_collide {} s_T {:.2}",
        rb.anchor_index,
        rb.stopped,
        s_t(&out_base),
        rt.anchor_index,
        rt.stopped,
        rt.all_collide,
        s_t(&out_threat)
    );
    assert_eq!(b.lq.tensor(&out_threat, q::SELECTION).unwrap()[4], 1.0);
    assert_eq!(what_if.scenario().unwrap().injected(), 1);
    assert!(!rb.all_collide, "the baseline must have a free profile");
    assert!(
        rt.stopped || s_t(&out_threat) < s_t(&out_base) - 0.5,
        "the threat must slow the plan down"
    );
    // The next frame is not in the plan: no injection, the baseline again.
    let mut again = b.fq.clone();
    let x1 = PlanInputs { frame: 1, ..x };
    what_if.plan(&x1, &mut again, &b.lq).unwrap();
    assert_eq!(b.lq.tensor(&again, q::SELECTION).unwrap()[4], 0.0);
}
