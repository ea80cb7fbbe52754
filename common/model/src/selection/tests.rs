//! Hand-made scenes, one per branch of the selection.

use super::*;
use std::f32::consts::FRAC_PI_2;

const SPEEDS: [f32; 5] = [0.25, 1.7, 4.0, 6.0, 8.5];

struct Scene {
    dims: SelectionDims,
    logits: Vec<f32>,
    cands: Vec<f32>,
    scores: Vec<f32>,
    paths: Vec<f32>,
    corners: Vec<f32>,
    conf: Vec<f32>,
    class: Vec<f32>,
    light: u8,
    speed: f32,
    stuck: bool,
}

impl Scene {
    /// Two modes (mode 1 wins), five constant-speed candidates straight ahead, straight 2 m
    /// paths, `agents` inactive agents (confidence 0).
    fn new(agents: usize) -> Self {
        let dims = SelectionDims {
            modes: 2,
            candidates: 5,
            steps: 15,
            path_points: 15,
            agents,
        };
        let mut cands = Vec::new();
        for _mode in 0..2 {
            for v in SPEEDS {
                for _ in 0..15 {
                    cands.extend([0.0, v * 0.2]);
                }
            }
        }
        Self {
            dims,
            logits: vec![0.1, 0.9],
            cands,
            // reference prefers the fast candidates
            scores: vec![0.0, 0.1, 0.2, 0.3, 0.4, 0.0, 0.1, 0.2, 0.3, 0.4],
            paths: [0.0, 2.0].repeat(30),
            corners: vec![-99.0; agents * 16 * 8],
            conf: vec![0.0; agents],
            class: vec![0.0; agents],
            light: 0,
            speed: 4.0,
            stuck: false,
        }
    }

    /// Agent `n` (a car) along `pose(t_seconds)` with half sizes 2.25 × 1.0.
    fn agent(&mut self, n: usize, pose: impl Fn(f32) -> (f32, f32, f32)) {
        for t in 0..16 {
            let (x, y, yaw) = pose(t as f32 * 0.2);
            Rect::from_pose(Point2::new(x, y), yaw, 2.25, 1.0)
                .write(&mut self.corners[(n * 16 + t) * 8..(n * 16 + t + 1) * 8]);
        }
        self.conf[n] = 0.9;
        self.class[n] = 0.0;
    }

    fn inputs(&self) -> SelectionInputs<'_> {
        SelectionInputs {
            mode_logits: &self.logits,
            candidates: &self.cands,
            scores: &self.scores,
            drive_paths: &self.paths,
            agent_corners: &self.corners,
            agent_confidence: &self.conf,
            agent_class: &self.class,
            light_state: self.light,
            ego_speed: self.speed,
            is_stuck: self.stuck,
        }
    }

    fn run(&self) -> Out {
        let mut s = Selector::new(&SelectionConfig::default(), self.dims).expect("selector");
        let mut b = SelectionBuffers::new(self.dims);
        let sum = s.select(&self.inputs(), &mut b.outputs()).expect("select");
        Out { sum, b }
    }
}

/// A frame's result: the summary and the written tensors.
struct Out {
    sum: SelectionSummary,
    b: SelectionBuffers,
}

impl std::ops::Deref for Out {
    type Target = SelectionSummary;
    fn deref(&self) -> &SelectionSummary {
        &self.sum
    }
}

impl Out {
    fn v(&self, name: &str) -> Vec<f32> {
        self.b.get(name).expect("layout name").to_vec()
    }
}

#[test]
fn empty_road_takes_the_best_reference_and_the_fastest_is_the_last() {
    let out = Scene::new(2).run();
    assert_eq!(out.mode, 1);
    assert_eq!(out.candidate, 4);
    assert_eq!(out.v("rule_hard"), [1.0; 5]);
    assert_eq!(out.fallback, Fallback::None);
    assert!(!out.soft_retry && !out.current_collision && !out.red_light_boost);
    assert_eq!(out.fastest_threshold, Some(4));
    // close loop on a straight 2 m path = the candidate itself, absolute.
    for t in 0..15 {
        assert!((out.v("waypoints")[2 * t + 1] - 8.5 * 0.2 * (t + 1) as f32).abs() < 1e-4);
        assert!(out.v("waypoints")[2 * t].abs() < 1e-6);
    }
    assert_eq!(
        out.v("min_gap"),
        vec![100.0; 5 * 16],
        "no proper agent: the sentinel"
    );
}

