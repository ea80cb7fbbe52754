//! Geometry on a drive path given as per-step displacements: the run-time speed anchors
//! (official `datasets/utils.py obtain_traj_given_speed`, called by `instance_bank.py
//! DrivePathBank.get`) and the placement of predicted distances on the path (official
//! `models/utils.py project_distance_to_drivepath`, called by `longitudinal_planning/decoder.py
//! SpeedAwarePlanQueryDecoder.forward`).
//!
//! Both follow the official f32 arithmetic (the same divisions and clamps; cumulative sums
//! accumulate in f64 and round each output, as torch's CPU `cumsum` does) and reproduce its quirks by default; the fixed behaviours sit behind
//! [`AnchorSegments::Fixed`] and [`PathProjection::Fixed`].

use aligndrive_config::{AnchorSegments, PathProjection};

/// Segment-index upper clamp of the official anchor builder (written for 6-point paths).
pub const OFFICIAL_SEGMENT_CLAMP: usize = 6;

/// Reusable per-path geometry: vertices, segment lengths and cumulative lengths.
#[derive(Clone, Debug)]
pub struct PathGeometry {
    /// `[T+1, 2]` vertices, `vertices[0] = (0, 0)`.
    vertices: Vec<f32>,
    /// `[T]` segment lengths.
    seg_len: Vec<f32>,
    /// `[T+1]` cumulative lengths, `cum[0] = 0`.
    cum: Vec<f32>,
    points: usize,
}

impl PathGeometry {
    /// Buffers for paths of `points` steps (allocated once).
    pub fn new(points: usize) -> Self {
        Self {
            vertices: vec![0.0; 2 * (points + 1)],
            seg_len: vec![0.0; points],
            cum: vec![0.0; points + 1],
            points,
        }
    }

    /// Number of path steps T.
    pub fn points(&self) -> usize {
        self.points
    }

    /// The vertices `[T+1, 2]` of the last [`PathGeometry::set`] path.
    pub fn vertices(&self) -> &[f32] {
        &self.vertices
    }

    /// Loads a path of per-step displacements `steps [T, 2]`, computing vertices (sequential
    /// cumsum), segment lengths and cumulative lengths. `from_vertices` selects the official
    /// anchor builder's variant, which measures the segments as differences of the summed
    /// vertices; the projection measures the steps themselves.
    ///
    /// # Panics
    /// If `steps` is not `[T, 2]`.
    pub fn set(&mut self, steps: &[f32], from_vertices: bool) {
        let t = self.points;
        assert_eq!(steps.len(), 2 * t, "path: steps must be [{t}, 2]");
        // torch's CPU cumsum accumulates f32 in f64 and rounds each output.
        let (mut ax, mut ay) = (0.0f64, 0.0f64);
        self.vertices[0] = 0.0;
        self.vertices[1] = 0.0;
        for i in 0..t {
            ax += f64::from(steps[2 * i]);
            ay += f64::from(steps[2 * i + 1]);
            self.vertices[2 * (i + 1)] = ax as f32;
            self.vertices[2 * (i + 1) + 1] = ay as f32;
        }
        let mut acc = 0.0f64;
        self.cum[0] = 0.0;
        for i in 0..t {
            let (dx, dy) = if from_vertices {
                (
                    self.vertices[2 * (i + 1)] - self.vertices[2 * i],
                    self.vertices[2 * (i + 1) + 1] - self.vertices[2 * i + 1],
                )
            } else {
                (steps[2 * i], steps[2 * i + 1])
            };
            self.seg_len[i] = (dx * dx + dy * dy).sqrt();
            acc += f64::from(self.seg_len[i]);
            self.cum[i + 1] = acc as f32;
        }
    }

