//! The official `InstanceBank` (`models/instance_bank.py InstanceBank.{get,update,cache}`, with
//! `SparseBox3DKeyPointsGenerator.anchor_projection` / `SparsePoint3DKeyPointsGenerator` as the
//! anchor handler): learned anchors and features, plus the temporal top-k memory with
//! ego-motion compensation. At the SOTA config only the det bank keeps memory (600 of 900,
//! decay 0.6, `queue_length = 1`); the map bank has `num_temp_instances = 0`.
//!
//! - `get`: `dt = t_cur − t_prev`, `mask = |dt| ≤ max`; cached anchors are moved into the current
//!   frame with `T = inv(lidar2global_cur)·lidar2global_prev` (boxes: `c' = R(c + v·dt) + t`,
//!   `[cos', sin'] = R₂[cos, sin]` stored back as (sin', cos'), `v' = Rv`; polylines
//!   `p' = R₂p + t₂`). Returns `dt` if `dt ≠ 0 && mask`, else the default interval.
//! - `update` (after block 0's refine): `[cached ; top (N − T) current by max logit]` where the
//!   mask holds; the stored confidence is zeroed where it does not.
//! - `cache` (frame end): `c = σ(max logit)`, `c[:T] = max(c_prev·decay, c[:T])`, keep the top T
//!   features, anchors and confidences (no velocity zeroing of static classes: that was HiP-AD).
//!   With `T = 0` nothing is cached and `get` never reports memory.
//!
//! Keys: `head.{det,map}_head.instance_bank.{anchor, instance_feature}` and, for the box bank,
//! `anchor_handler.fix_scale [1, 3]` (the default `SparseBox3DKeyPointsGenerator()` handler's
//! frozen parameter: loaded and checked, never read by `anchor_projection`).

use nalgebra::Matrix4;

use aligndrive_nn::{Init, Tensor, Vb, sigmoid, topk_indices_into};

use super::BOX_DIM;

/// A rigid 4×4 pose in f64 (nalgebra).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Pose(pub Matrix4<f64>);

impl Pose {
    /// The all-zero matrix: no pose yet.
    pub(crate) fn zero() -> Self {
        Self(Matrix4::zeros())
    }

    /// From a row-major `[4, 4]` f32 slice; `None` if not 16 finite values or not invertible.
    pub(crate) fn from_slice(v: &[f32]) -> Option<Self> {
        if v.len() != 16 || v.iter().any(|x| !x.is_finite()) {
            return None;
        }
        let p = Self(Matrix4::from_fn(|r, c| f64::from(v[r * 4 + c])));
        p.inverse().map(|_| p)
    }

    /// The inverse by LU with partial pivoting (as `np.linalg.inv`); `None` if a pivot is
    /// below 1e-12 (singular).
    pub(crate) fn inverse(&self) -> Option<Self> {
        let lu = self.0.lu();
        if lu.u().diagonal().iter().any(|d| d.abs() < 1e-12) {
            return None;
        }
        lu.try_inverse().map(Self)
    }

    /// `self · rhs`.
    pub(crate) fn mul(&self, rhs: &Self) -> Self {
        Self(self.0 * rhs.0)
    }

    /// Row-major f32 values.
    pub(crate) fn to_f32(self) -> [f32; 16] {
        std::array::from_fn(|i| self.0[(i / 4, i % 4)] as f32)
    }
}

/// What the bank's anchors are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum BankKind {
    /// 3-D boxes `[11]`.
    Box,
    /// BEV polylines `[2·points]`.
    Polyline,
}

/// The result of [`InstanceBank::get`].
#[derive(Clone, Copy, Debug)]
pub(crate) struct BankFrame {
    /// The bank holds (projected) memory from an earlier frame.
    pub has_temp: bool,
    /// Time interval for the velocity refinement.
    pub dt: f32,
}