#[test]
fn head_on_rejects_the_fast_candidates() {
    let mut s = Scene::new(2);
    // oncoming car in our lane from 30 m at 8 m/s.
    s.agent(0, |t| (0.0, 30.0 - 8.0 * t, -FRAC_PI_2));
    let out = s.run();
    assert!(
        out.v("rule_hard")[4] < 0.6 && out.v("rule_hard")[3] < 0.6,
        "{:?}",
        out.v("rule_hard")
    );
    assert_eq!(out.v("rule_hard")[0], 1.0);
    assert_eq!(out.fallback, Fallback::None);
    // the best reference among the passing candidates, and the fastest passing one.
    let passing: Vec<usize> = (0..5).filter(|&c| out.v("rule_hard")[c] >= 0.6).collect();
    assert_eq!(out.candidate, *passing.last().unwrap());
    assert_eq!(
        out.fastest_threshold,
        (0..5).rev().find(|&c| out.v("rule_hard")[c] > 0.6)
    );
    assert!(out.v("collides")[4] == 1.0 && out.v("collides")[0] == 0.0);
    assert!(out.v("first_collision_hard")[4] < out.v("first_collision_hard")[2]);
}

#[test]
fn gap_below_the_hard_threshold_retries_with_soft_scores() {
    let mut s = Scene::new(1);
    // parked alongside, 0.2 m from our side for the whole horizon.
    s.agent(0, |_| (0.925 + 0.2 + 1.0, 1.0, FRAC_PI_2));
    let out = s.run();
    let g = out.v("min_gap")[0];
    assert!((g - 0.2).abs() < 5e-3, "gap {g}");
    assert!(!out.v("overlap").iter().any(|&o| o > 0.5));
    assert_eq!(out.v("rule_hard"), [0.0; 5], "0.2 m < 0.3 m everywhere");
    assert!(out.soft_retry, "nothing passed the hard scores");
    assert_eq!(out.v("rule_used"), out.v("rule_soft"));
    assert_eq!(out.candidate, 4, "soft scores all pass: best reference");
    assert_eq!(out.fallback, Fallback::None);
}

#[test]
fn all_colliding_falls_back_to_the_slowest_or_to_the_best_reference_when_stuck() {
    let mut s = Scene::new(1);
    // a car on top of us (overlapping at t = 0) that stays.
    s.agent(0, |_| (0.0, 3.0, FRAC_PI_2));
    let out = s.run();
    assert!(out.current_collision);
    assert_eq!(out.v("rule_hard"), [0.0; 5]);
    assert_eq!(out.v("rule_soft"), [0.0; 5]);
    assert!(out.soft_retry);
    assert_eq!((out.candidate, out.fallback), (0, Fallback::First));
    assert_eq!(out.fastest_threshold, None);
    assert_eq!(out.v("fastest_waypoints"), vec![0.0; 30]);

    s.stuck = true;
    let out = s.run();
    assert_eq!((out.candidate, out.fallback), (4, Fallback::StuckReference));
}

#[test]
fn late_collisions_retry_soft_and_else_take_the_best_rule_score() {
    let mut s = Scene::new(1);
    s.speed = 0.25;
    // a parked car ahead: the slowest candidate gets within 0.3 m after 2 s, within 0.05 m
    // only at the last step → the soft retry passes it (1.01).
    s.agent(0, |_| (0.0, 2.042 + 0.5 + 0.3 + 2.25, FRAC_PI_2));
    let out = s.run();
    assert_eq!(out.v("rule_hard"), [0.3, 0.0, 0.0, 0.0, 0.0]);
    assert!(out.soft_retry);
    assert_eq!((out.candidate, out.fallback), (0, Fallback::None));
    assert!(
        (out.v("rule_used")[0] - 1.01).abs() < 1e-6,
        "{:?}",
        out.v("rule_used")
    );

    // 0.35 m closer: the soft scores fail too; the best rule score (> 0) wins.
    s.agent(0, |_| (0.0, 2.042 + 0.5 + 0.3 + 2.25 - 0.35, FRAC_PI_2));
    let out = s.run();
    assert!(
        out.v("rule_soft")[0] > 0.0 && out.v("rule_soft")[0] < 0.6,
        "{:?}",
        out.v("rule_soft")
    );
    assert_eq!((out.candidate, out.fallback), (0, Fallback::BestRule));
    assert!(out.soft_retry);
    assert_eq!(out.v("rule_used"), out.v("rule_soft"));
}

