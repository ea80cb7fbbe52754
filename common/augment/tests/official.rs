//! Properties of the official augmentation over thousands of seeded synthetic scenes (a seeded
//! loop like tests/properties.rs: failures are reproducible by frame id).

use aligndrive_augment::geometry::{point_at, vertex_arc_lengths};
use aligndrive_augment::official::proximity::Proximity;
use aligndrive_augment::official::proximity::checked_car_positions;
use aligndrive_augment::official::targets::{AGGRESSIVE, DEFENSIVE, SafeTravel, StyleTarget};
use aligndrive_augment::official::virtual_car::{
    Geometry, LONG_TABLE, TABLE_2HZ, sample_virtual_car,
};
use aligndrive_augment::official::{Scene, replaced_slot, resample_5hz_to_2hz};
use aligndrive_augment::synth::{SynthConfig, synth_frame};
use aligndrive_augment::{
    AgentTiming, AugmentConfig, GtFrame, Outcome, Plane, Vec2, augment_frame,
};

const SCENES: u64 = 3000;

#[derive(Default, Debug)]
struct Tally {
    too_short: usize,
    cars: [usize; 3],
    kept: usize,
    stopped: usize,
    no_stop_entry: usize,
    cars_2hz: [usize; 3],
    stopped_2hz: usize,
    no_stop_entry_2hz: usize,
}

fn check(name: &str, cfg: &AugmentConfig, f: &GtFrame, tally: &mut Tally) {
    let id = f.frame_id;
    let out = augment_frame(f, cfg).unwrap();
    let scene = Scene::from_frame(f, cfg);
    let travel = f.ego_traj[0].dist(f.ego_traj[15]);
    // Validity iff the ego ends at least 5 m (straight line) from its start.
    if travel < cfg.official.min_travel_m {
        assert!(
            matches!(out.outcome, Outcome::TooShort { .. }),
            "{name} {id}"
        );
        assert_eq!(&out.frame, f, "{name} {id}: a too-short frame changed");
        tally.too_short += 1;
        return;
    }
    let Outcome::Official(ins) = &out.outcome else {
        panic!("{name} {id}: {:?}", out.outcome.name());
    };
    let p = &ins.plan;
    assert!(p.valid, "{name} {id}");
    tally.cars[usize::from(p.car.geometry.code() - 1)] += 1;
    // The car: size and ranges of the official table.
    assert!((1.5..2.5).contains(&p.car.width) && (4.0..5.5).contains(&p.car.length));
    let r = LONG_TABLE.ranges(p.car.geometry);
    assert!((r.collision_index[0]..r.collision_index[1]).contains(&p.car.collision_index));
    assert!((r.arrival_step[0]..r.arrival_step[1]).contains(&p.car.arrival_step));
    assert_eq!(p.car.collision_point, scene.path[p.car.collision_index]);
    assert_eq!(p.motion.len(), 16);
    assert_eq!(p.motion_2hz.len(), 7);
    assert!(p.motion_2hz[6].dist(p.motion[15]) < 1e-3);
    // It took the last of the top-30 slot; every other agent is untouched.
    assert_eq!(Some(ins.slot), replaced_slot(&f.agents, 30));
    for (j, (a, b)) in out.frame.agents.iter().zip(&f.agents).enumerate() {
        if j == ins.slot {
            assert_eq!(a.bbox.center, p.car.start);
            assert!(a.valid);
        } else {
            assert_eq!(a, b, "{name} {id}: agent {j} changed");
        }
    }
    // The check positions are the car's real ones under the consistent timing.
    if cfg.official.agent_timing == AgentTiming::Consistent {
        assert_eq!(p.checked, p.motion[1..].to_vec());
    } else {
        assert_eq!(
            p.checked,
            checked_car_positions(p.car.start, &p.car.track, 15, AgentTiming::Official)
        );
    }
    let thr = cfg.official.safety_threshold_m;
    let branch = Branch {
        ego: &f.ego_traj,
        collision_index: p.car.collision_index,
        proximity: &p.proximity,
        safe: &p.safe,
        defensive: &p.defensive,
        aggressive: &p.aggressive,
    };
    tally.no_stop_entry += usize::from(branch.check(&format!("{name} {id}"), thr));
    // The labels are the defensive target.
    assert_eq!(out.frame.ego_traj, p.defensive.traj);
    for (k, w) in out.frame.ego_traj.windows(2).enumerate() {
        assert!((out.frame.ego_disp[k] - w[0].dist(w[1])).abs() < 1e-5);
    }
    if p.defensive.kept {
        tally.kept += 1;
    } else {
        tally.stopped += 1;
    }
    // The 2 Hz branch: its own car from the 2 Hz table, against the 2 Hz trajectory (the 5 Hz
    // one every 0.5 s), with the same rules at 2 Hz steps.
    let t = &ins.two_hz;
    assert_eq!(t.ego, resample_5hz_to_2hz(&f.ego_traj));
    assert_eq!(t.ego.len(), 7);
    let r = TABLE_2HZ.ranges(t.car.geometry);
    assert!((r.collision_index[0]..r.collision_index[1]).contains(&t.car.collision_index));
    assert!((r.arrival_step[0]..r.arrival_step[1]).contains(&t.car.arrival_step));
    assert_eq!(t.car.collision_point, scene.path[t.car.collision_index]);
    assert_eq!(t.car.track.len(), scene.path.len());
    assert!((1.5..2.5).contains(&t.car.width) && (4.0..5.5).contains(&t.car.length));
    assert_eq!(t.targets.proximity.distances.len(), 6);
    let two = Branch {
        ego: &t.ego,
        collision_index: t.car.collision_index,
        proximity: &t.targets.proximity,
        safe: &t.targets.safe,
        defensive: &t.targets.defensive,
        aggressive: &t.targets.aggressive,
    };
    tally.no_stop_entry_2hz += usize::from(two.check(&format!("{name} {id} 2 Hz"), thr));
    tally.cars_2hz[usize::from(t.car.geometry.code() - 1)] += 1;
    tally.stopped_2hz += usize::from(!t.targets.defensive.kept);
}

