//! The official AlignDrive training-time augmentation (the default [`crate::Algorithm`]).
//!
//! Source: `projects_sp/mmdet3d_plugin/datasets/utils.py generate_fake_bbox`, called by
//! `projects_sp/mmdet3d_plugin/datasets/b2d_3d_dataset.py _get_planning_augmentation` with
//! `safety_threshold=5.0`; consumed by the longitudinal head
//! (`DrivePathPredictor.obtain_perception_object_features`, `augment_bbox_pro = 0.1` after
//! `start_iter`), which reads the 5 Hz branch: `fake_bboxes_3d_5hz`,
//! `fake_agent_fut_trajs_5hz` and the target `fake_defensive_ego_fut_trajs_5hz`.
//!
//! Per frame ([`plan`]): a virtual car ([`virtual_car`]) placed on the 2 m drive path, its
//! corner distances to the ego over the 5 Hz horizon ([`proximity`]), the safe travel distance
//! and the defensive / aggressive targets ([`targets`]); and the 2 Hz branch ([`two_hz`]), a
//! second car against the 2 Hz trajectory with its own 2 Hz targets. docs/augmentation.md lists what is
//! reproduced and where it differs from the comparison's §4.16.

pub mod proximity;
pub mod targets;
pub mod two_hz;
pub mod virtual_car;

use rand::Rng;

use crate::config::AugmentConfig;
use crate::frame::{Agent, GtFrame};
use crate::geometry::{Plane, Vec2, linspace, point_at};
use proximity::{Proximity, checked_car_positions, heading_boxes};
use targets::{SafeTravel, StyleTarget, Targets, relabel};
use virtual_car::{VirtualCar, sample_virtual_car};

/// Step length the official algorithm works at (s): its target is the 5 Hz trajectory.
pub const STEP_S: f32 = 0.2;

/// The inputs of the official augmentation, derived from a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// The drive path sampled every `path_spacing_m` from the ego (`spatial_interval_2_traj`
    /// with the origin prepended): `path_points + 1` points; a path shorter than that is
    /// extended along its last segment.
    pub path: Vec<Vec2>,
    /// The ego's 5 Hz trajectory, t = 0..=T (`temporal_interval_2_traj` with the origin).
    pub ego: Vec<Vec2>,
}

impl Scene {
    /// The scene of `frame` under `cfg.official`.
    pub fn from_frame(frame: &GtFrame, cfg: &AugmentConfig) -> Scene {
        let path = frame.path();
        let o = &cfg.official;
        Scene {
            path: (0..=o.path_points)
                .map(|i| point_at(&path, o.path_spacing_m * i as f32).0)
                .collect(),
            ego: frame.ego_traj.clone(),
        }
    }

    /// The ego's 2 Hz trajectory (the official `gt_ego_fut_trajs` with the origin): the 5 Hz
    /// trajectory every 0.5 s ([`resample_5hz_to_2hz`], linear between 5 Hz points).
    pub fn ego_2hz(&self) -> Vec<Vec2> {
        resample_5hz_to_2hz(&self.ego)
    }

    /// Straight-line distance from the ego's start to its position at the horizon: the
    /// official validity test (`np.linalg.norm(trajs[-1])`).
    pub fn travel_m(&self) -> f32 {
        match (self.ego.first(), self.ego.last()) {
            (Some(a), Some(b)) => a.dist(*b),
            _ => 0.0,
        }
    }
}

/// Everything the official augmentation produced for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct OfficialPlan {
    /// The virtual car.
    pub car: VirtualCar,
    /// The car's positions as the outputs place it, t = 0..=T ([`VirtualCar::motion`]).
    pub motion: Vec<Vec2>,
    /// Its track down-sampled to 2 Hz over the horizon, as the network receives it
    /// (`resample_trajs(..., 5, 2)` then `fake_agent_fut_trajs_5hz`), from the box start.
    pub motion_2hz: Vec<Vec2>,
    /// Where the 5 Hz check placed the car after each step (see
    /// [`proximity::checked_car_positions`]).
    pub checked: Vec<Vec2>,
    /// Corner distances ego vs car.
    pub proximity: Proximity,
    /// The safe travel distance.
    pub safe: SafeTravel,
    /// The stop trajectory (re-sampled on `[0, safe]`).
    pub stop: Vec<Vec2>,
    /// The defensive target (what the longitudinal head trains on).
    pub defensive: StyleTarget,
    /// The aggressive target (computed as the official code does; not used by the SOTA
    /// training).
    pub aggressive: StyleTarget,
    /// Whether the ego travels at least `min_travel_m` (the official `valid_flag`).
    pub valid: bool,
}

/// `resample_trajs(points, 5, 2)`: linear interpolation in time from 5 Hz to 2 Hz over the
/// same duration (`int(duration * 2) + 1` points).
pub fn resample_5hz_to_2hz(points: &[Vec2]) -> Vec<Vec2> {
    let n = points.len();
    if n < 2 {
        return points.to_vec();
    }
    let steps_5hz = n - 1;
    // duration = steps / 5 s; 2 Hz points = floor(duration * 2) + 1 = floor(2 steps / 5) + 1.
    let m = 2 * steps_5hz / 5 + 1;
    let duration = steps_5hz as f32 / 5.0;
    linspace(duration, m)
        .map(|t| {
            let x = t * 5.0;
            let j = (x.floor() as usize).min(n - 2);
            let r = x - j as f32;
            points[j] * (1.0 - r) + points[j + 1] * r
        })
        .collect()
}