/// One modality's instance bank.
#[derive(Debug)]
pub(crate) struct InstanceBank {
    kind: BankKind,
    n: usize,
    n_temp: usize,
    dim: usize,
    c: usize,
    anchor: Tensor,
    feature: Tensor,
    decay: f32,
    max_dt: f32,
    default_dt: f32,
    /// Cached features `[T, C]` (valid when `has_cache`).
    pub cached_feature: Vec<f32>,
    /// Cached anchors `[T, dim]`, projected into the current frame by `get`.
    pub cached_anchor: Vec<f32>,
    /// Cached confidences `[T]` as the last `cache` stored them (`temp_confidence`); `update`
    /// zeroes [`Self::confidence`] when the mask fails but never this copy.
    pub cached_confidence: Vec<f32>,
    confidence: Vec<f32>,
    has_cache: bool,
    has_confidence: bool,
    mask: bool,
    prev_ts: f64,
    prev_pose: Pose,
    idx: Vec<usize>,
    conf: Vec<f32>,
    sel_f: Vec<f32>,
    sel_a: Vec<f32>,
    /// The memory as [`InstanceBank::save`] last copied it (preallocated).
    saved: Memory,
}

/// A copy of a bank's temporal memory: what `get`, `update` and `cache` change.
#[derive(Debug)]
struct Memory {
    cached_feature: Vec<f32>,
    cached_anchor: Vec<f32>,
    cached_confidence: Vec<f32>,
    confidence: Vec<f32>,
    has_cache: bool,
    has_confidence: bool,
    mask: bool,
    prev_ts: f64,
    prev_pose: Pose,
}

/// Bank sizes and temporal parameters.
pub(crate) struct BankSpec {
    pub kind: BankKind,
    pub n: usize,
    pub n_temp: usize,
    pub dim: usize,
    pub c: usize,
    pub decay: f32,
    pub max_dt: f32,
    pub default_dt: f32,
    /// `true`: learned instance features (generator: Xavier uniform, as HiP-AD's map bank with
    /// `feat_grad=True`); `false`: all zeros (the det bank, `feat_grad=False`).
    pub learned_feature: bool,
}

impl InstanceBank {
    /// Loads `anchor [n, dim]` (generator: `default_anchor`) and `instance_feature [n, C]`.
    pub(crate) fn load(vb: &Vb, spec: BankSpec, default_anchor: Vec<f32>) -> Self {
        let anchor = vb.get(&[spec.n, spec.dim], "anchor", Init::Values(default_anchor));
        let feat_init = if spec.learned_feature {
            Init::Uniform {
                bound: (6.0 / (spec.n + spec.c) as f32).sqrt(),
            }
        } else {
            Init::Constant(0.0)
        };
        let feature = vb.get(&[spec.n, spec.c], "instance_feature", feat_init);
        if spec.kind == BankKind::Box {
            // Frozen parameter of the anchor handler: loaded (strict checkpoint), never read.
            let _ = vb
                .pp("anchor_handler")
                .get(&[1, 3], "fix_scale", Init::Constant(0.0));
        }
        let (t, n) = (spec.n_temp, spec.n);
        Self {
            kind: spec.kind,
            n,
            n_temp: t,
            dim: spec.dim,
            c: spec.c,
            anchor,
            feature,
            decay: spec.decay,
            max_dt: spec.max_dt,
            default_dt: spec.default_dt,
            cached_feature: vec![0.0; t * spec.c],
            cached_anchor: vec![0.0; t * spec.dim],
            cached_confidence: vec![0.0; t],
            confidence: vec![0.0; t],
            has_cache: false,
            has_confidence: false,
            mask: true,
            prev_ts: 0.0,
            prev_pose: Pose::zero(),
            idx: Vec::with_capacity(n),
            conf: vec![0.0; n],
            sel_f: vec![0.0; n * spec.c],
            sel_a: vec![0.0; n * spec.dim],
            saved: Memory {
                cached_feature: vec![0.0; t * spec.c],
                cached_anchor: vec![0.0; t * spec.dim],
                cached_confidence: vec![0.0; t],
                confidence: vec![0.0; t],
                has_cache: false,
                has_confidence: false,
                mask: true,
                prev_ts: 0.0,
                prev_pose: Pose::zero(),
            },
        }
    }

