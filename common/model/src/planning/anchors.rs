//! Generator values of the planning anchors (used only when weights are generated; a checkpoint
//! supplies its own learned anchors).
//!
//! - Drive paths `plan_instance_bank.anchor [N_d, 2·W]`: plausible paths in the lidar frame
//!   (x = right, y = forward) sampled every `spacing` metres of arc length: straight, gentle
//!   left/right (R = 60 m), sharp left/right (R = 12 m, turning 90° then straight), and a lane
//!   change to the left (3.5 m over 20 m); more than six paths repeat the list with wider radii.
//! - Displacements `long_instance_bank.anchor [M, T+1]`: constant-speed profiles
//!   `a[m, t] = v_m · t · dt` whose speeds read the paper's "0.25, 1.7, 4.0, 6.0, 8.5 m" as the
//!   displacement after one second; `a[·, 0] = 0`. Other M interpolate that list linearly.

/// The paper's five displacement anchors (m travelled in the first second).
pub const PAPER_DISPLACEMENTS_1S: [f32; 5] = [0.25, 1.7, 4.0, 6.0, 8.5];

/// Integration step (m) of the path generator.
const DS: f64 = 0.01;

/// Curvature (1/m, positive = left) as a function of arc length for path kind `k`.
fn curvature(kind: usize, s: f64) -> f64 {
    let round = (kind / 6) as f64; // later rounds: wider versions of the same shapes
    let widen = 1.0 + round;
    match kind % 6 {
        0 => 0.0,
        1 => 1.0 / (60.0 * widen),
        2 => -1.0 / (60.0 * widen),
        k @ (3 | 4) => {
            let r = 12.0 * widen;
            let turn_len = std::f64::consts::FRAC_PI_2 * r;
            let sign = if k == 3 { 1.0 } else { -1.0 };
            if s < turn_len { sign / r } else { 0.0 }
        }
        _ => {
            // S-curve: +k over [0, 10), −k over [10, 20), giving ≈3.5 m of lateral offset
            let k = 0.035 / widen;
            if s < 10.0 {
                k
            } else if s < 20.0 {
                -k
            } else {
                0.0
            }
        }
    }
}

/// `[n_paths, 2·waypoints]` drive-path anchors, waypoint i at arc length `(i+1)·spacing`.
pub fn path_anchors(n_paths: usize, waypoints: usize, spacing: f32) -> Vec<f32> {
    let mut out = Vec::with_capacity(n_paths * waypoints * 2);
    for kind in 0..n_paths {
        // heading from +y towards -x for positive (left) curvature
        let (mut x, mut y, mut th) = (0.0f64, 0.0f64, 0.0f64);
        let mut s = 0.0f64;
        for i in 1..=waypoints {
            let target = i as f64 * f64::from(spacing);
            while s + 1e-9 < target {
                let h = DS.min(target - s);
                let k = curvature(kind, s + 0.5 * h);
                let mid = th + 0.5 * k * h;
                x -= mid.sin() * h;
                y += mid.cos() * h;
                th += k * h;
                s += h;
            }
            out.push(x as f32);
            out.push(y as f32);
        }
    }
    out
}

/// `[m, steps]` displacement anchors `a[m, t] = v_m · t · dt` (see the module docs).
pub fn displacement_anchors(m: usize, steps: usize, dt: f32) -> Vec<f32> {
    let speed = |i: usize| -> f32 {
        if m == PAPER_DISPLACEMENTS_1S.len() {
            return PAPER_DISPLACEMENTS_1S[i];
        }
        let (lo, hi) = (PAPER_DISPLACEMENTS_1S[0], PAPER_DISPLACEMENTS_1S[4]);
        if m == 1 {
            lo
        } else {
            lo + (hi - lo) * i as f32 / (m - 1) as f32
        }
    };
    (0..m)
        .flat_map(|i| (0..steps).map(move |t| speed(i) * t as f32 * dt))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_are_plausible() {
        let a = path_anchors(6, 15, 2.0);
        assert_eq!(a.len(), 6 * 30);
        // straight: (0, 2i)
        for i in 0..15 {
            assert!(a[2 * i].abs() < 1e-5 && (a[2 * i + 1] - 2.0 * (i + 1) as f32).abs() < 1e-4);
        }
        // every path has 2 m steps (chords of arcs are slightly shorter)
        for p in 0..6 {
            let mut prev = [0.0f32, 0.0];
            for i in 0..15 {
                let q = [a[p * 30 + 2 * i], a[p * 30 + 2 * i + 1]];
                let d = ((q[0] - prev[0]).powi(2) + (q[1] - prev[1]).powi(2)).sqrt();
                assert!(d > 1.9 && d <= 2.0 + 1e-4, "path {p} step {i}: {d}");
                prev = q;
            }
        }
        // sharp left ends to the left (x < 0) after turning ~90°, sharp right mirrors it
        let (l, r) = (&a[3 * 30..4 * 30], &a[4 * 30..5 * 30]);
        assert!(l[28] < -12.0 && (l[28] + r[28]).abs() < 1e-4 && (l[29] - r[29]).abs() < 1e-4);
        // the lane change ends ~3.5 m to the left, heading straight again
        let lc = &a[5 * 30..6 * 30];
        assert!((lc[28] + 3.5).abs() < 0.2 && (lc[28] - lc[26]).abs() < 1e-3);
    }

    #[test]
    fn displacement_profiles() {
        let a = displacement_anchors(5, 16, 0.2);
        assert_eq!(a.len(), 80);
        assert!((0..5).all(|m| a[m * 16] == 0.0));
        assert!((a[5] - 0.25).abs() < 1e-6 && (a[4 * 16 + 5] - 8.5).abs() < 1e-5); // after 1 s
        assert!((a[4 * 16 + 15] - 25.5).abs() < 1e-4); // 3 s at 8.5 m/s
        let b = displacement_anchors(3, 4, 0.5);
        assert!((b[4 * 2 + 2] - 8.5).abs() < 1e-5 && (b[4 + 2] - 4.375).abs() < 1e-5);
    }
}
