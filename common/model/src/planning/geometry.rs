//! Planar geometry of planning: arc-length interpolation along a drive path, SparseDrive's
//! trajectory yaw rule, bird's-eye box corners and the corner-in-box collision check.
//!
//! Frame: HiP-AD's lidar frame, x = right, y = forward; yaw is measured from +x, so straight
//! ahead is π/2. A box's `w` lies along its heading, `l` across it (SparseDrive
//! `box3d_to_corners`).

/// Segments shorter than this (m) are degenerate: a point on one is its start vertex.
pub const DEGENERATE_SEGMENT: f32 = 1e-6;
/// SparseDrive `static_dis_thresh`: a trajectory whose end lies closer than this to its start
/// keeps its start yaw at every step.
pub const STATIC_DIS_THRESH: f32 = 0.5;

/// The point at arc length `s` along the polyline through `(0, 0)` and the `waypoints`
/// (`[x0, y0, x1, y1, …]`, the ego origin is prepended implicitly).
///
/// Piecewise linear by the polyline's own arc length. Beyond the last vertex the point is
/// extrapolated along the last segment, below 0 along the first one (backwards); a degenerate
/// segment yields its start vertex. An empty waypoint list yields the origin.
pub fn interp_along(waypoints: &[f32], s: f32) -> [f32; 2] {
    let n = waypoints.len() / 2;
    if n == 0 {
        return [0.0, 0.0];
    }
    let vert = |i: usize| -> [f32; 2] {
        if i == 0 {
            [0.0, 0.0]
        } else {
            [waypoints[2 * (i - 1)], waypoints[2 * (i - 1) + 1]]
        }
    };
    // Segment j (0-based) runs from vertex j to j+1; it is chosen as the number of interior
    // vertices whose cumulative arc length is <= s (the torch reference's searchsorted).
    let mut cum = 0.0f32;
    let mut j = 0usize;
    let mut start = 0.0f32;
    let mut len = 0.0f32;
    for i in 0..n {
        let (a, b) = (vert(i), vert(i + 1));
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let seg = (dx * dx + dy * dy).sqrt();
        if i == j {
            start = cum;
            len = seg;
        }
        cum += seg;
        // interior vertex i+1 (not the last one) at arc length `cum`
        if i + 1 < n && cum <= s {
            j = i + 1;
        }
    }
    let (a, b) = (vert(j), vert(j + 1));
    if len > DEGENERATE_SEGMENT {
        let f = (s - start) / len;
        [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]
    } else {
        a
    }
}

/// SparseDrive `get_yaw` on one trajectory of `t` points (`[x0, y0, …]`) into `yaw[t]`:
/// central differences inside, a backward difference at the last step, `start_yaw` at step 0,
/// and `start_yaw` everywhere when the end lies within [`STATIC_DIS_THRESH`] of the start.
///
/// # Panics
/// If `traj` holds fewer than `2·yaw.len()` values.
pub fn traj_yaw(traj: &[f32], start_yaw: f32, yaw: &mut [f32]) {
    let t = yaw.len();
    assert!(
        traj.len() >= 2 * t,
        "traj_yaw: trajectory shorter than {t} points"
    );
    if t == 0 {
        return;
    }
    let p = |i: usize| (traj[2 * i], traj[2 * i + 1]);
    yaw[0] = start_yaw;
    if t < 2 {
        return;
    }
    for (i, y) in yaw.iter_mut().enumerate().take(t - 1).skip(1) {
        let (a, b) = (p(i - 1), p(i + 1));
        *y = (b.1 - a.1).atan2(b.0 - a.0);
    }
    let (a, b) = (p(t - 2), p(t - 1));
    yaw[t - 1] = (b.1 - a.1).atan2(b.0 - a.0);
    let (s, e) = (p(0), p(t - 1));
    let (dx, dy) = (e.0 - s.0, e.1 - s.1);
    if (dx * dx + dy * dy).sqrt() < STATIC_DIS_THRESH {
        yaw.fill(start_yaw);
    }
}