    /// Copies the temporal memory aside (into preallocated buffers: no allocation), so that a
    /// frame that must not be learned from can be run and then undone by [`Self::restore`].
    pub(crate) fn save(&mut self) {
        let s = &mut self.saved;
        s.cached_feature.copy_from_slice(&self.cached_feature);
        s.cached_anchor.copy_from_slice(&self.cached_anchor);
        s.cached_confidence.copy_from_slice(&self.cached_confidence);
        s.confidence.copy_from_slice(&self.confidence);
        (s.has_cache, s.has_confidence, s.mask) = (self.has_cache, self.has_confidence, self.mask);
        (s.prev_ts, s.prev_pose) = (self.prev_ts, self.prev_pose);
    }

    /// Puts back the memory [`Self::save`] copied: the bank is as before the frames since.
    pub(crate) fn restore(&mut self) {
        let s = &self.saved;
        self.cached_feature.copy_from_slice(&s.cached_feature);
        self.cached_anchor.copy_from_slice(&s.cached_anchor);
        self.cached_confidence.copy_from_slice(&s.cached_confidence);
        self.confidence.copy_from_slice(&s.confidence);
        (self.has_cache, self.has_confidence, self.mask) = (s.has_cache, s.has_confidence, s.mask);
        (self.prev_ts, self.prev_pose) = (s.prev_ts, s.prev_pose);
    }

    /// Drops the temporal memory.
    pub(crate) fn reset(&mut self) {
        self.has_cache = false;
        self.has_confidence = false;
        self.mask = true;
    }

    /// Fills `feat [n, C]`, `anchor [n, dim]` with the learned queries and projects the memory.
    pub(crate) fn get(
        &mut self,
        ts: f64,
        pose: &Pose,
        feat: &mut [f32],
        anchor: &mut [f32],
    ) -> BankFrame {
        feat[..self.n * self.c].copy_from_slice(&self.feature.data);
        anchor[..self.n * self.dim].copy_from_slice(&self.anchor.data);
        if !self.has_cache {
            self.reset();
            return BankFrame {
                has_temp: false,
                dt: self.default_dt,
            };
        }
        let dt = (ts - self.prev_ts) as f32;
        self.mask = dt.abs() <= self.max_dt;
        // `pose` was checked invertible when the input was validated.
        let t = pose
            .inverse()
            .map_or(Pose::zero(), |inv| inv.mul(&self.prev_pose));
        let m: [f32; 16] = t.to_f32();
        let rot =
            |i: usize, v: [f32; 3]| m[i * 4] * v[0] + m[i * 4 + 1] * v[1] + m[i * 4 + 2] * v[2];
        match self.kind {
            BankKind::Box => {
                for a in self.cached_anchor.chunks_exact_mut(BOX_DIM) {
                    let c = [a[0] + a[8] * dt, a[1] + a[9] * dt, a[2] + a[10] * dt];
                    let v = [a[8], a[9], a[10]];
                    let (cs, sn) = (a[7], a[6]);
                    for i in 0..3 {
                        a[i] = rot(i, c) + m[i * 4 + 3];
                        a[8 + i] = rot(i, v);
                    }
                    let cos2 = m[0] * cs + m[1] * sn;
                    let sin2 = m[4] * cs + m[5] * sn;
                    a[6] = sin2;
                    a[7] = cos2;
                }
            }
            BankKind::Polyline => {
                for p in self.cached_anchor.chunks_exact_mut(2) {
                    let (x, y) = (p[0], p[1]);
                    p[0] = m[0] * x + m[1] * y + m[3];
                    p[1] = m[4] * x + m[5] * y + m[7];
                }
            }
        }
        let dt_out = if dt != 0.0 && self.mask {
            dt
        } else {
            self.default_dt
        };
        BankFrame {
            has_temp: true,
            dt: dt_out,
        }
    }

    /// After block 0's refine: `[cached ; top (n − T) of the current queries]` (where the mask
    /// holds). `cls` is `[n, classes]`.
    pub(crate) fn update(
        &mut self,
        feat: &mut [f32],
        anchor: &mut [f32],
        cls: &[f32],
        classes: usize,
    ) {
        if !self.has_cache {
            return;
        }
        if !self.mask {
            self.confidence.fill(0.0);
            return;
        }
        let (n, t, c, d) = (self.n, self.n_temp, self.c, self.dim);
        for (i, row) in cls[..n * classes].chunks_exact(classes).enumerate() {
            self.conf[i] = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        }
        topk_indices_into(&self.conf[..n], n - t, &mut self.idx);
        for (j, &i) in self.idx.iter().enumerate() {
            self.sel_f[j * c..(j + 1) * c].copy_from_slice(&feat[i * c..(i + 1) * c]);
            self.sel_a[j * d..(j + 1) * d].copy_from_slice(&anchor[i * d..(i + 1) * d]);
        }
        feat[..t * c].copy_from_slice(&self.cached_feature);
        anchor[..t * d].copy_from_slice(&self.cached_anchor);
        feat[t * c..n * c].copy_from_slice(&self.sel_f[..(n - t) * c]);
        anchor[t * d..n * d].copy_from_slice(&self.sel_a[..(n - t) * d]);
    }

