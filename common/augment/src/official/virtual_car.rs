//! The virtual car of the official augmentation: its geometry, where it starts, the path point
//! it drives to, when it gets there, its size and its track.
//!
//! Source: `projects_sp/mmdet3d_plugin/datasets/utils.py`, functions `generate_bbox_attritube`
//! (geometry choice and box), `generate_rear_side_bbox`, `genereate_close_bbox`,
//! `generate_far_bbox` (the three geometries) and the two parameter tables of
//! `generate_fake_bbox` (`paramters_dict_5hz`). The tables below are those constants; integer
//! ranges are half-open `[lo, hi)` as numpy's `randint`, real ones `[lo, hi)` as `uniform`.

use rand::{Rng, RngExt};

use crate::frame::Agent;
use crate::geometry::{AgentBox, Plane, Vec2};

/// Fewest path points after the ego the tables can address (the "1.5 s" rear-side collision
/// point is path point 4).
pub const MIN_PATH_POINTS: usize = 4;

/// The official switch between its two 5 Hz tables: a drive path of at most this many points
/// (ego included) takes the "1.5 s" table (`drive_path.shape[0] <= 10`), a longer one the "3 s"
/// table. The SOTA 2 m path has 16 points.
pub const SHORT_TABLE_MAX_POINTS: usize = 10;

/// Lateral displacement of the 5 Hz trajectory above which the ego counts as turning or
/// changing lanes (`is_lateral_movement = lateral_movement > 2`, m).
pub const LATERAL_THRESHOLD_M: f32 = 2.0;

/// Box width range (m), `np.random.uniform(1.5, 2.5)`.
pub const WIDTH_M: [f32; 2] = [1.5, 2.5];
/// Box length range (m), `np.random.uniform(4.0, 5.5)`.
pub const LENGTH_M: [f32; 2] = [4.0, 5.5];

/// Seconds the official `velocity` attribute divides the track length by
/// (`np.linalg.norm(fake_traj[-1] - fake_traj[0]) / 3`).
pub const SPEED_DIVISOR_S: f32 = 3.0;

/// How the virtual car meets the ego.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Geometry {
    /// Starts behind the ego on the side it turns to and drives to a path point
    /// (`generate_rear_side_bbox`).
    RearSide,
    /// Starts a few metres beside a path point and crosses it soon (`genereate_close_bbox`).
    CloseCrossing,
    /// Starts far from a path point and crosses it late (`generate_far_bbox`).
    FarCrossing,
}

impl Geometry {
    /// Code stored in `aug_geometry`: 1 rear-side, 2 close crossing, 3 far crossing (0 none).
    pub fn code(self) -> u8 {
        match self {
            Geometry::RearSide => 1,
            Geometry::CloseCrossing => 2,
            Geometry::FarCrossing => 3,
        }
    }

    /// A short name.
    pub fn name(self) -> &'static str {
        match self {
            Geometry::RearSide => "rear-side",
            Geometry::CloseCrossing => "close crossing",
            Geometry::FarCrossing => "far crossing",
        }
    }

    /// Probabilities of (rear-side, close, far): 0.5/0.25/0.25 when the ego moves laterally
    /// by more than [`LATERAL_THRESHOLD_M`], else 0.25/0.25/0.5 (`generate_bbox_attritube`).
    pub fn probabilities(lateral: bool) -> [f32; 3] {
        if lateral {
            [0.5, 0.25, 0.25]
        } else {
            [0.25, 0.25, 0.5]
        }
    }

    /// Draws a geometry (`np.random.choice(..., p=...)`).
    pub fn sample(rng: &mut impl Rng, lateral: bool) -> Geometry {
        let [rear, close, _] = Self::probabilities(lateral);
        let u: f32 = rng.random();
        if u < rear {
            Geometry::RearSide
        } else if u < rear + close {
            Geometry::CloseCrossing
        } else {
            Geometry::FarCrossing
        }
    }
}

