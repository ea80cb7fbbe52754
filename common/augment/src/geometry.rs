//! Plane geometry in the lidar frame: x points right, y points forward, metres.
//!
//! Yaw is measured counter-clockwise from +x, so a vehicle driving straight ahead has
//! yaw = π/2; a box's `length` lies along its heading and its `width` across it. Distances
//! between the ego and an agent are **centre distances**: the paper measures "the distance
//! between the ego's predicted positions and the agent" and never mentions box overlap.

use nalgebra::Vector2;

/// A point or vector in the lidar frame (metres): nalgebra's `Vector2<f32>` (`x` right, `y`
/// forward), with the plane operations of [`Plane`].
pub type Vec2 = Vector2<f32>;

/// The plane operations the augmentation uses on a [`Vec2`], beside nalgebra's own (`norm`,
/// arithmetic).
pub trait Plane: Sized {
    /// The origin, which is the ego position at t = 0 in every frame.
    const ZERO: Self;

    /// The unit vector at angle `yaw` from +x.
    fn from_angle(yaw: f32) -> Self;

    /// Euclidean distance to `other`.
    fn dist(self, other: Self) -> f32;

    /// The vector turned 90° counter-clockwise (the left normal of a heading).
    fn left_normal(self) -> Self;

    /// Whether both coordinates are finite.
    fn is_finite(&self) -> bool;
}

impl Plane for Vec2 {
    const ZERO: Vec2 = Vec2::new(0.0, 0.0);

    fn from_angle(yaw: f32) -> Vec2 {
        let (s, c) = yaw.sin_cos();
        Vec2::new(c, s)
    }

    fn dist(self, other: Vec2) -> f32 {
        (self - other).norm()
    }

    fn left_normal(self) -> Vec2 {
        Vec2::new(-self.y, self.x)
    }

    fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite()
    }
}

/// An oriented box: centre, size and yaw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentBox {
    /// Centre (m).
    pub center: Vec2,
    /// Extent across the heading (m).
    pub width: f32,
    /// Extent along the heading (m).
    pub length: f32,
    /// Heading, counter-clockwise from +x (rad).
    pub yaw: f32,
}

impl AgentBox {
    /// The four corners, counter-clockwise starting front-left.
    pub fn corners(&self) -> [Vec2; 4] {
        let f = Vec2::from_angle(self.yaw) * (0.5 * self.length);
        let l = Vec2::from_angle(self.yaw).left_normal() * (0.5 * self.width);
        let c = self.center;
        [c + f + l, c - f + l, c - f - l, c + f - l]
    }

    /// The same box moved to `center`.
    pub fn at(&self, center: Vec2) -> AgentBox {
        AgentBox { center, ..*self }
    }
}

/// The smallest distance between a corner of `a` and a corner of `b` (16 pairs).
///
/// This is the official augmentation's proximity measure (`calculate_safe_distance` in
/// `projects_sp/mmdet3d_plugin/datasets/utils.py`, a `cdist` of the two corner sets): it is a
/// corner-to-corner distance, not the gap between the rectangles, so two boxes that overlap
/// edge-on can still be metres apart by this measure.
pub fn min_corner_distance(a: &AgentBox, b: &AgentBox) -> f32 {
    let (ca, cb) = (a.corners(), b.corners());
    ca.iter()
        .flat_map(|p| cb.iter().map(move |q| p.dist(*q)))
        .fold(f32::INFINITY, f32::min)
}

/// `np.linspace(0, end, n)`: `n` evenly spaced values from 0 to `end` inclusive (just 0 when
/// `n` is 1).
pub fn linspace(end: f32, n: usize) -> impl Iterator<Item = f32> {
    (0..n).map(move |i| {
        if n > 1 {
            end * i as f32 / (n - 1) as f32
        } else {
            0.0
        }
    })
}

/// Arc length reached at each vertex of a polyline: `[0, |p1-p0|, ...]` (same length as `path`).
pub fn vertex_arc_lengths(path: &[Vec2]) -> Vec<f32> {
    let mut out = Vec::with_capacity(path.len());
    let mut s = 0.0f32;
    for (i, p) in path.iter().enumerate() {
        if i > 0 {
            s += p.dist(path[i - 1]);
        }
        out.push(s);
    }
    out
}

/// Cumulative sums `[0, d0, d0+d1, ...]` (length `disp.len() + 1`): arc length reached at each step.
pub fn cumulative(disp: &[f32]) -> Vec<f32> {
    let mut out = Vec::with_capacity(disp.len() + 1);
    let mut s = 0.0f32;
    out.push(s);
    for d in disp {
        s += d;
        out.push(s);
    }
    out
}

/// Total length of a polyline.
pub fn polyline_length(path: &[Vec2]) -> f32 {
    path.windows(2).map(|w| w[0].dist(w[1])).sum()
}