/// A bird's-eye box: centre, extent `w` along the heading, `l` across it, heading `yaw`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BevBox {
    /// Centre x (m, right).
    pub x: f32,
    /// Centre y (m, forward).
    pub y: f32,
    /// Extent along the heading (m).
    pub w: f32,
    /// Extent across the heading (m).
    pub l: f32,
    /// Heading from +x (rad).
    pub yaw: f32,
}

/// Unit corner offsets of SparseDrive's bottom corners `[0, 3, 7, 4]` (along, across).
const CORNERS: [(f32, f32); 4] = [(-0.5, -0.5), (-0.5, 0.5), (0.5, 0.5), (0.5, -0.5)];

impl BevBox {
    /// The 4 bottom corners in SparseDrive's order `[0, 3, 7, 4]`: offsets
    /// `(∓w/2, ∓l/2)` rotated by `yaw`, plus the centre.
    pub fn corners(&self) -> [[f32; 2]; 4] {
        let (s, c) = self.yaw.sin_cos();
        CORNERS.map(|(ox, oy)| {
            let (lx, ly) = (self.w * ox, self.l * oy);
            [c * lx - s * ly + self.x, s * lx + c * ly + self.y]
        })
    }
}

/// SparseDrive `corners_in_box(b1, b2)`: any bottom corner of `b2`, expressed in `b1`'s frame,
/// satisfies `|x| <= w1/2` and `|y| <= l1/2` (inclusive).
pub fn corners_in_box(b1: &BevBox, b2: &BevBox) -> bool {
    let (s, c) = (-b1.yaw).sin_cos();
    let (dx, dy) = (b2.x - b1.x, b2.y - b1.y);
    let local = BevBox {
        x: dx * c - dy * s,
        y: dx * s + dy * c,
        w: b2.w,
        l: b2.l,
        yaw: b2.yaw - b1.yaw,
    };
    let (hw, hl) = (b1.w / 2.0, b1.l / 2.0);
    local
        .corners()
        .iter()
        .any(|p| p[0] <= hw && p[0] >= -hw && p[1] <= hl && p[1] >= -hl)
}

