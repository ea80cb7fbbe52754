//! Plausible anchors for the seeded weight generator (a real checkpoint overrides them).
//!
//! Deterministic (SplitMix64 from a fixed per-tensor seed), independent of the weight seed so
//! that every generated checkpoint starts from the same scene-shaped priors:
//! - det boxes spread over x∈[−15,15], y∈[−30,30] (lidar frame), z≈−1, log sizes ≈
//!   ln(1.9, 4.5, 1.6), random yaw as (sin, cos), zero velocity;
//! - map polylines: straight or gently curved lines 10–30 m long inside the ROI.
//!
//! (The official anchors come from k-means files, `kmeans_det_900.npy` / `kmeans_map_100.npy`,
//! and are `nn.Parameter`s of the checkpoint.)

use std::f32::consts::PI;

struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let u = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * u
    }
}

/// `n` box anchors `[n, 11]`.
pub fn default_det_anchors(n: usize) -> Vec<f32> {
    let mut r = Rng(seed_of("det_anchor"));
    let mut v = Vec::with_capacity(n * 11);
    for _ in 0..n {
        let yaw = r.uniform(-PI, PI);
        v.extend_from_slice(&[
            r.uniform(-15.0, 15.0),
            r.uniform(-30.0, 30.0),
            r.uniform(-1.3, -0.7),
            (1.9f32 * r.uniform(0.8, 1.2)).ln(),
            (4.5f32 * r.uniform(0.8, 1.2)).ln(),
            (1.6f32 * r.uniform(0.8, 1.2)).ln(),
            yaw.sin(),
            yaw.cos(),
            0.0,
            0.0,
            0.0,
        ]);
    }
    v
}

/// FNV-1a of a tag: the fixed seed of one anchor family.
fn seed_of(tag: &str) -> u64 {
    tag.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
    })
}

/// `n` polylines of `points` points, flat `[n, 2·points]` (x0, y0, x1, y1, …).
pub fn default_map_anchors(n: usize, points: usize) -> Vec<f32> {
    let mut r = Rng(seed_of("map_anchor"));
    let mut v = Vec::with_capacity(n * points * 2);
    for _ in 0..n {
        let len = r.uniform(10.0, 30.0);
        let heading = r.uniform(-PI, PI);
        let curvature = r.uniform(-0.04, 0.04);
        let (x0, y0) = (r.uniform(-12.0, 12.0), r.uniform(-25.0, 25.0));
        for k in 0..points {
            let s = len * (k as f32 / (points.max(2) - 1) as f32 - 0.5);
            let th = heading + curvature * s;
            // Arc through (x0, y0): integrate the heading analytically.
            let (dx, dy) = if curvature.abs() < 1e-6 {
                (s * heading.cos(), s * heading.sin())
            } else {
                (
                    (th.sin() - heading.sin()) / curvature,
                    -(th.cos() - heading.cos()) / curvature,
                )
            };
            v.push((x0 + dx).clamp(-15.0, 15.0));
            v.push((y0 + dy).clamp(-30.0, 30.0));
        }
    }
    v
}
