//! Properties over thousands of seeded random scenes (a seeded loop rather than proptest: the
//! scenes are already random, and a fixed seed keeps failures reproducible by frame id).

use aligndrive_augment::geometry::{Plane, cumulative};
use aligndrive_augment::relabel::{Relabel, relabel};
use aligndrive_augment::synth::{SynthConfig, synth_frame};
use aligndrive_augment::{
    Algorithm, AugmentConfig, GtFrame, Outcome, RelabelKind, Role, Vec2, augment_frame,
};

const SCENES: u64 = 4000;

fn configs() -> Vec<(&'static str, AugmentConfig)> {
    let always = AugmentConfig {
        insert_probability: 1.0,
        ..AugmentConfig::paper()
    };
    vec![
        ("b2d, α=1", always.clone()),
        (
            "all threats, d_safe=5",
            AugmentConfig {
                threat_probability: 1.0,
                safe_distance_m: 5.0,
                seed: 11,
                ..always.clone()
            },
        ),
        (
            "all threats, tight jitter, near 3-8 m",
            AugmentConfig {
                threat_probability: 1.0,
                near_range_m: [3.5, 8.0],
                threat_arrival_jitter_s: 0.1,
                seed: 12,
                ..always
            },
        ),
    ]
}

#[derive(Default, Debug)]
struct Tally {
    stationary: usize,
    inserted: usize,
    non_threatening: usize,
    paper: usize,
    refined: usize,
    rejected: usize,
}

fn check_frame(name: &str, cfg: &AugmentConfig, f: &GtFrame, tally: &mut Tally) {
    let out = augment_frame(f, cfg).unwrap();
    let id = f.frame_id;
    let travel = f.travel_m(cfg.horizon_steps());
    // Stationary frames are never augmented, whatever α is.
    if travel < cfg.displacement_threshold_m {
        assert!(
            matches!(out.outcome, Outcome::Stationary { .. }),
            "{name} frame {id}"
        );
        assert_eq!(&out.frame, f, "{name} frame {id}: stationary frame changed");
        tally.stationary += 1;
        return;
    }
    match &out.outcome {
        Outcome::Stationary { .. } => panic!("{name} frame {id}: moving frame called stationary"),
        Outcome::Inserted(ins) => {
            tally.inserted += 1;
            let agent = &ins.agent.motion;
            // Never closer than d_safe at any step, t = 0..=T.
            for (t, (e, a)) in out.frame.ego_traj.iter().zip(agent).enumerate() {
                let d = e.dist(*a);
                assert!(
                    d >= cfg.safe_distance_m,
                    "{name} frame {id}: step {t} at {d} m < d_safe ({:?})",
                    ins.relabel
                );
            }
            assert_eq!(agent.len(), f.ego_traj.len());
            // The agent took one slot; the others are untouched.
            assert_eq!(out.frame.agents.len(), f.agents.len());
            for (j, (a, b)) in out.frame.agents.iter().zip(&f.agents).enumerate() {
                if j == ins.slot {
                    assert_eq!(a.bbox.center, agent[0]);
                    assert!(a.valid);
                } else {
                    assert_eq!(a, b);
                }
            }
            // Labels shrink (0 <= β <= 1) and the positions stay monotone along the path.
            assert!((0.0..=1.0).contains(&ins.beta) && ins.beta <= ins.beta_paper + 1e-6);
            for (new, old) in out.frame.ego_disp.iter().zip(&f.ego_disp) {
                assert!(*new >= 0.0_f32.min(*old) && *new <= old.max(0.0) + 1e-6);
            }
            let cum = cumulative(&out.frame.ego_disp);
            assert!(cum.windows(2).all(|w| w[1] >= w[0] - 1e-6));
            // A non-threatening agent leaves the labels unchanged.
            if ins.agent.plan.role == Role::NonThreatening {
                tally.non_threatening += 1;
                assert_eq!(ins.relabel, RelabelKind::Unchanged);
                assert_eq!(out.frame.ego_disp, f.ego_disp, "{name} frame {id}");
                assert_eq!(out.frame.ego_traj, f.ego_traj, "{name} frame {id}");
            }
            match ins.relabel {
                RelabelKind::Unchanged => {
                    assert_eq!(out.frame.ego_disp, f.ego_disp);
                    assert_eq!(ins.beta, 1.0);
                }
                RelabelKind::PaperScale => {
                    tally.paper += 1;
                    assert_eq!(ins.beta, ins.beta_paper);
                }
                RelabelKind::Refined => {
                    tally.refined += 1;
                    assert!(ins.beta < ins.beta_paper);
                }
            }
        }
        Outcome::TooShort { .. } | Outcome::Official(_) => {
            panic!("{name} frame {id}: official outcome under algorithm = paper")
        }
        Outcome::Rejected { .. } | Outcome::NoSlot | Outcome::NotSampled => {
            tally.rejected += usize::from(matches!(out.outcome, Outcome::Rejected { .. }));
            assert_eq!(
                &out.frame, f,
                "{name} frame {id}: unaugmented frame changed"
            );
        }
    }
}