/// One geometry's ranges.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeometryRanges {
    /// Index of the collision point on the 2 m path (ego = 0), `[lo, hi)`.
    pub collision_index: [usize; 2],
    /// 5 Hz step at which the car reaches it, `[lo, hi)`.
    pub arrival_step: [usize; 2],
    /// Crossing geometries: distance of the start from the collision point (m). Rear-side:
    /// lateral offset of the start from the ego (m).
    pub distance_m: [f32; 2],
    /// Rear-side only: the official range of the offset behind the ego (m). The official code
    /// draws `np.random.uniform(rear_offset_range[1], rear_offset_range[1])`, i.e. always the
    /// upper bound; that is reproduced.
    pub rear_offset_m: [f32; 2],
}

/// The three geometries' ranges of one official table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeometryTable {
    /// Rear-side.
    pub rear_side: GeometryRanges,
    /// Close crossing.
    pub close: GeometryRanges,
    /// Far crossing.
    pub far: GeometryRanges,
}

impl GeometryTable {
    /// The ranges of `g`.
    pub fn ranges(&self, g: Geometry) -> &GeometryRanges {
        match g {
            Geometry::RearSide => &self.rear_side,
            Geometry::CloseCrossing => &self.close,
            Geometry::FarCrossing => &self.far,
        }
    }

    /// The table the official code picks for a drive path of `points` points, ego included.
    pub fn for_path(points: usize) -> &'static GeometryTable {
        if points <= SHORT_TABLE_MAX_POINTS {
            &SHORT_TABLE
        } else {
            &LONG_TABLE
        }
    }
}

/// The "3 s" 5 Hz table (`paramters_dict_5hz`, drive path longer than 10 points: SOTA).
pub const LONG_TABLE: GeometryTable = GeometryTable {
    rear_side: GeometryRanges {
        collision_index: [5, 6],
        arrival_step: [4, 20],
        distance_m: [3.0, 4.0],
        rear_offset_m: [5.0, 6.0],
    },
    close: GeometryRanges {
        collision_index: [3, 10],
        arrival_step: [2, 8],
        distance_m: [4.0, 9.0],
        rear_offset_m: [0.0, 0.0],
    },
    far: GeometryRanges {
        collision_index: [2, 5],
        arrival_step: [10, 18],
        distance_m: [20.0, 25.0],
        rear_offset_m: [0.0, 0.0],
    },
};

/// The "1.5 s" 5 Hz table (drive path of at most 10 points).
pub const SHORT_TABLE: GeometryTable = GeometryTable {
    rear_side: GeometryRanges {
        collision_index: [4, 5],
        arrival_step: [2, 8],
        distance_m: [3.0, 4.0],
        rear_offset_m: [5.0, 6.0],
    },
    close: GeometryRanges {
        collision_index: [3, 5],
        arrival_step: [0, 4],
        distance_m: [3.0, 5.0],
        rear_offset_m: [0.0, 0.0],
    },
    far: GeometryRanges {
        collision_index: [2, 3],
        arrival_step: [5, 8],
        distance_m: [8.0, 15.0],
        rear_offset_m: [0.0, 0.0],
    },
};

/// The 2 Hz table (`paramters_dict`, every path length): the car of the 2 Hz branch, whose
/// arrival step counts 0.5 s steps.
pub const TABLE_2HZ: GeometryTable = GeometryTable {
    rear_side: GeometryRanges {
        collision_index: [2, 6],
        arrival_step: [2, 6],
        distance_m: [3.0, 6.0],
        rear_offset_m: [3.0, 6.0],
    },
    close: GeometryRanges {
        collision_index: [1, 3],
        arrival_step: [2, 6],
        distance_m: [4.0, 8.0],
        rear_offset_m: [0.0, 0.0],
    },
    far: GeometryRanges {
        collision_index: [4, 6],
        arrival_step: [2, 6],
        distance_m: [8.0, 15.0],
        rear_offset_m: [0.0, 0.0],
    },
};

