//! Corner distances between the ego and the virtual car over the horizon, with look-ahead.
//!
//! Source: `projects_sp/mmdet3d_plugin/datasets/utils.py`: `compute_min_distance_between_vehicles`
//! (which positions are compared), `compute_corners_torch` (boxes from per-step displacements:
//! the heading of each step, kept from the previous step when the step is shorter than 0.1 m)
//! and `calculate_safe_distance` (`max_look_ahead = 3`, closest corner pair), plus
//! `interpolate_traj` for the 5 Hz timing quirk ([`AgentTiming::Official`]).
//!
//! Both tracks are compared from their first *future* step: entry `t` of [`Proximity::distances`]
//! is the ego after step `t + 1` against the car after steps `t + 1 ..= t + 1 + look-ahead`.

use crate::config::AgentTiming;
use crate::geometry::{AgentBox, Plane, Vec2, min_corner_distance};

/// Half the ego's length (m): the `compute_corners_torch` default.
pub const EGO_HALF_LENGTH_M: f32 = 2.042;
/// Half the ego's width (m): the `compute_corners_torch` default.
pub const EGO_HALF_WIDTH_M: f32 = 0.925;
/// The ego's initial heading (rad): the official `3.14 / 2`, deliberately not π/2.
#[allow(clippy::approx_constant)]
pub const EGO_INITIAL_YAW: f32 = 3.14 / 2.0;
/// Steps shorter than this keep the previous heading (`safe_atan2`: magnitude < 1e-1 m).
pub const MIN_HEADING_STEP_M: f32 = 0.1;
/// Future steps of the car checked against each ego step (`max_look_ahead=3`).
pub const LOOK_AHEAD_STEPS: usize = 3;

/// Boxes after each step of a track: `positions` are the centres after steps 1..; the
/// heading of step `t` is the direction from the previous centre (`start` for the first),
/// kept from the previous step (first: `initial_yaw`) when the step is under
/// [`MIN_HEADING_STEP_M`].
pub fn heading_boxes(
    start: Vec2,
    initial_yaw: f32,
    positions: &[Vec2],
    width: f32,
    length: f32,
) -> Vec<AgentBox> {
    let mut prev = start;
    let mut yaw = initial_yaw;
    positions
        .iter()
        .map(|&p| {
            let d = p - prev;
            if d.norm() >= MIN_HEADING_STEP_M {
                yaw = d.y.atan2(d.x);
            }
            prev = p;
            AgentBox {
                center: p,
                width,
                length,
                yaw,
            }
        })
        .collect()
}

/// The ego's boxes after each step of its 5 Hz trajectory `ego` (t = 0..=T).
pub fn ego_boxes(ego: &[Vec2]) -> Vec<AgentBox> {
    let start = ego.first().copied().unwrap_or(Vec2::ZERO);
    heading_boxes(
        start,
        EGO_INITIAL_YAW,
        ego.get(1..).unwrap_or(&[]),
        2.0 * EGO_HALF_WIDTH_M,
        2.0 * EGO_HALF_LENGTH_M,
    )
}

/// Where the 5 Hz check places the car after steps 1..=`steps`, given its box start `start`
/// and its generated 5 Hz `track` (relative increments are what the official code passes).
///
/// [`AgentTiming::Consistent`]: `start + track[t] - track[0]`, the car's real positions.
///
/// [`AgentTiming::Official`]: the official 5 Hz call treats the track as 2 Hz and runs it
/// through `interpolate_traj`, which first cumulates it (though it already holds positions),
/// interpolates those sums at 5 Hz times (m / 5 s against k / 2 s), and returns their
/// differences with a leading zero; those differences are then differenced again and summed
/// back on the box start. Net effect: after step `t` the car is checked at
/// `start + C(t/5) - C((t-1)/5)`, where `C` is the piecewise-linear interpolation of the
/// running sums `Σ_{j<=k} (track[j] - start)` placed at `k / 2` s.
pub fn checked_car_positions(
    start: Vec2,
    track: &[Vec2],
    steps: usize,
    timing: AgentTiming,
) -> Vec<Vec2> {
    let first = track.first().copied().unwrap_or(start);
    match timing {
        AgentTiming::Consistent => (1..=steps)
            .map(|t| {
                let p = track.get(t).copied().unwrap_or(first);
                if first == start {
                    p
                } else {
                    start + (p - first)
                }
            })
            .collect(),
        AgentTiming::Official => {
            // Running sums of the positions relative to the box start (`fake_traj - init`).
            let mut sums = Vec::with_capacity(track.len());
            let mut acc = Vec2::ZERO;
            for p in track {
                acc += *p - start;
                sums.push(acc);
            }
            let n = sums.len();
            // C(m / 5 s) with the inputs at k / 2 s; exact in integers: k = floor(2m / 5),
            // alpha = (2m - 5k) / 5.
            let c = |m: usize| -> Vec2 {
                if n == 0 {
                    return Vec2::ZERO;
                }
                let k = 2 * m / 5;
                if k + 1 >= n {
                    return sums[n - 1];
                }
                let alpha = (2 * m - 5 * k) as f32 / 5.0;
                sums[k] * (1.0 - alpha) + sums[k + 1] * alpha
            };
            (1..=steps).map(|t| start + (c(t) - c(t - 1))).collect()
        }
    }
}