/// One branch's distances, safe distance and targets.
struct Branch<'a> {
    ego: &'a [Vec2],
    collision_index: usize,
    proximity: &'a Proximity,
    safe: &'a SafeTravel,
    defensive: &'a StyleTarget,
    aggressive: &'a StyleTarget,
}

impl Branch<'_> {
    /// Checks the safe distance and both targets; true when there was no stop entry.
    fn check(&self, tag: &str, thr: f32) -> bool {
        let (p, cur) = (self.proximity, self.proximity.current());
        let cum = vertex_arc_lengths(self.ego);
        assert_eq!(
            p.min_distance_m,
            cur.iter().copied().fold(f32::INFINITY, f32::min)
        );
        // The safe distance: a leading run of same-step distances above the threshold, up to
        // the collision index, and the latest entry of it whose look-ahead is safe too.
        let last_entry = cur.len() - 1;
        match self.safe.last_safe_motion {
            Some(last) => {
                assert!(last <= self.collision_index);
                assert!(cur[..=last].iter().all(|d| *d > thr), "{tag}");
                if last < self.collision_index.min(last_entry) {
                    assert!(cur[last + 1] <= thr, "{tag}: the run stopped early");
                }
            }
            None => assert!(cur[0] <= thr, "{tag}"),
        }
        match self.safe.stop_entry {
            Some(k) => {
                let last = self
                    .safe
                    .last_safe_motion
                    .expect("a stop entry lies in the run");
                assert!(k <= last);
                assert!(p.distances[k][1..].iter().all(|d| *d > thr));
                for i in k + 1..=last {
                    assert!(p.distances[i][1..].iter().any(|d| *d <= thr));
                }
                if !self.safe.too_slow {
                    assert_eq!(self.safe.distance_m, cum[k]);
                }
            }
            None => assert_eq!(self.safe.distance_m, 0.0),
        }
        for (rule, target) in [(DEFENSIVE, self.defensive), (AGGRESSIVE, self.aggressive)] {
            assert_eq!(
                target.kept,
                rule.keeps(p.min_distance_m, p.trend()),
                "{tag}"
            );
            if target.kept {
                assert_eq!(target.traj, self.ego, "{tag}");
                continue;
            }
            // Never beyond the safe distance (raised to 0.1 m, capped at the trajectory),
            // uniform in distance along the original.
            let n = self.ego.len() - 1;
            let d = self.safe.distance_m.max(0.1).min(cum[n]);
            for (i, q) in target.traj.iter().enumerate() {
                let want = point_at(self.ego, d * i as f32 / n as f32).0;
                assert!(q.dist(want) < 2e-3, "{tag} point {i}: {q:?} vs {want:?}");
            }
            let travelled: f32 = target.traj.windows(2).map(|w| w[0].dist(w[1])).sum();
            assert!(travelled <= d + 2e-3, "{tag}: {travelled} > {d}");
        }
        // The defensive rule is the stricter one.
        assert!(!self.defensive.kept || self.aggressive.kept, "{tag}");
        self.safe.stop_entry.is_none()
    }
}

