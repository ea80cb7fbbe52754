//! The relabelled ego targets of the official augmentation: the safe travel distance, the
//! trajectory that stops there, and the defensive / aggressive choice between it and the
//! original.
//!
//! Source: `projects_sp/mmdet3d_plugin/datasets/utils.py`: `generate_collision_positions`
//! (safe travel distance), `generate_stop_trajs` (uniform re-sampling in distance along the
//! original trajectory) and `generate_two_style_trajs` (the keep rules).

use crate::geometry::{AgentBox, Vec2, linspace, vertex_arc_lengths};
use crate::official::proximity::{LOOK_AHEAD_STEPS, Proximity, ego_boxes, proximity};

/// Below this average speed up to the collision index (m per step) the ego is treated as
/// standing and the safe distance is 0 (`min_speed=0.1`).
pub const MIN_SPEED_M_PER_STEP: f32 = 0.1;
/// The stop trajectory travels at least this far (m): `generate_stop_trajs` raises a safe
/// distance below `min_speed = 0.1` to 0.1 (then caps it at the trajectory's length).
pub const MIN_STOP_TRAVEL_M: f32 = 0.1;

/// The safe travel distance and how it was found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeTravel {
    /// How far the ego may travel along its trajectory (m).
    pub distance_m: f32,
    /// Last entry of the leading run of same-step distances above the threshold, looked at
    /// up to the collision index (`max_safe_motion_idx`); `None` if the first is not.
    pub last_safe_motion: Option<usize>,
    /// The entry chosen (`safe_idx`): the latest of that run whose look-ahead distances are
    /// all above the threshold; `None` if there is none (distance 0).
    pub stop_entry: Option<usize>,
    /// Whether the average-speed rule forced the distance to 0.
    pub too_slow: bool,
}

/// `generate_collision_positions` for the ego trajectory `ego` (t = 0..=T), the car's
/// collision index and the proximity rows.
///
/// The distance is the arc length at trajectory *point* `stop_entry`, while that entry's
/// check was of the ego after step `stop_entry + 1` (see [`crate::official::proximity`]): the
/// official code stops one step short of the position it checked. The collision index is a
/// drive-path index used here as a time bound, as in the official code.
pub fn safe_travel(
    ego: &[Vec2],
    collision_index: usize,
    threshold_m: f32,
    proximity: &Proximity,
) -> SafeTravel {
    let cum = vertex_arc_lengths(ego);
    let rows = &proximity.distances;
    let bound = (collision_index + 1).min(ego.len()).min(rows.len());
    let mut last_safe_motion = None;
    for (i, row) in rows.iter().enumerate().take(bound) {
        if row.first().is_some_and(|d| *d > threshold_m) {
            last_safe_motion = Some(i);
        } else {
            break;
        }
    }
    let stop_entry = last_safe_motion.and_then(|last| {
        (0..=last)
            .rev()
            .find(|&i| rows[i].iter().skip(1).all(|d| *d > threshold_m))
    });
    let mut distance_m = stop_entry.map_or(0.0, |i| cum[i]);
    let mut too_slow = false;
    if collision_index > 0 {
        let reach = cum
            .get(collision_index)
            .or(cum.last())
            .copied()
            .unwrap_or(0.0);
        if reach / (collision_index as f32) < MIN_SPEED_M_PER_STEP {
            distance_m = 0.0;
            too_slow = true;
        }
    }
    SafeTravel {
        distance_m,
        last_safe_motion,
        stop_entry,
        too_slow,
    }
}

/// `generate_stop_trajs`: as many points as `ego`, uniformly spaced in distance on
/// `[0, d]` along `ego`, with `d` the safe distance raised to [`MIN_STOP_TRAVEL_M`] and capped
/// at the trajectory's length. The lateral shape is the original's.
pub fn stop_trajectory(ego: &[Vec2], safe_m: f32) -> Vec<Vec2> {
    let n = ego.len();
    if n == 0 {
        return Vec::new();
    }
    let cum = vertex_arc_lengths(ego);
    let total = cum[n - 1];
    let d = safe_m.max(MIN_STOP_TRAVEL_M).min(total);
    let mut seg = 0usize;
    linspace(d, n)
        .map(|target| {
            while seg + 1 < n - 1 && cum[seg + 1] < target {
                seg += 1;
            }
            let (a, b) = (ego[seg], ego[(seg + 1).min(n - 1)]);
            let len = cum[(seg + 1).min(n - 1)] - cum[seg];
            let r = if len > 1e-4 {
                (target - cum[seg]) / len
            } else {
                0.0
            };
            a * (1.0 - r) + b * r
        })
        .collect()
}