/// Corner distances between the ego and the car.
#[derive(Debug, Clone, PartialEq)]
pub struct Proximity {
    /// Entry `t`: the distance at step `t + 1` followed by the look-ahead distances (car at
    /// steps `t + 2 ..`), as many as remain up to [`LOOK_AHEAD_STEPS`].
    pub distances: Vec<Vec<f32>>,
    /// The smallest same-step distance (`min_distance`); infinite when there are no steps.
    pub min_distance_m: f32,
    /// Its entry (first one on ties).
    pub min_entry: Option<usize>,
}

impl Proximity {
    /// Same-step distances, one per entry.
    pub fn current(&self) -> Vec<f32> {
        self.distances
            .iter()
            .map(|d| d.first().copied().unwrap_or(f32::INFINITY))
            .collect()
    }

    /// Mean change of the same-step distance per step (`torch.mean(torch.diff(...))`): > 0
    /// when the car moves away. 0 with fewer than two entries.
    pub fn trend(&self) -> f32 {
        let c = self.current();
        if c.len() < 2 {
            return 0.0;
        }
        let diffs: f32 = c.windows(2).map(|w| w[1] - w[0]).sum();
        diffs / (c.len() - 1) as f32
    }
}

/// `calculate_safe_distance` over the common steps of `ego` and `car` boxes.
pub fn proximity(ego: &[AgentBox], car: &[AgentBox], look_ahead: usize) -> Proximity {
    let steps = ego.len().min(car.len());
    let mut min_distance_m = f32::INFINITY;
    let mut min_entry = None;
    let distances = (0..steps)
        .map(|t| {
            let ahead = look_ahead.min(steps - t - 1);
            let row: Vec<f32> = (0..=ahead)
                .map(|k| min_corner_distance(&ego[t], &car[t + k]))
                .collect();
            if row[0] < min_distance_m {
                min_distance_m = row[0];
                min_entry = Some(t);
            }
            row
        })
        .collect();
    Proximity {
        distances,
        min_distance_m,
        min_entry,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-4
    }

    #[test]
    fn headings_follow_the_steps_and_hold_through_stops() {
        let pos = [
            Vec2::new(0.0, 1.0),
            Vec2::new(0.0, 1.05),
            Vec2::new(1.0, 1.05),
        ];
        let b = heading_boxes(Vec2::ZERO, 0.3, &pos, 2.0, 4.0);
        assert!(close(b[0].yaw, std::f32::consts::FRAC_PI_2));
        assert!(close(b[1].yaw, std::f32::consts::FRAC_PI_2)); // 5 cm: kept
        assert!(close(b[2].yaw, 0.0));
        // A standing ego keeps the official initial yaw 3.14 / 2.
        let e = ego_boxes(&[Vec2::ZERO; 4]);
        assert_eq!(e.len(), 3);
        assert!(
            e.iter()
                .all(|b| b.yaw == 1.57 && b.length == 4.084 && b.width == 1.85)
        );
    }

    #[test]
    fn look_ahead_rows_shrink_at_the_end() {
        let ego = ego_boxes(
            &(0..=6)
                .map(|t| Vec2::new(0.0, t as f32))
                .collect::<Vec<_>>(),
        );
        let car: Vec<AgentBox> = (1..=6)
            .map(|t| AgentBox {
                center: Vec2::new(10.0, t as f32),
                width: 2.0,
                length: 2.0 * EGO_HALF_LENGTH_M,
                yaw: std::f32::consts::FRAC_PI_2,
            })
            .collect();
        let p = proximity(&ego, &car, 3);
        let lens: Vec<usize> = p.distances.iter().map(Vec::len).collect();
        assert_eq!(lens, vec![4, 4, 4, 3, 2, 1]);
        // Parallel, 10 m apart centre to centre: corners 10 - 0.925 - 1 apart.
        assert!(
            close(p.min_distance_m, 10.0 - 0.925 - 1.0),
            "{}",
            p.min_distance_m
        );
        assert_eq!(p.min_entry, Some(0));
        assert!(close(p.trend(), 0.0));
    }

    #[test]
    fn official_timing_by_hand() {
        // Track relative to the start: R_j = j·u with u = (1, 0) per step, start at the origin.
        let track: Vec<Vec2> = (0..16).map(|j| Vec2::new(j as f32, 0.0)).collect();
        // Running sums S_k = k(k+1)/2 at k/2 s. C(0.2) = 0.4·S_1 = 0.4; C(0.4) = 0.8;
        // C(0.6) = 0.8·S_1 + 0.2·S_2 = 1.4.
        let q = checked_car_positions(Vec2::ZERO, &track, 3, AgentTiming::Official);
        assert!(
            close(q[0].x, 0.4) && close(q[1].x, 0.4) && close(q[2].x, 0.6),
            "{q:?}"
        );
        let q = checked_car_positions(Vec2::ZERO, &track, 3, AgentTiming::Consistent);
        assert_eq!(
            q,
            vec![
                Vec2::new(1.0, 0.0),
                Vec2::new(2.0, 0.0),
                Vec2::new(3.0, 0.0)
            ]
        );
        // Exact at the shared instants: C(1.0 s) = S_2 = 3, C(0.8 s) = 0.4·S_1 + 0.6·S_2 = 2.2.
        let q = checked_car_positions(Vec2::ZERO, &track, 5, AgentTiming::Official);
        assert!(close(q[4].x, 3.0 - 2.2), "{q:?}");
    }
}
