//! The 2 Hz branch of the official augmentation: a second, independent virtual car checked
//! against the ego's 2 Hz trajectory, with its own safe distance and defensive / aggressive
//! 2 Hz targets.
//!
//! Source: `projects_sp/mmdet3d_plugin/datasets/utils.py generate_fake_bbox`: besides the 5 Hz
//! car ([`super::plan`]) it draws `generated_bbox = generate_bbox_attritube(trajs, drive_path,
//! paramters_dict)` on the 2 Hz ground truth `trajs` (`gt_ego_fut_trajs`, 6 steps of 0.5 s)
//! with the 2 Hz table ([`TABLE_2HZ`]), compares it with `compute_min_distance_between_vehicles
//! (..., ego_frecy=2)` (same rate as the car: no interpolation, so the car is checked where its
//! track is), and derives `safe_travel_dist`, `generate_stop_trajs`, and
//! `generate_two_style_trajs` on the 2 Hz trajectory. It returns `fake_bboxes_3d`,
//! `fake_agent_fut_trajs`, `fake_defensive_ego_fut_trajs`, `fake_aggressive_ego_fut_trajs` and
//! `aggressive_valid` (the 2 Hz aggressive rule; it replaces the flag the 5 m validity set).
//! The SOTA training reads the 5 Hz keys only; this branch is produced and recorded as the
//! official code does (docs/augmentation.md, "The 2 Hz branch").

use rand::Rng;

use super::Scene;
use super::proximity::{checked_car_positions, heading_boxes};
use super::targets::{Targets, relabel};
use super::virtual_car::{TABLE_2HZ, VirtualCar, sample_car};
use crate::config::{AgentTiming, AugmentConfig};
use crate::geometry::Vec2;

/// Step length of the 2 Hz branch (s).
pub const STEP_2HZ_S: f32 = 0.5;

/// What the 2 Hz branch produced for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct TwoHzPlan {
    /// The ego's 2 Hz trajectory, t = 0..=T₂ ([`Scene::ego_2hz`]).
    pub ego: Vec<Vec2>,
    /// The 2 Hz virtual car; its track has one point per drive-path point (the official
    /// `num_t = len(drive_path)`), at 0.5 s steps.
    pub car: VirtualCar,
    /// Distances, safe distance, stop trajectory and the 2 Hz targets:
    /// `fake_defensive_ego_fut_trajs`, and `fake_aggressive_ego_fut_trajs` whose `kept` is the
    /// official `aggressive_valid`.
    pub targets: Targets,
}

/// Draws the 2 Hz car with the frame's random stream and runs the branch.
pub fn plan(scene: &Scene, rng: &mut impl Rng, cfg: &AugmentConfig) -> TwoHzPlan {
    let ego = scene.ego_2hz();
    let car = sample_car(rng, &scene.path, &ego, &TABLE_2HZ, scene.path.len());
    plan_for_car(ego, car, cfg)
}

/// The 2 Hz branch of `ego` (the 2 Hz trajectory, t = 0..=T₂) against a given `car`.
pub fn plan_for_car(ego: Vec<Vec2>, car: VirtualCar, cfg: &AugmentConfig) -> TwoHzPlan {
    let steps = car.track.len().saturating_sub(1);
    // Same rate for ego and car: the car's real positions (the 5 Hz timing quirk is absent).
    let checked = checked_car_positions(car.start, &car.track, steps, AgentTiming::Consistent);
    let car_boxes = heading_boxes(car.start, car.yaw, &checked, car.width, car.length);
    let targets = relabel(
        &ego,
        &car_boxes,
        car.collision_index,
        cfg.official.safety_threshold_m,
    );
    TwoHzPlan { ego, car, targets }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::frame_rng;
    use crate::geometry::Plane;
    use crate::official::tests::scene;
    use crate::official::virtual_car::{Geometry, straight_track};

    #[test]
    fn the_2hz_ego_is_the_5hz_one_every_half_second() {
        let e = scene(8.0).ego_2hz();
        assert_eq!(e.len(), 7);
        for (k, p) in e.iter().enumerate() {
            assert!((p.y - 4.0 * k as f32).abs() < 1e-4, "{e:?}");
        }
    }

    #[test]
    fn every_2hz_draw_follows_the_2hz_table() {
        let s = scene(8.0);
        let cfg = AugmentConfig::default();
        for id in 0..400 {
            let p = plan(&s, &mut frame_rng(5, id), &cfg);
            let r = TABLE_2HZ.ranges(p.car.geometry);
            assert!((r.collision_index[0]..r.collision_index[1]).contains(&p.car.collision_index));
            assert!((r.arrival_step[0]..r.arrival_step[1]).contains(&p.car.arrival_step));
            assert_eq!(p.car.track.len(), s.path.len());
            assert_eq!(p.car.track[p.car.arrival_step], p.car.collision_point);
            // Six 2 Hz steps compared, look-ahead 3 (fewer at the end).
            let lens: Vec<usize> = p.targets.proximity.distances.iter().map(Vec::len).collect();
            assert_eq!(lens, vec![4, 4, 4, 3, 2, 1]);
            assert_eq!(p.targets.defensive.traj.len(), 7);
            // The defensive rule is stricter: it never keeps what the aggressive one stops.
            assert!(!p.targets.defensive.kept || p.targets.aggressive.kept);
            if p.car.geometry == Geometry::RearSide {
                assert_eq!(p.car.start.y, -6.0); // uniform(6, 6): always the upper bound
            }
        }
    }

    #[test]
    fn a_close_crossing_at_2hz_stops_the_ego_by_hand() {
        // Ego at 8 m/s: 4 m per 2 Hz step. A car 6 m to the right of path point 2 (4 m ahead)
        // reaches it at step 2 (1 s) and goes on at 3 m per step.
        let s = scene(8.0);
        let cp = s.path[2];
        let start = Vec2::new(6.0, 4.0);
        let track = straight_track(start, cp, 2, s.path.len());
        let car = VirtualCar {
            geometry: Geometry::CloseCrossing,
            collision_index: 2,
            collision_point: cp,
            arrival_step: 2,
            start,
            width: 2.0,
            length: 4.5,
            yaw: std::f32::consts::PI,
            speed_attr_mps: track[15].dist(track[0]) / 3.0,
            track,
        };
        let p = plan_for_car(s.ego_2hz(), car, &AugmentConfig::default());
        // After step 1 the ego (front at 4 + 2.04 m) and the car (3 m right of the path at
        // y = 4) are within 5 m: nothing is safe, the stop trajectory creeps 0.1 m.
        assert!(
            p.targets.proximity.distances[0][0] < 5.0,
            "{:?}",
            p.targets.proximity.distances
        );
        assert_eq!(p.targets.safe.stop_entry, None);
        assert!(!p.targets.defensive.kept && !p.targets.aggressive.kept);
        assert!(
            (p.targets.defensive.traj[6].y - 0.1).abs() < 1e-5,
            "{:?}",
            p.targets.defensive.traj
        );
    }
}