/// Runs the official augmentation on `scene` with the frame's random stream.
pub fn plan(scene: &Scene, rng: &mut impl Rng, cfg: &AugmentConfig) -> OfficialPlan {
    let car = sample_virtual_car(rng, &scene.path, &scene.ego);
    plan_for_car(scene, car, cfg)
}

/// The official distances, safe distance and targets of `scene` against a given `car`.
pub fn plan_for_car(scene: &Scene, car: VirtualCar, cfg: &AugmentConfig) -> OfficialPlan {
    let o = &cfg.official;
    let motion = car.motion();
    let steps = scene.ego.len().saturating_sub(1);
    let checked = checked_car_positions(car.start, &car.track, steps, o.agent_timing);
    let car_boxes = heading_boxes(car.start, car.yaw, &checked, car.width, car.length);
    let Targets {
        proximity,
        safe,
        stop,
        defensive,
        aggressive,
    } = relabel(
        &scene.ego,
        &car_boxes,
        car.collision_index,
        o.safety_threshold_m,
    );
    let rel: Vec<Vec2> = car.track.iter().map(|p| *p - car.start).collect();
    let motion_2hz = resample_5hz_to_2hz(&rel)
        .into_iter()
        .map(|p| car.start + p - rel.first().copied().unwrap_or(Vec2::ZERO))
        .collect();
    OfficialPlan {
        motion,
        motion_2hz,
        checked,
        proximity,
        safe,
        stop,
        defensive,
        aggressive,
        valid: scene.travel_m() >= o.min_travel_m,
        car,
    }
}