#[test]
fn red_light_boosts_the_two_slowest_unless_turning_or_stuck() {
    let mut s = Scene::new(1);
    s.light = 1;
    let out = s.run();
    assert!(out.red_light_boost);
    assert_eq!(out.v("reference_scores"), [3.0, 3.1, 0.2, 0.3, 0.4]);
    assert_eq!(out.candidate, 1);
    assert_eq!(
        out.reference_candidate, 4,
        "reference argmax is before the boost"
    );

    // turning: the path's third point is 1.5 m to the side.
    let mut t = Scene::new(1);
    t.light = 1;
    for m in 0..2 {
        t.paths[m * 30] = 0.5;
        t.paths[m * 30 + 2] = 0.5;
        t.paths[m * 30 + 4] = 0.5;
    }
    assert!(!t.run().red_light_boost);

    s.stuck = true;
    let out = s.run();
    assert!(!out.red_light_boost);
    assert_eq!(out.candidate, 4);

    s.stuck = false;
    s.light = 2;
    assert!(!s.run().red_light_boost, "yellow/green get no boost");
}

#[test]
fn stuck_uses_soft_scores_from_the_start() {
    let mut s = Scene::new(1);
    s.agent(0, |_| (0.925 + 0.2 + 1.0, 1.0, FRAC_PI_2));
    s.stuck = true;
    let out = s.run();
    assert_eq!(out.v("rule_used"), [1.0; 5]);
    assert!(!out.soft_retry);
    assert_eq!(out.candidate, 4);
}

#[test]
fn filtered_agents_are_ignored() {
    for (conf, class) in [(0.29, 0.0), (0.9, 4.0), (0.9, 6.0), (0.9, 11.0)] {
        let mut s = Scene::new(1);
        s.agent(0, |_| (0.0, 3.0, FRAC_PI_2));
        s.conf[0] = conf;
        s.class[0] = class;
        let out = s.run();
        assert_eq!(out.v("rule_hard"), [1.0; 5], "conf {conf} class {class}");
        assert!(!out.current_collision);
    }
}

#[test]
fn close_loop_places_the_step_lengths_on_the_drive_path() {
    let mut s = Scene::new(1);
    // a path turning right: 2 m steps rotating by 0.1 rad each.
    for m in 0..2 {
        for k in 0..15 {
            let a = FRAC_PI_2 - 0.1 * k as f32;
            s.paths[m * 30 + 2 * k] = 2.0 * a.cos();
            s.paths[m * 30 + 2 * k + 1] = 2.0 * a.sin();
        }
    }
    let out = s.run();
    assert_eq!(out.candidate, 4);
    // arc length of the waypoints along the polyline = the candidate's travelled distance,
    // and every waypoint lies on the path (within the chord of its segment).
    let mut px = 0.0f32;
    let mut py = 0.0f32;
    let mut vertices = vec![(0.0f32, 0.0f32)];
    for k in 0..15 {
        px += s.paths[30 + 2 * k];
        py += s.paths[30 + 2 * k + 1];
        vertices.push((px, py));
    }
    for t in 0..15 {
        let d = 1.7 * (t + 1) as f32;
        let k = (d / 2.0).floor() as usize;
        let f = d / 2.0 - k as f32;
        let (x0, y0) = vertices[k];
        let (x1, y1) = vertices[k + 1];
        let (wx, wy) = (x0 + f * (x1 - x0), y0 + f * (y1 - y0));
        assert!(
            (out.v("waypoints")[2 * t] - wx).abs() < 1e-3
                && (out.v("waypoints")[2 * t + 1] - wy).abs() < 1e-3,
            "t {t}"
        );
    }
    // open loop keeps the candidate.
    let cfg = SelectionConfig {
        close_loop: false,
        ..SelectionConfig::default()
    };
    let mut sel = Selector::new(&cfg, s.dims).unwrap();
    let mut o = SelectionBuffers::new(s.dims);
    sel.select(&s.inputs(), &mut o.outputs()).unwrap();
    let w = o.get("waypoints").unwrap();
    assert!(w[0].abs() < 1e-6 && (w[29] - 25.5).abs() < 1e-4);
}