/// A keep rule of `generate_two_style_trajs`: keep the original trajectory when the minimum
/// same-step distance is at least `keep_m`, or when the distance trend is above
/// `trend_above` and the minimum at least `trend_keep_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeepRule {
    /// Minimum distance that always keeps the original (m).
    pub keep_m: f32,
    /// Trend (m per step) above which the lower minimum applies.
    pub trend_above: f32,
    /// Minimum distance that keeps the original when the car moves away (m).
    pub trend_keep_m: f32,
}

impl KeepRule {
    /// Whether the original trajectory is kept.
    pub fn keeps(&self, min_distance_m: f32, trend: f32) -> bool {
        min_distance_m >= self.keep_m
            || (trend > self.trend_above && min_distance_m >= self.trend_keep_m)
    }
}

/// The defensive rule: keep if min >= 4 m, or trend > 1 and min >= 3 m.
pub const DEFENSIVE: KeepRule = KeepRule {
    keep_m: 4.0,
    trend_above: 1.0,
    trend_keep_m: 3.0,
};

/// The aggressive rule: keep if min >= 3 m, or trend > 0.5 and min >= 2 m.
pub const AGGRESSIVE: KeepRule = KeepRule {
    keep_m: 3.0,
    trend_above: 0.5,
    trend_keep_m: 2.0,
};

/// One style's target.
#[derive(Debug, Clone, PartialEq)]
pub struct StyleTarget {
    /// Whether the original trajectory was kept (else it is the stop trajectory).
    pub kept: bool,
    /// The target positions, t = 0..=T.
    pub traj: Vec<Vec2>,
}

/// One branch's relabelling against its car: the corner distances, the safe distance, the
/// stop trajectory and both targets.
#[derive(Debug, Clone, PartialEq)]
pub struct Targets {
    /// Corner distances ego vs car.
    pub proximity: Proximity,
    /// The safe travel distance.
    pub safe: SafeTravel,
    /// The stop trajectory (re-sampled on `[0, safe]`).
    pub stop: Vec<Vec2>,
    /// The defensive target.
    pub defensive: StyleTarget,
    /// The aggressive target.
    pub aggressive: StyleTarget,
}

/// The official chain of one branch (`calculate_safe_distance` with look-ahead 3,
/// `generate_collision_positions`, `generate_stop_trajs`, `generate_two_style_trajs`): the ego
/// trajectory `ego` (t = 0..=T) against the car's boxes after each step.
pub fn relabel(
    ego: &[Vec2],
    car_boxes: &[AgentBox],
    collision_index: usize,
    threshold_m: f32,
) -> Targets {
    let proximity = proximity(&ego_boxes(ego), car_boxes, LOOK_AHEAD_STEPS);
    let safe = safe_travel(ego, collision_index, threshold_m, &proximity);
    let stop = stop_trajectory(ego, safe.distance_m);
    let defensive = style_target(&DEFENSIVE, &proximity, ego, &stop);
    let aggressive = style_target(&AGGRESSIVE, &proximity, ego, &stop);
    Targets {
        proximity,
        safe,
        stop,
        defensive,
        aggressive,
    }
}

