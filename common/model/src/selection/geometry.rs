//! THE rectangle geometry of the graph (nalgebra): oriented rectangles from a pose, corners of a
//! box moving along per-step displacements, separating-axis overlap and the exact distance
//! between two rectangles, point-to-segment distance, piecewise-linear placement of arc
//! lengths on a polyline, and the ego (lidar) frame at a world pose ([`EgoFrame`], what the
//! runtime's scene, traffic lights and controller re-framing use).
//!
//! Official sources: `official:projects_sp/mmdet3d_plugin/models/longitudinal_planning/
//! score_module/compute_b2d_score_wyh.py` (`compute_corners_torch`, `batch_exact_rect_distance`,
//! `point_segment_distance`) and `official:projects_sp/mmdet3d_plugin/models/utils.py`
//! (`batch_linear_interp`, `project_stepwise_waypoints_to_drivepath`). Frame: the lidar/ego
//! frame, x right, y forward; yaw measured from +x.

use nalgebra::{Isometry2, Point2, Rotation2, Translation2, UnitComplex, Vector2};

/// A rectangle given by its four corners in perimeter order: front-left, front-right,
/// rear-right, rear-left of a box whose local x axis is its heading (the official corner order).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    /// The corners in perimeter order.
    pub corners: [Point2<f32>; 4],
}

/// A planar pose: position and heading (rad, from +x).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Position (m).
    pub position: Point2<f32>,
    /// Heading (rad).
    pub yaw: f32,
}

impl Rect {
    /// The rectangle of a box at `position` with heading `yaw`: local corners
    /// `(±half_length, ±half_width)` rotated by `yaw` (the official corner order).
    pub fn from_pose(position: Point2<f32>, yaw: f32, half_length: f32, half_width: f32) -> Self {
        let (s, c) = yaw.sin_cos();
        let local = [
            (half_length, half_width),
            (half_length, -half_width),
            (-half_length, -half_width),
            (-half_length, half_width),
        ];
        let corners = local.map(|(lx, ly)| {
            Point2::new(c * lx - s * ly + position.x, s * lx + c * ly + position.y)
        });
        Self { corners }
    }

    /// Reads a rectangle from 8 floats `[x0, y0, x1, y1, x2, y2, x3, y3]`.
    pub fn from_slice(v: &[f32]) -> Self {
        Self {
            corners: [
                Point2::new(v[0], v[1]),
                Point2::new(v[2], v[3]),
                Point2::new(v[4], v[5]),
                Point2::new(v[6], v[7]),
            ],
        }
    }

    /// Writes the corners as 8 floats.
    pub fn write(&self, out: &mut [f32]) {
        for (k, p) in self.corners.iter().enumerate() {
            out[2 * k] = p.x;
            out[2 * k + 1] = p.y;
        }
    }