#[test]
fn preferred_candidate_reorders_like_reset_indices() {
    let mut order = [4, 3, 2, 1, 0];
    let mut spare = [0; 5];
    let reference = [0.0, 0.1, 0.2, 0.3, 0.4];
    // preferred 2 scores below the second best: unchanged.
    prefer(&mut order, &mut spare, &reference, 2);
    assert_eq!(order, [4, 3, 2, 1, 0]);
    // preferred 3 = second best: goes first, the best second.
    prefer(&mut order, &mut spare, &[0.0, 0.1, 0.2, 0.4, 0.4], 3);
    assert_eq!(order, [3, 4, 2, 1, 0]);
}

#[test]
fn bad_inputs_are_refused_with_the_name() {
    let s = Scene::new(1);
    let mut sel = Selector::new(&SelectionConfig::default(), s.dims).unwrap();
    let mut bufs = SelectionBuffers::new(s.dims);
    let mut out = bufs.outputs();
    let mut nan = s.scores.clone();
    nan[3] = f32::NAN;
    let inp = SelectionInputs {
        scores: &nan,
        ..s.inputs()
    };
    let e = sel.select(&inp, &mut out).unwrap_err().to_string();
    assert!(e.contains("scores") && e.contains("[3]"), "{e}");
    let short = &s.cands[..10];
    let inp = SelectionInputs {
        candidates: short,
        ..s.inputs()
    };
    let e = sel.select(&inp, &mut out).unwrap_err().to_string();
    assert!(
        e.contains("candidates") && e.contains("[2, 5, 15, 2]"),
        "{e}"
    );
    let class = [2.5];
    let inp = SelectionInputs {
        agent_class: &class,
        ..s.inputs()
    };
    assert!(matches!(
        sel.select(&inp, &mut out),
        Err(SelectionError::BadClass { index: 0, .. })
    ));
    let inp = SelectionInputs {
        light_state: 7,
        ..s.inputs()
    };
    assert!(sel.select(&inp, &mut out).is_err());
    let cfg = SelectionConfig {
        preferred_candidate: Some(5),
        ..SelectionConfig::default()
    };
    let e = Selector::new(&cfg, s.dims).unwrap_err().to_string();
    assert!(e.contains("preferred_candidate"), "{e}");
}

#[test]
fn light_state_topic_values_are_checked() {
    assert_eq!(light_state_from_f32(1.0).unwrap(), 1);
    assert!(light_state_from_f32(1.5).is_err());
    assert!(light_state_from_f32(4.0).is_err());
    assert!(light_state_from_f32(f32::NAN).is_err());
}

#[test]
fn the_result_does_not_depend_on_the_agent_order() {
    let mut s = Scene::new(3);
    s.agent(0, |t| (0.0, 30.0 - 8.0 * t, -FRAC_PI_2));
    s.agent(1, |_| (0.925 + 0.2 + 1.0, 1.0, FRAC_PI_2));
    s.agent(2, |t| (9.0 - 5.0 * t, 15.0, std::f32::consts::PI));
    let a = s.run();
    // reverse the agents
    let mut r = Scene::new(3);
    for n in 0..3 {
        let src = 2 - n;
        r.corners[n * 128..(n + 1) * 128].copy_from_slice(&s.corners[src * 128..(src + 1) * 128]);
        r.conf[n] = s.conf[src];
        r.class[n] = s.class[src];
    }
    let b = r.run();
    assert_eq!(a.sum, b.sum);
    for e in a.b.layout().entries() {
        assert_eq!(a.v(e.name), b.v(e.name), "{}", e.name);
    }
}