/// A sampled virtual car.
#[derive(Debug, Clone, PartialEq)]
pub struct VirtualCar {
    /// Its geometry.
    pub geometry: Geometry,
    /// Index of the collision point on the 2 m path.
    pub collision_index: usize,
    /// The collision point.
    pub collision_point: Vec2,
    /// Step of its branch (5 Hz, or 2 Hz for [`TABLE_2HZ`]) at which the generated track
    /// reaches the collision point.
    pub arrival_step: usize,
    /// The box centre at t = 0 (`fake_init_pos`).
    pub start: Vec2,
    /// Box width (m).
    pub width: f32,
    /// Box length (m).
    pub length: f32,
    /// Heading of the box (rad from +x): the direction of the track's first step.
    pub yaw: f32,
    /// The official scalar `velocity` attribute: track length over 3 s (m/s).
    pub speed_attr_mps: f32,
    /// The generated track at its branch's steps t = 0..=T. It starts at `start`, except when the
    /// car arrives at step 0 (possible in the "1.5 s" table), where it starts at the collision
    /// point as in the official code.
    pub track: Vec<Vec2>,
}

impl VirtualCar {
    /// Where the car is at t = 0..=T as the official outputs place it: the box starts at
    /// `start` and moves by the track's increments (`fake_traj - fake_init_pos` re-based on
    /// the box centre). Equal to `track` unless the arrival step is 0.
    pub fn motion(&self) -> Vec<Vec2> {
        let first = self.track.first().copied().unwrap_or(self.start);
        if first == self.start {
            return self.track.clone();
        }
        self.track
            .iter()
            .map(|p| self.start + (*p - first))
            .collect()
    }

    /// The car as an agent at t = 0 with the given confidence: the box at its start, its yaw
    /// and size, and the velocity of its first step of `step_s` seconds (the official box
    /// carries only a scalar speed attribute, [`VirtualCar::speed_attr_mps`]).
    pub fn as_agent(&self, confidence: f32, step_s: f32) -> Agent {
        let m = self.motion();
        let velocity = match (m.first(), m.get(1)) {
            (Some(a), Some(b)) => (*b - *a) * (1.0 / step_s),
            _ => Vec2::ZERO,
        };
        Agent {
            bbox: self.box_at(self.start),
            velocity,
            confidence,
            valid: true,
        }
    }

    /// The box centred at `center` with the car's size and yaw.
    pub fn box_at(&self, center: Vec2) -> AgentBox {
        AgentBox {
            center,
            width: self.width,
            length: self.length,
            yaw: self.yaw,
        }
    }
}

/// The official straight-then-constant track: linear from `start` to `collision` over
/// `arrival_step` steps, then on at the same per-step displacement (the step before the
/// collision point to it). With `arrival_step = 0` the track starts at the collision point
/// and moves by `collision - start` per step. `points` positions, t = 0..points-1.
pub fn straight_track(
    start: Vec2,
    collision: Vec2,
    arrival_step: usize,
    points: usize,
) -> Vec<Vec2> {
    if arrival_step == 0 {
        let v = collision - start;
        return (0..points).map(|i| collision + v * i as f32).collect();
    }
    let k = arrival_step as f32;
    let at = |i: usize| start * (1.0 - i as f32 / k) + collision * (i as f32 / k);
    let step = collision - at(arrival_step - 1);
    (0..points)
        .map(|i| {
            if i <= arrival_step {
                at(i)
            } else {
                collision + step * (i - arrival_step) as f32
            }
        })
        .collect()
}