/// The point at arc length `s` along `path` and the unit tangent there.
///
/// `s <= 0` gives the first point. Past the end the last non-degenerate segment is extended
/// in a straight line, so a drive path a little shorter than the ego's travel still works.
/// A path of one point (or of coincident points) has tangent +y (straight ahead).
pub fn point_at(path: &[Vec2], s: f32) -> (Vec2, Vec2) {
    let Some(&first) = path.first() else {
        return (Vec2::ZERO, Vec2::new(0.0, 1.0));
    };
    let mut walked = 0.0f32;
    let mut last_seg: Option<(Vec2, Vec2, f32)> = None;
    for w in path.windows(2) {
        let len = w[0].dist(w[1]);
        if len <= 1e-6 {
            continue;
        }
        let dir = (w[1] - w[0]) * (1.0 / len);
        if s <= walked + len {
            let u = (s - walked).max(0.0);
            return (w[0] + dir * u, dir);
        }
        walked += len;
        last_seg = Some((w[1], dir, walked));
    }
    match last_seg {
        Some((end, dir, at)) => (end + dir * (s - at), dir),
        None => (first, Vec2::new(0.0, 1.0)),
    }
}

/// Positions at t = 0..=steps of a body starting at `start` with constant velocity `vel`.
pub fn constant_velocity(start: Vec2, vel: Vec2, steps: usize, step_s: f32) -> Vec<Vec2> {
    (0..=steps)
        .map(|t| start + vel * (t as f32 * step_s))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-5
    }

    #[test]
    fn cumulative_sums_start_at_zero() {
        assert_eq!(cumulative(&[1.0, 2.0, 0.5]), vec![0.0, 1.0, 3.0, 3.5]);
        assert_eq!(cumulative(&[]), vec![0.0]);
    }

    #[test]
    fn point_at_walks_an_l_shaped_path() {
        // (0,0) -> (0,4) -> (3,4): length 7.
        let path = [Vec2::ZERO, Vec2::new(0.0, 4.0), Vec2::new(3.0, 4.0)];
        assert!(close(polyline_length(&path), 7.0));
        let (p, t) = point_at(&path, 2.5);
        assert_eq!((p, t), (Vec2::new(0.0, 2.5), Vec2::new(0.0, 1.0)));
        let (p, t) = point_at(&path, 5.0);
        assert!(close(p.x, 1.0) && close(p.y, 4.0));
        assert_eq!(t, Vec2::new(1.0, 0.0));
        // Before the start clamps; past the end extends the last segment.
        assert_eq!(point_at(&path, -1.0).0, Vec2::ZERO);
        let (p, _) = point_at(&path, 9.0);
        assert!(close(p.x, 5.0) && close(p.y, 4.0));
    }

    #[test]
    fn degenerate_paths_do_not_panic() {
        assert_eq!(point_at(&[], 3.0).0, Vec2::ZERO);
        let one = [Vec2::new(1.0, 2.0)];
        assert_eq!(
            point_at(&one, 3.0),
            (Vec2::new(1.0, 2.0), Vec2::new(0.0, 1.0))
        );
        let same = [Vec2::new(1.0, 2.0); 3];
        assert_eq!(point_at(&same, 3.0).0, Vec2::new(1.0, 2.0));
    }

    #[test]
    fn box_corners_follow_yaw() {
        // Heading straight ahead (+y): length 4 along y, width 2 along x.
        let b = AgentBox {
            center: Vec2::new(1.0, 10.0),
            width: 2.0,
            length: 4.0,
            yaw: std::f32::consts::FRAC_PI_2,
        };
        let c = b.corners();
        // Front-left is ahead (+y) and to the left (-x).
        assert!(close(c[0].x, 0.0) && close(c[0].y, 12.0));
        assert!(close(c[2].x, 2.0) && close(c[2].y, 8.0));
    }

    #[test]
    fn corner_distance_is_the_closest_corner_pair() {
        let b = |x: f32, y: f32, yaw: f32| AgentBox {
            center: Vec2::new(x, y),
            width: 2.0,
            length: 4.0,
            yaw,
        };
        // Side by side, both heading +x: facing corners 3 m apart (gap 5 - 2).
        let d = min_corner_distance(&b(0.0, 0.0, 0.0), &b(0.0, 5.0, 0.0));
        assert!(close(d, 3.0), "{d}");
        // A cross shape overlaps, yet no corner pair is closer than sqrt(1 + 1).
        let d = min_corner_distance(&b(0.0, 0.0, 0.0), &b(0.0, 0.0, std::f32::consts::FRAC_PI_2));
        assert!(close(d, 2f32.sqrt()), "{d}");
        assert_eq!(
            vertex_arc_lengths(&[Vec2::ZERO, Vec2::new(3.0, 4.0), Vec2::new(3.0, 5.0)]),
            vec![0.0, 5.0, 6.0]
        );
    }

    #[test]
    fn constant_velocity_positions() {
        let p = constant_velocity(Vec2::new(0.0, 10.0), Vec2::new(5.0, 0.0), 3, 0.2);
        assert_eq!(p.len(), 4);
        assert!(close(p[3].x, 3.0) && close(p[3].y, 10.0));
    }
}