    /// Official `obtain_traj_given_speed` for a constant step length: the positions at the
    /// arc lengths `step, 2·step, …, T·step` (cumulative sums accumulated in f64 and rounded, as torch's CPU `cumsum`), returned as per-step
    /// displacements `out [T, 2]`. The path must have been loaded with `from_vertices = true`.
    ///
    /// Segment choice: `i = searchsorted(cum, target, left)` (first vertex whose cumulative
    /// length reaches the target); `i = 0` (target ≤ 0) scales the first segment; otherwise the
    /// target is interpolated on segment `c = clamp(i, 1, hi)`, extrapolating past its end
    /// when `i > hi`, and snaps to the path end when `i >= T` (official) / `i > T` (fixed),
    /// with `hi = 6` (official, [`OFFICIAL_SEGMENT_CLAMP`]) or `T` (fixed).
    ///
    /// # Panics
    /// If `out` is not `[T, 2]`.
    pub fn speed_anchor(&self, step: f32, rule: AnchorSegments, out: &mut [f32]) {
        let t = self.points;
        assert_eq!(out.len(), 2 * t, "anchor: out must be [{t}, 2]");
        let (hi, out_from) = match rule {
            AnchorSegments::Official => (OFFICIAL_SEGMENT_CLAMP.min(t), t),
            AnchorSegments::Fixed => (t, t + 1),
        };
        let v = &self.vertices;
        let mut acc = 0.0f64;
        let (mut px, mut py) = (0.0f32, 0.0f32);
        for k in 0..t {
            acc += f64::from(step);
            let target = acc as f32;
            let idx = self.cum.partition_point(|&c| c < target);
            let (x, y) = if idx >= out_from {
                (v[2 * t], v[2 * t + 1])
            } else if idx == 0 {
                let r = target / self.seg_len[0].max(1e-6);
                (r * (v[2] - v[0]), r * (v[3] - v[1]))
            } else {
                let c = idx.clamp(1, hi);
                let (d0, d1) = (self.cum[c - 1], self.cum[c]);
                let r = (target - d0) / (d1 - d0).max(1e-6);
                let (x0, y0, x1, y1) = (v[2 * (c - 1)], v[2 * (c - 1) + 1], v[2 * c], v[2 * c + 1]);
                (x0 + r * (x1 - x0), y0 + r * (y1 - y0))
            };
            out[2 * k] = x - px;
            out[2 * k + 1] = y - py;
            (px, py) = (x, y);
        }
    }