/// Applies `rule` to choose between `original` and `stop`.
pub fn style_target(
    rule: &KeepRule,
    proximity: &Proximity,
    original: &[Vec2],
    stop: &[Vec2],
) -> StyleTarget {
    let kept = rule.keeps(proximity.min_distance_m, proximity.trend());
    StyleTarget {
        kept,
        traj: if kept {
            original.to_vec()
        } else {
            stop.to_vec()
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Plane;

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-4
    }

    fn rows(current: &[f32], ahead: f32) -> Proximity {
        let n = current.len();
        let distances: Vec<Vec<f32>> = current
            .iter()
            .enumerate()
            .map(|(t, &d)| {
                let mut r = vec![d];
                r.extend(std::iter::repeat_n(ahead, 3.min(n - t - 1)));
                r
            })
            .collect();
        let min = current.iter().copied().fold(f32::INFINITY, f32::min);
        Proximity {
            distances,
            min_distance_m: min,
            min_entry: current.iter().position(|d| *d == min),
        }
    }

    fn straight(step: f32) -> Vec<Vec2> {
        (0..=15).map(|t| Vec2::new(0.0, step * t as f32)).collect()
    }

    #[test]
    fn safe_travel_by_hand() {
        let ego = straight(1.0);
        // Same-step distances fall below 5 m at entry 4; look-ahead rows say 9 m.
        let p = rows(
            &[
                9.0, 8.0, 7.0, 6.0, 4.0, 3.0, 9.0, 9.0, 9.0, 9.0, 9.0, 9.0, 9.0, 9.0, 9.0,
            ],
            9.0,
        );
        let s = safe_travel(&ego, 9, 5.0, &p);
        assert_eq!(s.last_safe_motion, Some(3));
        assert_eq!(s.stop_entry, Some(3));
        // Point 3 of the trajectory: 3 m (one step short of the checked position, 4 m).
        assert!(close(s.distance_m, 3.0));
        // The collision index bounds the scan: with index 1 only entries 0 and 1 are looked at.
        let s = safe_travel(&ego, 1, 5.0, &p);
        assert_eq!((s.last_safe_motion, s.stop_entry), (Some(1), Some(1)));
        // An unsafe look-ahead moves the stop back.
        let mut p2 = p.clone();
        p2.distances[3][2] = 4.9;
        p2.distances[2][3] = 5.0; // not strictly above
        let s = safe_travel(&ego, 9, 5.0, &p2);
        assert_eq!(s.stop_entry, Some(1));
        assert!(close(s.distance_m, 1.0));
        // Unsafe at the first entry: nothing is safe, distance 0.
        let p3 = rows(&[4.0, 9.0, 9.0], 9.0);
        let s = safe_travel(&ego, 9, 5.0, &p3);
        assert_eq!(
            (s.last_safe_motion, s.stop_entry, s.distance_m),
            (None, None, 0.0)
        );
        // Standing ego: 0.05 m per step < 0.1 -> 0.
        let s = safe_travel(&straight(0.05), 5, 5.0, &p);
        assert!(s.too_slow && s.distance_m == 0.0);
    }

    #[test]
    fn stop_trajectory_is_uniform_in_distance_along_the_original() {
        // L-shaped original: 8 m up, then right; 15 steps.
        let ego: Vec<Vec2> = (0..=15)
            .map(|t| {
                let s = t as f32;
                if s <= 8.0 {
                    Vec2::new(0.0, s)
                } else {
                    Vec2::new(s - 8.0, 8.0)
                }
            })
            .collect();
        let stop = stop_trajectory(&ego, 10.5);
        assert_eq!(stop.len(), 16);
        for (i, p) in stop.iter().enumerate() {
            let want = crate::geometry::point_at(&ego, 0.7 * i as f32).0;
            assert!(p.dist(want) < 1e-4, "point {i}: {p:?} vs {want:?}");
        }
        assert!(stop[15].dist(Vec2::new(2.5, 8.0)) < 1e-4, "{:?}", stop[15]);
        // Raised to 0.1 m, capped at the length.
        assert!(close(stop_trajectory(&ego, 0.0)[15].y, 0.1));
        assert!(stop_trajectory(&ego, 99.0)[15].dist(ego[15]) < 1e-4);
    }

    #[test]
    fn keep_rules_by_hand() {
        assert!(DEFENSIVE.keeps(4.0, -3.0));
        assert!(!DEFENSIVE.keeps(3.99, 1.0));
        assert!(DEFENSIVE.keeps(3.0, 1.01));
        assert!(!DEFENSIVE.keeps(2.99, 5.0));
        assert!(AGGRESSIVE.keeps(3.0, -1.0));
        assert!(AGGRESSIVE.keeps(2.0, 0.51));
        assert!(!AGGRESSIVE.keeps(2.0, 0.5));
        assert!(!AGGRESSIVE.keeps(1.99, 9.0));
        // Trend = mean step change of the same-step distance.
        let p = rows(&[3.5, 5.0, 6.5, 8.0], 9.0);
        assert!(close(p.trend(), 1.5));
        let (orig, stop) = (straight(1.0), stop_trajectory(&straight(1.0), 2.0));
        let d = style_target(&DEFENSIVE, &p, &orig, &stop);
        assert!(d.kept && d.traj == orig); // 3.5 >= 3 with trend 1.5 > 1
        let p = rows(&[3.5, 3.4, 3.3, 3.2], 9.0);
        let d = style_target(&DEFENSIVE, &p, &orig, &stop);
        assert!(!d.kept && d.traj == stop);
        assert!(style_target(&AGGRESSIVE, &p, &orig, &stop).kept);
    }
}