    /// Sum over x and y of the corners' extent; 0 for a collapsed (sentinel) rectangle. The
    /// official fast collision check ignores rectangles whose extent is not positive.
    pub fn extent(&self) -> f32 {
        let (mut lo, mut hi) = (self.corners[0], self.corners[0]);
        for p in &self.corners[1..] {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        (hi.x - lo.x).abs() + (hi.y - lo.y).abs()
    }

    /// Whether the rectangle spans any area-bearing extent (`extent() > 0`).
    pub fn is_proper(&self) -> bool {
        self.extent() > 0.0
    }

    /// The two edge directions (corner 0 → 1 and 1 → 2), normalised. A zero-length edge gives
    /// NaN components, as in the official code; every comparison with them is false.
    fn axes(&self) -> [Vector2<f32>; 2] {
        let a = self.corners[0] - self.corners[1];
        let b = self.corners[1] - self.corners[2];
        [a / a.norm(), b / b.norm()]
    }
}

/// Separating-axis gaps of two rectangles on the four edge directions: for each axis,
/// `min(a) − max(b)` (first four) and `min(b) − max(a)` (last four). A positive gap separates.
pub fn sat_gaps(a: &Rect, b: &Rect) -> [f32; 8] {
    let [a0, a1] = a.axes();
    let [b0, b1] = b.axes();
    let axes = [a0, a1, b0, b1];
    let mut gaps = [0.0f32; 8];
    for (i, ax) in axes.iter().enumerate() {
        let (amin, amax) = project(a, ax);
        let (bmin, bmax) = project(b, ax);
        gaps[i] = amin - bmax;
        gaps[4 + i] = bmin - amax;
    }
    gaps
}

fn project(r: &Rect, axis: &Vector2<f32>) -> (f32, f32) {
    let mut lo = f32::INFINITY;
    let mut hi = f32::NEG_INFINITY;
    for p in &r.corners {
        let d = axis.dot(&p.coords);
        // NaN-propagating like torch.min/max: a NaN axis yields NaN bounds.
        if d.is_nan() {
            return (f32::NAN, f32::NAN);
        }
        lo = lo.min(d);
        hi = hi.max(d);
    }
    (lo, hi)
}

/// Whether two rectangles overlap: every separating-axis gap is negative (touching is not an
/// overlap; a degenerate axis never proves one).
pub fn sat_overlap(a: &Rect, b: &Rect) -> bool {
    sat_gaps(a, b).iter().all(|&g| g < 0.0)
}

/// Distance from `p` to the segment `a`–`b` (a point segment when `|b − a|² ≤ 1e-12`).
pub fn point_segment_distance(p: Point2<f32>, a: Point2<f32>, b: Point2<f32>) -> f32 {
    let ab = b - a;
    let ap = p - a;
    let denom = ab.norm_squared();
    let t = if denom > 1e-12 {
        (ap.dot(&ab) / denom.max(1e-12)).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p - (a + ab * t)).norm()
}

/// The exact distance between the boundaries of two rectangles: the minimum over the 32
/// vertex-to-edge distances (exact for disjoint convex polygons).
pub fn boundary_distance(a: &Rect, b: &Rect) -> f32 {
    let mut best = f32::INFINITY;
    for (from, to) in [(a, b), (b, a)] {
        for &p in &from.corners {
            for k in 0..4 {
                let d = point_segment_distance(p, to.corners[k], to.corners[(k + 1) % 4]);
                best = best.min(d);
            }
        }
    }
    best
}

/// The official `batch_exact_rect_distance`: when the rectangles overlap, the (negative)
/// largest separating-axis gap (penetration depth); otherwise the exact boundary distance
/// (≥ 0). So `signed_rect_distance(a, b) < 0` exactly when [`sat_overlap`] holds.
pub fn signed_rect_distance(a: &Rect, b: &Rect) -> f32 {
    let gaps = sat_gaps(a, b);
    if gaps.iter().all(|&g| g < 0.0) {
        gaps.iter().copied().fold(f32::NEG_INFINITY, f32::max)
    } else {
        boundary_distance(a, b)
    }
}

/// The official `(d + π) % 2π − π` with torch's remainder (the sign of the divisor): wraps an
/// angle difference to `[−π, π)`.
fn wrap_angle(d: f32) -> f32 {
    use std::f32::consts::PI;
    let two_pi = 2.0 * PI;
    let mut m = (d + PI) % two_pi;
    if m != 0.0 && m < 0.0 {
        m += two_pi;
    }
    m - PI
}

/// The poses of a box moving along per-step displacements `steps` (`[T, 2]`, flat), as the
/// official `compute_corners_torch(steps, hl, hw, init_state)`: the heading of step t is
/// `atan2(dy, dx)` of that step (components both within 1e-6 of zero replaced by 1e-6), held from
/// the previous step (from `init.yaw` at t = 0) when the step is shorter than `hold_distance`
/// (official 0.1 m); the heading changes are wrapped to `[−π, π)` and summed onto the first
/// heading; the positions are `init.position + cumsum(steps)`. Both cumulative sums accumulate
/// in f64 and round each output, as torch's CPU `cumsum` does. Calls `emit(t, pose)` per step.
pub fn poses_along_steps(
    steps: &[f32],
    init: Pose,
    hold_distance: f32,
    mut emit: impl FnMut(usize, Pose),
) {
    let (mut prev_angle, mut first_angle, mut yaw_sum) = (init.yaw, init.yaw, 0.0f64);
    let (mut cx, mut cy) = (0.0f64, 0.0f64);
    for (t, step) in steps.chunks_exact(2).enumerate() {
        let (dx, dy) = (step[0], step[1]);
        let short = (dx * dx + dy * dy).sqrt() < hold_distance;
        let angle = if short {
            prev_angle
        } else if dx.abs() > 1e-6 || dy.abs() > 1e-6 {
            dy.atan2(dx)
        } else {
            1e-6f32.atan2(1e-6)
        };
        let yaw = if t == 0 {
            first_angle = angle;
            angle
        } else {
            yaw_sum += f64::from(wrap_angle(angle - prev_angle));
            first_angle + yaw_sum as f32
        };
        prev_angle = angle;
        cx += f64::from(dx);
        cy += f64::from(dy);
        let position = Point2::new(cx as f32 + init.position.x, cy as f32 + init.position.y);
        emit(t, Pose { position, yaw });
    }
}

/// The rectangles of a box moving along per-step displacements `steps` ([`poses_along_steps`]):
/// writes `min(T, out.len())` rectangles into `out`.
pub fn corners_along_steps(
    steps: &[f32],
    init: Pose,
    half_length: f32,
    half_width: f32,
    hold_distance: f32,
    out: &mut [Rect],
) {
    poses_along_steps(steps, init, hold_distance, |t, p| {
        if let Some(r) = out.get_mut(t) {
            *r = Rect::from_pose(p.position, p.yaw, half_length, half_width);
        }
    });
}

/// Places each arc length of `queries` on the polyline whose vertices are `points` (`[N, 2]`)
/// at cumulative arc lengths `arc` (`[N]`, non-decreasing, `arc[0] = 0`), as the official
/// `batch_linear_interp`: the segment is the one after the last vertex at or below the query
/// (clamped to the first and last segments, so queries beyond the end extrapolate linearly
/// along the last segment), `t = (q − s0) / (s1 − s0 + 1e-8)`. Writes `[Q, 2]` into `out`.
pub fn place_on_polyline(queries: &[f32], arc: &[f32], points: &[f32], out: &mut [f32]) {
    let n = arc.len();
    for (qi, &q) in queries.iter().enumerate() {
        // searchsorted(right=True): first index with arc > q.
        let idx = arc.partition_point(|&s| s <= q).clamp(1, n - 1);
        let (s0, s1) = (arc[idx - 1], arc[idx]);
        let t = (q - s0) / (s1 - s0 + 1e-8);
        let p0 = Point2::new(points[2 * (idx - 1)], points[2 * (idx - 1) + 1]);
        let p1 = Point2::new(points[2 * idx], points[2 * idx + 1]);
        let p = p0 + (p1 - p0) * t;
        out[2 * qi] = p.x;
        out[2 * qi + 1] = p.y;
    }
}

/// Rotates `v` by `angle` (rad): the ego-frame transforms of the navigation use it.
pub fn rotate(v: Vector2<f64>, angle: f64) -> Vector2<f64> {
    Rotation2::new(angle) * v
}

/// The ego (lidar) frame at a world pose: lidar x points right, y forward along the heading
/// `yaw` (rad, from world +x), so the frame is the world rotated by `yaw − π/2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoFrame(Isometry2<f32>);

impl EgoFrame {
    /// The frame of an ego at world `(x, y)` heading `yaw`.
    pub fn at(x: f32, y: f32, yaw: f32) -> Self {
        Self(Isometry2::from_parts(
            Translation2::new(x, y),
            UnitComplex::new(yaw - std::f32::consts::FRAC_PI_2),
        ))
    }