    /// Official `project_distance_to_drivepath`: per-step distances `dist [T]` are summed
    /// (f64 accumulation, as torch's CPU `cumsum`), clamped at the path length, and placed on the path (loaded with
    /// `from_vertices = false`); returns per-step displacements `out [T, 2]`.
    ///
    /// For each segment `j`, `ratio = clamp((d − cum_j)/(len_j + 1e-6), 0, 1)` and the segment
    /// counts when `cum_j <= d <= cum_{j+1}`; the official code sums every counted segment's
    /// point (a distance on a shared vertex counts twice, [`PathProjection::Official`]); the
    /// fixed rule takes the first counted segment only. No counted segment (a negative
    /// distance) gives the origin.
    ///
    /// # Panics
    /// If `dist` is not `[T]` or `out` not `[T, 2]`.
    pub fn project_distances(&self, dist: &[f32], rule: PathProjection, out: &mut [f32]) {
        let t = self.points;
        assert!(
            dist.len() == t && out.len() == 2 * t,
            "projection: dist [{t}], out [{t}, 2]"
        );
        let total = self.cum[t];
        let v = &self.vertices;
        let mut acc = 0.0f64;
        let (mut px, mut py) = (0.0f32, 0.0f32);
        for k in 0..t {
            acc += f64::from(dist[k]);
            let d = acc as f32;
            let dc = if d > total { total } else { d };
            let (mut x, mut y) = (0.0f32, 0.0f32);
            for j in 0..t {
                if !(dc >= self.cum[j] && dc <= self.cum[j + 1]) {
                    continue;
                }
                let r = ((dc - self.cum[j]) / (self.seg_len[j] + 1e-6)).clamp(0.0, 1.0);
                let (x0, y0, x1, y1) = (v[2 * j], v[2 * j + 1], v[2 * j + 2], v[2 * j + 3]);
                x += x0 + r * (x1 - x0);
                y += y0 + r * (y1 - y0);
                if rule == PathProjection::Fixed {
                    break;
                }
            }
            out[2 * k] = x - px;
            out[2 * k + 1] = y - py;
            (px, py) = (x, y);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A straight path along +y with unit... 2 m steps.
    fn straight(t: usize) -> Vec<f32> {
        (0..t).flat_map(|_| [0.0, 2.0]).collect()
    }

    fn cumsum(steps: &[f32]) -> Vec<(f32, f32)> {
        let (mut x, mut y) = (0.0, 0.0);
        steps
            .chunks(2)
            .map(|s| {
                x += s[0];
                y += s[1];
                (x, y)
            })
            .collect()
    }

    #[test]
    fn anchor_on_a_straight_path_runs_at_the_speed() {
        let mut g = PathGeometry::new(15);
        g.set(&straight(15), true);
        let mut out = vec![0.0; 30];
        g.speed_anchor(0.8, AnchorSegments::Official, &mut out);
        let abs = cumsum(&out);
        for (k, (x, y)) in abs.iter().enumerate() {
            assert!(x.abs() < 1e-6 && (y - 0.8 * (k + 1) as f32).abs() < 1e-4);
        }
    }

    #[test]
    fn official_clamp_extrapolates_segment_six_and_fixed_follows_the_bend() {
        // 6 steps up +y, then 9 steps along +x: a target at 14 m lies on the bend's 2nd step.
        let mut steps = vec![];
        for i in 0..15 {
            steps.extend(if i < 6 { [0.0, 2.0] } else { [2.0, 0.0] });
        }
        let mut g = PathGeometry::new(15);
        g.set(&steps, true);
        let mut out = vec![0.0; 30];
        g.speed_anchor(1.4, AnchorSegments::Official, &mut out);
        let (x, y) = cumsum(&out)[9]; // 14 m
        assert!(
            x.abs() < 1e-4 && (y - 14.0).abs() < 1e-4,
            "official: ({x}, {y})"
        );
        g.speed_anchor(1.4, AnchorSegments::Fixed, &mut out);
        let (x, y) = cumsum(&out)[9];
        assert!(
            (x - 2.0).abs() < 1e-4 && (y - 12.0).abs() < 1e-4,
            "fixed: ({x}, {y})"
        );
        // Beyond the 14th vertex (28 m) the official builder snaps to the end (30 m along).
        g.speed_anchor(1.9, AnchorSegments::Official, &mut out);
        let (x, y) = cumsum(&out)[14]; // 28.5 m
        assert!(
            (x - 18.0).abs() < 1e-4 && (y - 12.0).abs() < 1e-4,
            "snap: ({x}, {y})"
        );
    }

    #[test]
    fn projection_clamps_and_double_counts_a_vertex() {
        let mut g = PathGeometry::new(3);
        g.set(&[0.0, 2.0, 0.0, 2.0, 2.0, 0.0], false);
        let mut out = vec![0.0; 6];
        // distances 1, 1 (on the vertex at 2 m), 10 (clamped at 6 m)
        g.project_distances(&[1.0, 1.0, 10.0], PathProjection::Official, &mut out);
        let abs = cumsum(&out);
        assert!((abs[0].1 - 1.0).abs() < 1e-5);
        // the official masks count the shared vertex (0, 2) twice: (0, 4)
        assert!(
            abs[1].0.abs() < 1e-5 && (abs[1].1 - 4.0).abs() < 1e-4,
            "{:?}",
            abs[1]
        );
        assert!((abs[2].0 - 2.0).abs() < 1e-4 && (abs[2].1 - 4.0).abs() < 1e-4);
        g.project_distances(&[1.0, 1.0, 10.0], PathProjection::Fixed, &mut out);
        let abs = cumsum(&out);
        assert!(
            abs[1].0.abs() < 1e-5 && (abs[1].1 - 2.0).abs() < 1e-4,
            "{:?}",
            abs[1]
        );
        // a negative distance maps to the origin
        g.project_distances(&[-1.0, 0.5, 0.5], PathProjection::Official, &mut out);
        assert_eq!((out[0], out[1]), (0.0, 0.0));
    }
}