/// SparseDrive `check_collision`: symmetric corner-in-box test.
pub fn check_collision(b1: &BevBox, b2: &BevBox) -> bool {
    corners_in_box(b1, b2) || corners_in_box(b2, b1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::FRAC_PI_2;

    fn close(a: [f32; 2], b: [f32; 2]) {
        assert!(
            (a[0] - b[0]).abs() < 1e-5 && (a[1] - b[1]).abs() < 1e-5,
            "{a:?} != {b:?}"
        );
    }

    #[test]
    fn interpolation_inside_at_end_and_beyond() {
        // (0,0) -> (0,2) -> (2,2): an L of two 2 m segments.
        let wp = [0.0, 2.0, 2.0, 2.0];
        close(interp_along(&wp, 0.0), [0.0, 0.0]);
        close(interp_along(&wp, 1.0), [0.0, 1.0]);
        close(interp_along(&wp, 2.0), [0.0, 2.0]);
        close(interp_along(&wp, 3.5), [1.5, 2.0]);
        close(interp_along(&wp, 4.0), [2.0, 2.0]); // at the end
        close(interp_along(&wp, 5.0), [3.0, 2.0]); // beyond: along the last segment
        close(interp_along(&wp, -1.0), [0.0, -1.0]); // below 0: along the first segment
        // a diagonal first segment of length 5
        close(interp_along(&[3.0, 4.0], 2.5), [1.5, 2.0]);
        // a degenerate middle segment is skipped; a degenerate last one yields its start
        close(
            interp_along(&[0.0, 2.0, 0.0, 2.0, 0.0, 4.0], 3.0),
            [0.0, 3.0],
        );
        close(interp_along(&[0.0, 2.0, 0.0, 2.0], 7.0), [0.0, 2.0]);
        close(interp_along(&[], 3.0), [0.0, 0.0]);
    }

    #[test]
    fn box_corners_hand_checked() {
        // heading +y (yaw π/2): the 4 m extent lies along y, the 2 m one along x
        let b = BevBox {
            x: 1.0,
            y: 10.0,
            w: 4.0,
            l: 2.0,
            yaw: FRAC_PI_2,
        };
        let c = b.corners();
        close(c[0], [2.0, 8.0]);
        close(c[1], [0.0, 8.0]);
        close(c[2], [0.0, 12.0]);
        close(c[3], [2.0, 12.0]);
        let b0 = BevBox {
            x: 0.0,
            y: 0.0,
            w: 4.0,
            l: 2.0,
            yaw: 0.0,
        };
        assert_eq!(
            b0.corners(),
            [[-2.0, -1.0], [-2.0, 1.0], [2.0, 1.0], [2.0, -1.0]]
        );
    }

    #[test]
    fn collision_cases() {
        let ego = BevBox {
            x: 0.0,
            y: 0.0,
            w: 4.89 * 1.1,
            l: 1.84 * 1.1,
            yaw: FRAC_PI_2,
        };
        // head-on: an oncoming car 4 m ahead, overlapping noses
        let oncoming = BevBox {
            x: 0.0,
            y: 4.0,
            w: 4.5,
            l: 1.9,
            yaw: -FRAC_PI_2,
        };
        assert!(check_collision(&ego, &oncoming));
        // crossing: a car across the ego's path, its side in front of the ego's nose
        let crossing = BevBox {
            x: 0.0,
            y: 3.5,
            w: 4.5,
            l: 1.9,
            yaw: 0.0,
        };
        assert!(check_collision(&ego, &crossing));
        // a T-bone whose corners all lie outside the ego but which still covers the ego's
        // corners: caught by the symmetric half of the check
        let big = BevBox {
            x: 0.0,
            y: 0.0,
            w: 3.0,
            l: 20.0,
            yaw: 0.0,
        };
        assert!(!corners_in_box(&ego, &big) && corners_in_box(&big, &ego));
        assert!(check_collision(&ego, &big));
        // known limitation of the corner test (as in SparseDrive): a thin bar crossing the
        // ego's middle has no corner inside either box
        let bar = BevBox {
            x: 0.0,
            y: 0.0,
            w: 1.0,
            l: 20.0,
            yaw: 0.0,
        };
        assert!(!check_collision(&ego, &bar));
        // side by side in the next lane (3.5 m apart): no overlap
        let side = BevBox {
            x: 3.5,
            y: 0.0,
            w: 4.5,
            l: 1.9,
            yaw: FRAC_PI_2,
        };
        assert!(!check_collision(&ego, &side));
        // side by side but touching (inclusive bounds): overlapping by 0.2 m
        let touching = BevBox {
            x: 1.8,
            y: 0.0,
            w: 4.5,
            l: 1.9,
            yaw: FRAC_PI_2,
        };
        assert!(check_collision(&ego, &touching));
        // far ahead: no overlap
        let far = BevBox {
            x: 0.0,
            y: 20.0,
            w: 4.5,
            l: 1.9,
            yaw: FRAC_PI_2,
        };
        assert!(!check_collision(&ego, &far));
    }

    #[test]
    fn yaw_rule() {
        let mut yaw = [0.0f32; 4];
        // moving along +x: central differences give 0, start yaw kept at step 0
        traj_yaw(&[0.0, 0.0, 1.0, 0.0, 2.0, 0.0, 3.0, 0.0], 1.0, &mut yaw);
        assert_eq!(yaw, [1.0, 0.0, 0.0, 0.0]);
        // turning: step 1 uses points 0 and 2, the last step points 2 and 3
        traj_yaw(&[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 2.0], 0.3, &mut yaw);
        assert!((yaw[1] - 1.0f32.atan2(1.0)).abs() < 1e-6 && (yaw[3] - FRAC_PI_2).abs() < 1e-6);
        // static (end within 0.5 m of the start): start yaw everywhere
        traj_yaw(&[0.0, 0.0, 0.1, 0.0, 0.2, 0.1, 0.3, 0.0], 0.7, &mut yaw);
        assert_eq!(yaw, [0.7; 4]);
    }
}