    /// A point of this frame in the world.
    pub fn to_world(&self, p: Point2<f32>) -> Point2<f32> {
        self.0 * p
    }

    /// A world point in this frame.
    pub fn to_ego(&self, w: Point2<f32>) -> Point2<f32> {
        self.0.inverse_transform_point(&w)
    }

    /// The transform taking points of `self` into `other` (`other⁻¹ · self`).
    pub fn into_frame(&self, other: &EgoFrame) -> Isometry2<f32> {
        other.0.inverse() * self.0
    }

    /// `(cos, sin)` of the frame's rotation (`yaw − π/2`).
    pub fn cos_sin(&self) -> (f32, f32) {
        (self.0.rotation.cos_angle(), self.0.rotation.sin_angle())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ego_frame_has_y_along_the_heading() {
        // Heading world +x: a point 10 m ahead (lidar y) is 10 m along world x.
        let f = EgoFrame::at(2.0, 1.0, 0.0);
        let w = f.to_world(Point2::new(0.0, 10.0));
        assert!((w.x - 12.0).abs() < 1e-5 && (w.y - 1.0).abs() < 1e-5, "{w}");
        // Right of the ego (lidar x) is world −y at this heading.
        let r = f.to_world(Point2::new(1.0, 0.0));
        assert!((r.x - 2.0).abs() < 1e-5 && (r.y - 0.0).abs() < 1e-5, "{r}");
        let back = f.to_ego(w);
        assert!((back.x).abs() < 1e-5 && (back.y - 10.0).abs() < 1e-5);
        // Re-framing into a frame 2 m further ahead.
        let g = EgoFrame::at(4.0, 1.0, 0.0);
        let q = f.into_frame(&g) * Point2::new(0.0, 10.0);
        assert!((q.x).abs() < 1e-5 && (q.y - 8.0).abs() < 1e-5, "{q}");
    }

    fn rect(x: f32, y: f32, yaw: f32, hl: f32, hw: f32) -> Rect {
        Rect::from_pose(Point2::new(x, y), yaw, hl, hw)
    }

    /// A small deterministic generator for the property tests (no external crate).
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 40) as f32) / ((1u64 << 24) as f32)
        }
        fn range(&mut self, lo: f32, hi: f32) -> f32 {
            lo + (hi - lo) * self.next()
        }
        fn rect(&mut self) -> Rect {
            rect(
                self.range(-6.0, 6.0),
                self.range(-6.0, 6.0),
                self.range(-3.2, 3.2),
                self.range(0.2, 3.0),
                self.range(0.2, 1.5),
            )
        }
    }

    #[test]
    fn from_pose_puts_corners_in_official_order() {
        let r = rect(1.0, 2.0, std::f32::consts::FRAC_PI_2, 2.0, 1.0);
        // heading +y: front-left (x = 1 - 1, y = 2 + 2), front-right (2, 4), ...
        let want = [(0.0, 4.0), (2.0, 4.0), (2.0, 0.0), (0.0, 0.0)];
        for (p, (x, y)) in r.corners.iter().zip(want) {
            assert!((p.x - x).abs() < 1e-6 && (p.y - y).abs() < 1e-6, "{r:?}");
        }
    }

    #[test]
    fn axis_aligned_distances_are_exact() {
        let a = rect(0.0, 0.0, 0.0, 1.0, 1.0);
        // 3 m apart along x: gap 1.
        assert!((signed_rect_distance(&a, &rect(3.0, 0.0, 0.0, 1.0, 1.0)) - 1.0).abs() < 1e-6);
        // diagonal offset: corner to corner sqrt(2), while every SAT gap is 1.
        let d = signed_rect_distance(&a, &rect(3.0, 3.0, 0.0, 1.0, 1.0));
        assert!((d - 2f32.sqrt()).abs() < 1e-6, "{d}");
        // overlapping by 0.5: penetration -0.5.
        let d = signed_rect_distance(&a, &rect(1.5, 0.0, 0.0, 1.0, 1.0));
        assert!((d + 0.5).abs() < 1e-6, "{d}");
        // touching: not an overlap, distance 0.
        let b = rect(2.0, 0.0, 0.0, 1.0, 1.0);
        assert!(!sat_overlap(&a, &b));
        assert!(signed_rect_distance(&a, &b).abs() < 1e-6);
    }

    #[test]
    fn sat_is_symmetric_and_distance_is_zero_iff_overlap() {
        let mut g = Lcg(7);
        let (mut overlaps, mut apart) = (0, 0);
        for _ in 0..4000 {
            let (a, b) = (g.rect(), g.rect());
            let o = sat_overlap(&a, &b);
            assert_eq!(o, sat_overlap(&b, &a), "SAT symmetric: {a:?} {b:?}");
            let d = signed_rect_distance(&a, &b);
            let d_ba = signed_rect_distance(&b, &a);
            assert!((d - d_ba).abs() < 1e-5, "distance symmetric: {d} {d_ba}");
            // distance (clamped at 0 like the score) is 0 iff the rectangles overlap (random
            // rectangles never touch exactly).
            assert_eq!(d.max(0.0) == 0.0, o);
            assert_eq!(d < 0.0, o);
            if o {
                overlaps += 1;
                // a corner of one inside the other or crossing edges: boundary distance may
                // be positive, but the penetration is negative.
                assert!(d < 0.0);
            } else {
                apart += 1;
                assert!(d >= 0.0);
                // no corner of either lies strictly inside the other.
                for p in &a.corners {
                    assert!(!strictly_inside(p, &b), "{a:?} {b:?}");
                }
            }
        }
        assert!(overlaps > 200 && apart > 200, "{overlaps} {apart}");
    }

    fn strictly_inside(p: &Point2<f32>, r: &Rect) -> bool {
        let c = Point2::from((r.corners[0].coords + r.corners[2].coords) / 2.0);
        let u = r.corners[0] - r.corners[3]; // length axis (x local), full length
        let v = r.corners[0] - r.corners[1]; // width axis, full width
        let d = p - c;
        (d.dot(&u) / u.norm()).abs() < u.norm() / 2.0 - 1e-3
            && (d.dot(&v) / v.norm()).abs() < v.norm() / 2.0 - 1e-3
    }

    #[test]
    fn separated_distance_matches_brute_force_boundary_sampling() {
        let mut g = Lcg(11);
        let mut checked = 0;
        while checked < 200 {
            let (a, b) = (g.rect(), g.rect());
            if sat_overlap(&a, &b) {
                continue;
            }
            let d = signed_rect_distance(&a, &b);
            let mut brute = f32::INFINITY;
            for k in 0..4 {
                for s in 0..=200 {
                    let t = s as f32 / 200.0;
                    let p = a.corners[k] + (a.corners[(k + 1) % 4] - a.corners[k]) * t;
                    for m in 0..4 {
                        brute = brute.min(point_segment_distance(
                            p,
                            b.corners[m],
                            b.corners[(m + 1) % 4],
                        ));
                    }
                }
            }
            assert!(d <= brute + 1e-4 && brute - d < 0.05, "{d} vs {brute}");
            checked += 1;
        }
    }

    #[test]
    fn collapsed_rectangles_are_not_proper_and_never_overlap() {
        let s = Rect::from_slice(&[-99.0; 8]);
        assert!(!s.is_proper());
        let a = rect(-99.0, -99.0, 0.0, 1.0, 1.0);
        assert!(!sat_overlap(&a, &s), "a NaN axis proves no overlap");
        assert!(signed_rect_distance(&a, &s).is_finite());
    }

    #[test]
    fn corners_hold_heading_on_short_steps_and_unwrap() {
        let init = Pose {
            position: Point2::new(0.0, 0.0),
            yaw: 1.57,
        };
        // zero step (held at 1.57), a step along -x (pi), a tiny step (held), one along -y.
        let steps = [0.0, 0.0, -1.0, 0.0, 0.01, 0.0, 0.0, -1.0];
        let mut out = [Rect::from_slice(&[0.0; 8]); 4];
        corners_along_steps(&steps, init, 2.0, 1.0, 0.1, &mut out);
        let yaw_of = |r: &Rect| {
            let f = (r.corners[0].coords + r.corners[1].coords) / 2.0
                - (r.corners[2].coords + r.corners[3].coords) / 2.0;
            f.y.atan2(f.x)
        };
        assert!((yaw_of(&out[0]) - 1.57).abs() < 1e-5);
        assert!((yaw_of(&out[1]).abs() - std::f32::consts::PI).abs() < 1e-5);
        assert!((yaw_of(&out[2]).abs() - std::f32::consts::PI).abs() < 1e-5);
        assert!((yaw_of(&out[3]) + std::f32::consts::FRAC_PI_2).abs() < 1e-5);
        // centre of the last box: (-0.99, -1).
        let c = (out[3].corners[0].coords + out[3].corners[2].coords) / 2.0;
        assert!((c.x + 0.99).abs() < 1e-6 && (c.y + 1.0).abs() < 1e-6);
    }

    #[test]
    fn polyline_placement_interpolates_and_extrapolates() {
        let points = [0.0, 0.0, 0.0, 2.0, 2.0, 2.0];
        let arc = [0.0, 2.0, 4.0];
        let mut out = [0.0; 8];
        place_on_polyline(&[0.0, 1.0, 3.0, 5.0], &arc, &points, &mut out);
        let want = [0.0, 0.0, 0.0, 1.0, 1.0, 2.0, 3.0, 2.0];
        for (o, w) in out.iter().zip(want) {
            assert!((o - w).abs() < 1e-5, "{out:?}");
        }
    }
}