    /// Frame end: keeps the top T queries as memory.
    pub(crate) fn cache(
        &mut self,
        feat: &[f32],
        anchor: &[f32],
        cls: &[f32],
        classes: usize,
        ts: f64,
        pose: &Pose,
    ) {
        let (n, t, c, d) = (self.n, self.n_temp, self.c, self.dim);
        if t == 0 {
            return;
        }
        for (i, row) in cls[..n * classes].chunks_exact(classes).enumerate() {
            let best = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            self.conf[i] = sigmoid(best);
        }
        if self.has_confidence {
            for i in 0..t {
                self.conf[i] = (self.confidence[i] * self.decay).max(self.conf[i]);
            }
        }
        topk_indices_into(&self.conf[..n], t, &mut self.idx);
        for (j, &i) in self.idx.iter().enumerate() {
            self.confidence[j] = self.conf[i];
            self.cached_feature[j * c..(j + 1) * c].copy_from_slice(&feat[i * c..(i + 1) * c]);
            self.cached_anchor[j * d..(j + 1) * d].copy_from_slice(&anchor[i * d..(i + 1) * d]);
        }
        self.cached_confidence.copy_from_slice(&self.confidence);
        self.has_cache = true;
        self.has_confidence = true;
        self.prev_ts = ts;
        self.prev_pose = *pose;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(x: f64, y: f64, yaw: f64) -> Pose {
        let (c, s) = (yaw.cos(), yaw.sin());
        Pose(Matrix4::new(
            c, -s, 0.0, x, s, c, 0.0, y, 0.0, 0.0, 1.0, 1.84, 0.0, 0.0, 0.0, 1.0,
        ))
    }

    #[test]
    fn inverse_roundtrip() {
        let p = pose(120.0, 40.0, 0.3);
        let i = p.inverse().expect("invertible");
        let e = p.mul(&i);
        for r in 0..4 {
            for c in 0..4 {
                let want = if r == c { 1.0 } else { 0.0 };
                assert!((e.0[(r, c)] - want).abs() < 1e-9);
            }
        }
        assert!(Pose::from_slice(&[0.0; 16]).is_none());
    }

    #[test]
    fn static_box_stays_in_place_in_world() {
        // A box 10 m ahead, ego moves 2 m forward: the box must appear 8 m ahead.
        let src = aligndrive_nn::WeightSource::generator(1);
        let spec = BankSpec {
            kind: BankKind::Box,
            n: 2,
            n_temp: 1,
            dim: BOX_DIM,
            c: 4,
            decay: 0.6,
            max_dt: 2.0,
            default_dt: 0.5,
            learned_feature: false,
        };
        let mut bank = InstanceBank::load(&src.root(), spec, vec![0.0; 22]);
        let feat = vec![0.0; 8];
        let mut anchor = vec![0.0; 22];
        anchor[1] = 10.0;
        anchor[7] = 1.0;
        anchor[11 + 7] = 1.0;
        let cls = vec![5.0, -5.0];
        bank.cache(&feat, &anchor, &cls, 1, 0.0, &pose(0.0, 0.0, 0.0));
        let (mut f2, mut a2) = (vec![0.0; 8], vec![0.0; 22]);
        let fr = bank.get(0.5, &pose(0.0, 2.0, 0.0), &mut f2, &mut a2);
        assert!(fr.has_temp);
        assert_eq!(fr.dt, 0.5);
        assert!((bank.cached_anchor[1] - 8.0).abs() < 1e-5);
        assert!((bank.cached_anchor[7] - 1.0).abs() < 1e-6);
    }
}