/// Samples the virtual car for a 2 m `path` (ego first) and the ego's 5 Hz trajectory `ego`
/// (t = 0..=T), as `generate_bbox_attritube` with the 5 Hz table.
///
/// The lateral test uses the ego trajectory; the rear-side car's side uses the drive path's
/// end (the official `generate_rear_side_bbox` receives the drive path as its `trajs`).
pub fn sample_virtual_car(rng: &mut impl Rng, path: &[Vec2], ego: &[Vec2]) -> VirtualCar {
    sample_car(
        rng,
        path,
        ego,
        GeometryTable::for_path(path.len()),
        ego.len(),
    )
}

/// `generate_bbox_attritube` with a given table: the geometry from the lateral movement of
/// `ego` (either branch's trajectory), the collision point on `path`, and a track of `points`
/// positions at that branch's steps.
pub fn sample_car(
    rng: &mut impl Rng,
    path: &[Vec2],
    ego: &[Vec2],
    table: &GeometryTable,
    points: usize,
) -> VirtualCar {
    let origin = ego.first().copied().unwrap_or(Vec2::ZERO);
    let end = ego.last().copied().unwrap_or(origin);
    let lateral = (end.x - origin.x).abs() > LATERAL_THRESHOLD_M;
    let geometry = Geometry::sample(rng, lateral);
    let r = table.ranges(geometry);
    let last_index = path.len().saturating_sub(1);
    let collision_index = rng
        .random_range(r.collision_index[0]..r.collision_index[1])
        .min(last_index);
    let collision_point = path.get(collision_index).copied().unwrap_or(origin);
    let arrival_step = rng.random_range(r.arrival_step[0]..r.arrival_step[1]);
    let start = match geometry {
        Geometry::RearSide => {
            let first = path.first().copied().unwrap_or(origin);
            let last = path.last().copied().unwrap_or(origin);
            let side = if last.x > first.x { 1.0 } else { -1.0 };
            let lateral_m = rng.random_range(r.distance_m[0]..r.distance_m[1]);
            origin + Vec2::new(side * lateral_m, -r.rear_offset_m[1])
        }
        Geometry::CloseCrossing | Geometry::FarCrossing => {
            let d = rng.random_range(r.distance_m[0]..r.distance_m[1]);
            let from_left = rng.random::<f32>() < 0.5;
            let angle = rng.random_range(-std::f32::consts::FRAC_PI_6..std::f32::consts::FRAC_PI_6);
            let angle = if from_left {
                angle + std::f32::consts::PI
            } else {
                angle
            };
            collision_point + Vec2::from_angle(angle) * d
        }
    };
    let track = straight_track(start, collision_point, arrival_step, points.max(1));
    let width = rng.random_range(WIDTH_M[0]..WIDTH_M[1]);
    let length = rng.random_range(LENGTH_M[0]..LENGTH_M[1]);
    let (t0, t1) = (track[0], track.get(1).copied().unwrap_or(track[0]));
    let d = t1 - t0;
    let yaw = d.y.atan2(d.x);
    let speed_attr_mps = track[track.len() - 1].dist(t0) / SPEED_DIVISOR_S;
    VirtualCar {
        geometry,
        collision_index,
        collision_point,
        arrival_step,
        start,
        width,
        length,
        yaw,
        speed_attr_mps,
        track,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::frame_rng;

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-4
    }

    fn straight_path() -> Vec<Vec2> {
        (0..=15).map(|i| Vec2::new(0.0, 2.0 * i as f32)).collect()
    }

    #[test]
    fn track_reaches_the_collision_point_then_keeps_its_velocity() {
        let t = straight_track(Vec2::new(8.0, 10.0), Vec2::new(0.0, 10.0), 4, 8);
        assert_eq!(t.len(), 8);
        assert_eq!(t[0], Vec2::new(8.0, 10.0));
        assert!(close(t[4].x, 0.0) && close(t[4].y, 10.0));
        for w in t.windows(2) {
            assert!(close(w[1].x - w[0].x, -2.0) && close(w[1].y - w[0].y, 0.0));
        }
        // Arrival at step 0: starts on the collision point, moves by (collision - start).
        let t = straight_track(Vec2::new(3.0, 0.0), Vec2::new(0.0, 0.0), 0, 3);
        assert_eq!(
            t,
            vec![Vec2::ZERO, Vec2::new(-3.0, 0.0), Vec2::new(-6.0, 0.0)]
        );
    }

    #[test]
    fn tables_are_the_official_constants() {
        assert_eq!(GeometryTable::for_path(16), &LONG_TABLE);
        assert_eq!(GeometryTable::for_path(10), &SHORT_TABLE);
        assert_eq!(LONG_TABLE.close.distance_m, [4.0, 9.0]);
        assert_eq!(LONG_TABLE.far.distance_m, [20.0, 25.0]);
        assert_eq!(LONG_TABLE.rear_side.collision_index, [5, 6]);
        assert_eq!(Geometry::probabilities(true), [0.5, 0.25, 0.25]);
        assert_eq!(Geometry::probabilities(false), [0.25, 0.25, 0.5]);
    }

    #[test]
    fn every_geometry_by_its_ranges() {
        let path = straight_path();
        let ego: Vec<Vec2> = (0..=15).map(|t| Vec2::new(0.0, 1.6 * t as f32)).collect();
        let mut seen = [0usize; 3];
        for id in 0..600 {
            let car = sample_virtual_car(&mut frame_rng(3, id), &path, &ego);
            assert_eq!(car.track.len(), 16);
            assert!((1.5..2.5).contains(&car.width) && (4.0..5.5).contains(&car.length));
            let r = LONG_TABLE.ranges(car.geometry);
            assert!((r.collision_index[0]..r.collision_index[1]).contains(&car.collision_index));
            assert!((r.arrival_step[0]..r.arrival_step[1]).contains(&car.arrival_step));
            assert_eq!(car.collision_point, path[car.collision_index]);
            // Arrivals after 3 s (rear-side steps 16..19) are off the track's end.
            if let Some(at) = car.track.get(car.arrival_step) {
                assert!(at.dist(car.collision_point) < 1e-3, "{at:?}");
            }
            match car.geometry {
                Geometry::RearSide => {
                    seen[0] += 1;
                    // Straight path: x does not grow, so the car comes from the left (-x), 6 m back.
                    assert!(close(car.start.y, -6.0));
                    assert!((-4.0..=-3.0).contains(&car.start.x), "{:?}", car.start);
                }
                g => {
                    seen[if g == Geometry::CloseCrossing { 1 } else { 2 }] += 1;
                    let d = car.start - car.collision_point;
                    assert!((r.distance_m[0] - 1e-3..r.distance_m[1] + 1e-3).contains(&d.norm()));
                    // Within ±30° of the x axis, from either side.
                    assert!(d.y.abs() <= d.norm() * 0.5 + 1e-4, "{d:?}");
                }
            }
            assert!(close(car.yaw, {
                let v = car.track[1] - car.track[0];
                v.y.atan2(v.x)
            }));
            assert_eq!(car.motion(), car.track);
        }
        assert!(seen.iter().all(|&n| n > 50), "{seen:?}");
    }

    #[test]
    fn rear_side_comes_from_the_side_the_path_turns_to() {
        // Path bending to the right (+x).
        let path: Vec<Vec2> = (0..=15)
            .map(|i| Vec2::new(0.05 * (2 * i * i) as f32, 2.0 * i as f32))
            .collect();
        let ego: Vec<Vec2> = (0..=15).map(|t| Vec2::new(0.0, t as f32)).collect();
        let car = (0..200)
            .map(|id| sample_virtual_car(&mut frame_rng(4, id), &path, &ego))
            .find(|c| c.geometry == Geometry::RearSide)
            .expect("a rear-side car in 200 draws");
        assert!((3.0..=4.0).contains(&car.start.x), "{:?}", car.start);
    }
}