#[test]
fn official_properties_over_thousands_of_scenes() {
    let synth = SynthConfig {
        seed: 99,
        ..SynthConfig::default()
    };
    for (name, timing) in [
        ("official timing", AgentTiming::Official),
        ("consistent timing", AgentTiming::Consistent),
    ] {
        let mut cfg = AugmentConfig {
            insert_probability: 1.0,
            seed: 5,
            ..AugmentConfig::default()
        };
        cfg.official.agent_timing = timing;
        let mut tally = Tally::default();
        for id in 0..SCENES {
            check(name, &cfg, &synth_frame(&synth, id), &mut tally);
        }
        eprintln!("{name}: {tally:?}");
        // Non-vacuous: every branch was exercised.
        assert!(tally.too_short > 100, "{name}: {tally:?}");
        assert!(tally.cars.iter().all(|&n| n > 200), "{name}: {tally:?}");
        assert!(tally.kept > 100 && tally.stopped > 100, "{name}: {tally:?}");
        assert!(tally.no_stop_entry > 10, "{name}: {tally:?}");
        assert!(tally.cars_2hz.iter().all(|&n| n > 200), "{name}: {tally:?}");
        let cars: usize = tally.cars_2hz.iter().sum();
        assert!(
            tally.stopped_2hz > 100 && cars - tally.stopped_2hz > 100,
            "{name}: {tally:?}"
        );
        assert!(tally.no_stop_entry_2hz > 10, "{name}: {tally:?}");
    }
}

#[test]
fn geometry_probabilities_in_both_lateral_cases() {
    let straight: Vec<Vec2> = (0..=15).map(|i| Vec2::new(0.0, 2.0 * i as f32)).collect();
    let ego_straight: Vec<Vec2> = (0..=15).map(|t| Vec2::new(0.0, 1.5 * t as f32)).collect();
    // 2.5 m to the right after 3 s: lateral.
    let ego_turning: Vec<Vec2> = (0..=15)
        .map(|t| Vec2::new(2.5 * (t as f32 / 15.0).powi(2), 1.5 * t as f32))
        .collect();
    let n = 20_000u64;
    for (ego, want, seed) in [
        (&ego_straight, Geometry::probabilities(false), 1u64),
        (&ego_turning, Geometry::probabilities(true), 2),
    ] {
        let mut counts = [0u64; 3];
        for id in 0..n {
            let car = sample_virtual_car(
                &mut aligndrive_augment::frame::frame_rng(seed, id),
                &straight,
                ego,
            );
            counts[usize::from(car.geometry.code() - 1)] += 1;
        }
        for (k, &c) in counts.iter().enumerate() {
            let p = f64::from(want[k]);
            let sigma = (n as f64 * p * (1.0 - p)).sqrt();
            let dev = (c as f64 - n as f64 * p).abs();
            assert!(
                dev < 4.5 * sigma,
                "geometry {k}: {c} of {n}, want p = {p} ({counts:?})"
            );
        }
    }
}