/// The slot the fake box takes among the frame's agents. The network drops the last of its
/// top-`num_agents` perceived agents (by confidence) and puts the fake box in: ranking valid
/// agents by confidence (ties: lower index first) with padding after them, the slot ranked
/// `min(num_agents, slots) - 1` is replaced. `None` for zero slots.
pub fn replaced_slot(agents: &[Agent], num_agents: usize) -> Option<usize> {
    if agents.is_empty() || num_agents == 0 {
        return None;
    }
    let mut order: Vec<usize> = (0..agents.len()).collect();
    order.sort_by(|&i, &j| {
        let (a, b) = (&agents[i], &agents[j]);
        b.valid
            .cmp(&a.valid)
            .then(b.confidence.total_cmp(&a.confidence))
            .then(i.cmp(&j))
    });
    order.get(num_agents.min(agents.len()) - 1).copied()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::insertion::tests::agent;

    use crate::config::AgentTiming;
    use virtual_car::{Geometry, straight_track};

    /// Ego straight ahead at `v` m/s for 3 s (5 Hz) on a straight 2 m path.
    pub(crate) fn scene(v: f32) -> Scene {
        Scene {
            path: (0..=15).map(|i| Vec2::new(0.0, 2.0 * i as f32)).collect(),
            ego: (0..=15)
                .map(|t| Vec2::new(0.0, v * 0.2 * t as f32))
                .collect(),
        }
    }

    fn car(geometry: Geometry, start: Vec2, index: usize, arrival: usize, s: &Scene) -> VirtualCar {
        let cp = s.path[index];
        let track = straight_track(start, cp, arrival, s.ego.len());
        let d = track[1] - track[0];
        VirtualCar {
            geometry,
            collision_index: index,
            collision_point: cp,
            arrival_step: arrival,
            start,
            width: 2.0,
            length: 4.5,
            yaw: d.y.atan2(d.x),
            speed_attr_mps: track[15].dist(track[0]) / 3.0,
            track,
        }
    }

    fn consistent() -> AugmentConfig {
        let mut cfg = AugmentConfig::default();
        cfg.official.agent_timing = AgentTiming::Consistent;
        cfg
    }

    #[test]
    fn close_crossing_stops_the_ego_short_of_the_car() {
        // Ego at 8 m/s (1.6 m per step). A car 9 m to the right of path point 7 (14 m ahead)
        // crosses it at step 7 (1.4 s), when the ego's front is at 13.2 m.
        let s = scene(8.0);
        let c = car(Geometry::CloseCrossing, Vec2::new(9.0, 14.0), 7, 7, &s);
        let p = plan_for_car(&s, c, &consistent());
        assert!(
            p.proximity.min_distance_m < 3.0,
            "{}",
            p.proximity.min_distance_m
        );
        assert!(!p.defensive.kept && !p.aggressive.kept);
        // The leading safe run ends before the ego gets within 5 m of the car's corners.
        let cur = p.proximity.current();
        let last = p.safe.last_safe_motion.expect("the first steps are safe");
        assert!(
            cur[..=last].iter().all(|d| *d > 5.0) && cur[last + 1] <= 5.0,
            "{cur:?}"
        );
        let stop = p.safe.stop_entry.expect("a stop entry");
        assert!((p.safe.distance_m - 1.6 * stop as f32).abs() < 1e-3);
        // The defensive target is the stop trajectory: uniform steps, ending at the safe distance.
        let end = p.defensive.traj[15];
        assert!((end.y - p.safe.distance_m.max(0.1)).abs() < 1e-3, "{end:?}");
        assert!(p.valid);
    }

    #[test]
    fn far_crossing_behind_the_ego_keeps_the_original() {
        // A car 22 m to the left of path point 2 (4 m ahead) arrives at step 15: by then the
        // ego (at 10 m/s) is 30 m ahead; the car never comes within 4 m.
        let s = scene(10.0);
        let c = car(Geometry::FarCrossing, Vec2::new(-22.0, 4.0), 2, 15, &s);
        let p = plan_for_car(&s, c, &consistent());
        assert!(
            p.proximity.min_distance_m >= 4.0,
            "{}",
            p.proximity.min_distance_m
        );
        assert!(p.defensive.kept && p.aggressive.kept);
        assert_eq!(p.defensive.traj, s.ego);
    }

    #[test]
    fn rear_side_car_alongside_is_aggressive_but_not_defensive() {
        // A car 5.5 m to the left (centre to centre) at the ego's speed: the corner gap is
        // 5.5 - 0.925 - 1.0 = 3.575 m throughout, so the aggressive rule (>= 3) keeps the
        // original and the defensive one (>= 4) does not.
        let s = scene(8.0);
        let start = Vec2::new(-5.5, 0.0);
        let track: Vec<Vec2> = s.ego.iter().map(|p| *p + start).collect();
        let c = VirtualCar {
            geometry: Geometry::RearSide,
            collision_index: 5,
            collision_point: s.path[5],
            arrival_step: 4,
            start,
            width: 2.0,
            length: 2.0 * proximity::EGO_HALF_LENGTH_M,
            yaw: std::f32::consts::FRAC_PI_2,
            speed_attr_mps: 8.0,
            track,
        };
        let p = plan_for_car(&s, c, &consistent());
        assert!(
            (p.proximity.min_distance_m - 3.575).abs() < 1e-3,
            "{}",
            p.proximity.min_distance_m
        );
        assert!((p.proximity.trend()).abs() < 1e-4);
        assert!(p.aggressive.kept && !p.defensive.kept);
        // Never above 5 m: nothing is safe, the stop trajectory creeps the official 0.1 m.
        assert_eq!(p.safe.stop_entry, None);
        assert!((p.defensive.traj[15].y - 0.1).abs() < 1e-5);
    }

    #[test]
    fn official_timing_checks_the_car_near_its_start() {
        // The same close crossing under the official timing: the checked car barely moves in
        // the first steps (a fraction of its speed), unlike its real track.
        let s = scene(8.0);
        let c = car(Geometry::CloseCrossing, Vec2::new(6.0, 8.0), 4, 5, &s);
        let p = plan_for_car(&s, c.clone(), &AugmentConfig::default());
        let q = plan_for_car(&s, c, &consistent());
        assert!((q.checked[0].x - 4.8).abs() < 1e-4); // real: 6 - 1.2
        assert!(
            (p.checked[0].x - (6.0 - 0.4 * 1.2)).abs() < 1e-4,
            "{:?}",
            p.checked[0]
        );
        assert_eq!(p.motion, q.motion);
    }

    #[test]
    fn validity_is_the_straight_line_travel() {
        let s = scene(5.0 / 3.0 - 0.01); // ends 4.97 m away
        assert!(s.travel_m() < 5.0);
        let c = car(Geometry::FarCrossing, Vec2::new(-22.0, 4.0), 2, 15, &s);
        assert!(!plan_for_car(&s, c, &consistent()).valid);
        assert!(scene(5.0 / 3.0 + 0.01).travel_m() >= 5.0);
    }

    #[test]
    fn resampling_to_2hz_by_hand() {
        let p: Vec<Vec2> = (0..16).map(|t| Vec2::new(t as f32, 0.0)).collect();
        let q = resample_5hz_to_2hz(&p);
        assert_eq!(q.len(), 7);
        for (i, v) in q.iter().enumerate() {
            assert!((v.x - 2.5 * i as f32).abs() < 1e-5, "{q:?}");
        }
    }

    #[test]
    fn the_replaced_slot_is_the_last_of_the_top_k() {
        let a = [
            agent(0.9, true),
            agent(0.2, true),
            agent(0.5, true),
            agent(0.7, true),
        ];
        assert_eq!(replaced_slot(&a, 3), Some(2)); // ranks: 0.9, 0.7, 0.5 <- third
        assert_eq!(replaced_slot(&a, 30), Some(1)); // fewer than 30: the lowest
        let b = [agent(0.9, true), agent(0.95, false), agent(0.3, true)];
        assert_eq!(replaced_slot(&b, 30), Some(1)); // padding ranks last
        assert_eq!(replaced_slot(&b, 2), Some(2));
        assert_eq!(replaced_slot(&[], 30), None);
    }
}