#[test]
fn safety_role_and_stationarity_hold_over_thousands_of_scenes() {
    let synth = SynthConfig {
        seed: 2024,
        ..SynthConfig::default()
    };
    for (name, cfg) in configs() {
        let mut tally = Tally::default();
        for id in 0..SCENES {
            check_frame(name, &cfg, &synth_frame(&synth, id), &mut tally);
        }
        eprintln!("{name}: {tally:?}");
        // Non-vacuous: every branch was exercised.
        assert!(tally.stationary > 100, "{name}: {tally:?}");
        assert!(tally.inserted > 1000, "{name}: {tally:?}");
        assert!(tally.paper > 50, "{name}: {tally:?}");
        assert!(tally.refined > 0, "{name}: {tally:?}");
        if cfg.threat_probability < 1.0 {
            assert!(tally.non_threatening > 500, "{name}: {tally:?}");
        }
    }
}

#[test]
fn agents_driving_down_the_path_into_the_ego() {
    // Adversarial scenes: an agent drives head-on along the path's tangent at the waypoint and
    // passes it exactly when the ego would, the case where uniform scaling alone fails most
    // often and even standing still (β = 0) may not help.
    let cfg = AugmentConfig::paper();
    let synth = SynthConfig {
        seed: 7,
        stationary_fraction: 0.0,
        ..SynthConfig::default()
    };
    let mut tally = Tally::default();
    for id in 0..1000 {
        let f = synth_frame(&synth, id);
        let path = f.path();
        let cum = cumulative(&f.ego_disp);
        for k in [4usize, 8, 12] {
            for speed in [2.0f32, 5.0, 10.0] {
                let (w, tangent) = aligndrive_augment::geometry::point_at(&path, cum[k]);
                let t_k = k as f32 * cfg.step_s;
                let head_on: Vec<Vec2> = (0..=f.steps())
                    .map(|t| w + tangent * (speed * (t_k - t as f32 * cfg.step_s)))
                    .collect();
                match relabel(&f, &head_on, &cfg) {
                    Relabel::Scaled(r) => {
                        tally.paper += usize::from(!r.refined);
                        tally.refined += usize::from(r.refined);
                        for (e, a) in r.traj.iter().zip(&head_on) {
                            assert!(
                                e.dist(*a) >= cfg.safe_distance_m,
                                "frame {id} k {k} v {speed}"
                            );
                        }
                    }
                    Relabel::Unsafe { .. } => {
                        // Then standing still must really be unsafe.
                        assert!(
                            head_on
                                .iter()
                                .any(|a| a.dist(f.ego_traj[0]) < cfg.safe_distance_m)
                        );
                        tally.rejected += 1;
                    }
                    Relabel::Unchanged => {
                        for (e, a) in f.ego_traj.iter().zip(&head_on) {
                            assert!(e.dist(*a) >= cfg.safe_distance_m, "frame {id}");
                        }
                    }
                }
            }
        }
    }
    eprintln!("head-on: {tally:?}");
    assert!(
        tally.paper > 0 && tally.refined > 0 && tally.rejected > 0,
        "{tally:?}"
    );
}

/// Both algorithms: each frame's draws depend only on (seed, frame id).
#[test]
fn results_do_not_depend_on_frame_order() {
    let synth = SynthConfig::default();
    let frames: Vec<GtFrame> = (0..300).map(|i| synth_frame(&synth, i)).collect();
    for base in [AugmentConfig::paper(), AugmentConfig::default()] {
        let cfg = AugmentConfig {
            insert_probability: 0.5,
            ..base
        };
        let name = format!("{:?}", cfg.algorithm);
        let forward: Vec<_> = frames
            .iter()
            .map(|f| augment_frame(f, &cfg).unwrap())
            .collect();
        let mut backward: Vec<_> = frames
            .iter()
            .rev()
            .map(|f| augment_frame(f, &cfg).unwrap())
            .collect();
        backward.reverse();
        assert_eq!(forward, backward, "{name}");
        if cfg.algorithm == Algorithm::Official {
            let inserted = forward
                .iter()
                .filter(|a| a.outcome.official().is_some())
                .count();
            assert!(
                (90..=170).contains(&inserted),
                "α = 0.5 gave {inserted} of ~250 eligible"
            );
        }
        // Another seed changes the draws.
        let other = AugmentConfig { seed: 1, ..cfg };
        let changed = frames
            .iter()
            .zip(&forward)
            .filter(|(f, a)| augment_frame(f, &other).unwrap() != **a)
            .count();
        assert!(changed > 50, "{name}: {changed}");
    }
}

#[test]
fn alpha_controls_the_insertion_rate() {
    let synth = SynthConfig::default();
    let cfg = AugmentConfig {
        algorithm: Algorithm::Paper,
        ..AugmentConfig::nuscenes() // α = 0.05
    };
    let (mut eligible, mut drawn) = (0, 0);
    for id in 0..4000 {
        let out = augment_frame(&synth_frame(&synth, id), &cfg).unwrap();
        match out.outcome {
            Outcome::Stationary { .. } => {}
            Outcome::NotSampled => eligible += 1,
            _ => {
                eligible += 1;
                drawn += 1;
            }
        }
    }
    let rate = drawn as f64 / eligible as f64;
    assert!((0.035..0.065).contains(&rate), "rate {rate}");
}
