//! Plan anchors: the two anchor encoders, the cumulative sum the deformable op samples along,
//! and the generator's stand-in for the checkpoint's `instance_bank.anchor`.
//!
//! Official sources: `models/instance_bank.py InstanceBankPlan.__init__` (anchor construction),
//! `models/longitudinal_planning/longitudinal_planning_module.py
//! LongitudinalPlanningModule.encode_anchor` (which encoder sees which granularity) and
//! `forward_one_layer`, op `deformable` (cumsum before the key points).
//!
//! Query `q` is mode `q / 4`, granularity `q % 4` in the order 2 m path, 5 m path, 5 Hz, 2 Hz.
//! Anchors are **per-step differences** `[Q, 2S]`. The 2 m path and 5 Hz granularities go through
//! `anchor_encoder` (all `2S` values), the 5 m path and 2 Hz through `anchor_encoder_low_frency`
//! on their first `2L` values (`L = low_frequency_points`, 6).

use aligndrive_nn::{Seq, SeqScratch, Vb};

use super::grow;

/// Granularity indices that use the low-frequency encoder (official `low_frency_grand`:
/// `spatial_interval_5_traj`, `temporal_interval_5_traj`).
pub(crate) const LOW_FREQUENCY: [usize; 2] = [1, 3];

/// Whether granularity `g` (0..4) is a low-frequency one.
pub(crate) fn is_low_frequency(g: usize) -> bool {
    LOW_FREQUENCY.contains(&g)
}

/// Work buffers of [`AnchorEncoder::forward`].
#[derive(Debug, Default)]
pub(crate) struct AnchorEncScratch {
    hi_in: Vec<f32>,
    lo_in: Vec<f32>,
    hi_out: Vec<f32>,
    lo_out: Vec<f32>,
    seq: SeqScratch,
}

/// `anchor_encoder` and `anchor_encoder_low_frency` (`SparsePoint3DEncoder` = `lrl(C,1,2)` on
/// the flat per-step anchor), routed by granularity.
#[derive(Debug)]
pub(crate) struct AnchorEncoder {
    high: Seq,
    low: Seq,
    c: usize,
    anchor_dim: usize,
    low_dim: usize,
}

impl AnchorEncoder {
    /// Loads `anchor_encoder.pos_fc.*` (input `2S`) and `anchor_encoder_low_frency.pos_fc.*`
    /// (input `2L`) under the head's vb.
    pub(crate) fn load(head: &Vb, c: usize, path_points: usize, low_points: usize) -> Self {
        Self {
            high: Seq::lrl(
                &head.pp("anchor_encoder").pp("pos_fc"),
                c,
                1,
                2,
                2 * path_points,
            ),
            low: Seq::lrl(
                &head.pp("anchor_encoder_low_frency").pp("pos_fc"),
                c,
                1,
                2,
                2 * low_points,
            ),
            c,
            anchor_dim: 2 * path_points,
            low_dim: 2 * low_points,
        }
    }

    /// `out[n, C] = encode(anchor[n, 2S])` where row `r` belongs to granularity `r % 4` (rows are
    /// whole query sets, query fastest). Allocates only while `s` grows.
    pub(crate) fn forward(
        &self,
        anchor: &[f32],
        n: usize,
        out: &mut [f32],
        s: &mut AnchorEncScratch,
    ) {
        let (c, a, l) = (self.c, self.anchor_dim, self.low_dim);
        let n_low = (0..n).filter(|r| is_low_frequency(r % 4)).count();
        let n_high = n - n_low;
        grow(&mut s.hi_in, n_high * a);
        grow(&mut s.lo_in, n_low * l);
        let (mut hi, mut lo) = (0, 0);
        for r in 0..n {
            let row = &anchor[r * a..(r + 1) * a];
            if is_low_frequency(r % 4) {
                s.lo_in[lo * l..(lo + 1) * l].copy_from_slice(&row[..l]);
                lo += 1;
            } else {
                s.hi_in[hi * a..(hi + 1) * a].copy_from_slice(row);
                hi += 1;
            }
        }
        grow(&mut s.hi_out, n_high * c);
        grow(&mut s.lo_out, n_low * c);
        self.high.forward(
            &s.hi_in[..n_high * a],
            n_high,
            &mut s.hi_out[..n_high * c],
            &mut s.seq,
        );
        self.low.forward(
            &s.lo_in[..n_low * l],
            n_low,
            &mut s.lo_out[..n_low * c],
            &mut s.seq,
        );
        let (mut hi, mut lo) = (0, 0);
        for r in 0..n {
            let dst = &mut out[r * c..(r + 1) * c];
            if is_low_frequency(r % 4) {
                dst.copy_from_slice(&s.lo_out[lo * c..(lo + 1) * c]);
                lo += 1;
            } else {
                dst.copy_from_slice(&s.hi_out[hi * c..(hi + 1) * c]);
                hi += 1;
            }
        }
    }
}

/// Per-step `[n, S, 2]` to absolute points in place-free form: `out = cumsum over steps`.
pub(crate) fn cumsum_steps(per_step: &[f32], n: usize, points: usize, out: &mut [f32]) {
    for r in 0..n {
        let (mut x, mut y) = (0.0f32, 0.0f32);
        for k in 0..points {
            let i = (r * points + k) * 2;
            x += per_step[i];
            y += per_step[i + 1];
            out[i] = x;
            out[i + 1] = y;
        }
    }
}

/// The generator's `instance_bank.anchor [modes·4, 2S]`, built the way the official constructor
/// builds it from the k-means vocabulary (`InstanceBankPlan.__init__`): absolute polylines per
/// mode and granularity, the 6-point ones **zero-padded to S points**, a zero point prepended and
/// then differenced, so that the 5 m path and 2 Hz anchors jump back to the origin at step 6
/// (the official quirk; the trained values come from the checkpoint).
///
/// The stand-in polylines: mode `m` bends with curvature `κ_m ∈ [−0.04, 0.04]` 1/m (x right,
/// y forward, lidar axes); the 2 m path at arc lengths `2(k+1)`, the 5 m path at `5(k+1)`, the
/// 5 Hz and 2 Hz trajectories at speeds `3 + m` m/s sampled every 0.2 s and 0.5 s.
pub fn default_plan_anchors(modes: usize, path_points: usize, low_points: usize) -> Vec<f32> {
    let s = path_points;
    let mut out = Vec::with_capacity(modes * 4 * 2 * s);
    for m in 0..modes {
        let kappa = if modes > 1 {
            -0.04 + 0.08 * m as f32 / (modes - 1) as f32
        } else {
            0.0
        };
        let speed = 3.0 + m as f32;
        for g in 0..4 {
            let (spacing, count) = match g {
                0 => (2.0, s),
                1 => (5.0, low_points),
                2 => (speed * 0.2, s),
                _ => (speed * 0.5, low_points),
            };
            let mut abs = vec![[0.0f32; 2]; s];
            for (k, p) in abs.iter_mut().enumerate().take(count) {
                let arc = spacing * (k + 1) as f32;
                *p = [0.5 * kappa * arc * arc, arc];
            }
            let mut prev = [0.0f32; 2];
            for p in abs {
                out.push(p[0] - prev[0]);
                out.push(p[1] - prev[1]);
                prev = p;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_nn::WeightSource;

    #[test]
    fn generated_anchors_reproduce_the_zero_padding_jump() {
        let a = default_plan_anchors(6, 15, 6);
        assert_eq!(a.len(), 24 * 30);
        let mut abs = vec![0.0; a.len()];
        cumsum_steps(&a, 24, 15, &mut abs);
        for q in 0..24 {
            let row = &abs[q * 30..(q + 1) * 30];
            if is_low_frequency(q % 4) {
                // the 7th point (index 6) is back at the origin, and so is every later one
                assert!(row[12..].iter().all(|v| v.abs() < 1e-5), "query {q}");
                assert!(row[11] > 1.0, "query {q} real points are ahead");
            } else {
                assert!(row[29] > 5.0, "query {q} reaches ahead");
            }
        }
    }

    #[test]
    fn encoder_routes_granularities() {
        let vb = WeightSource::generator(3).root();
        let enc = AnchorEncoder::load(&vb, 16, 15, 6);
        let a = default_plan_anchors(6, 15, 6);
        let mut out = vec![0.0; 24 * 16];
        enc.forward(&a, 24, &mut out, &mut AnchorEncScratch::default());
        // a low-frequency row only depends on its first 12 values
        let mut b = a.clone();
        b[30 + 20] += 5.0; // query 1 (5 m path), step 10
        b[20] += 5.0; // query 0 (2 m path), step 10
        let mut out2 = vec![0.0; 24 * 16];
        enc.forward(&b, 24, &mut out2, &mut AnchorEncScratch::default());
        assert_eq!(&out[16..32], &out2[16..32]);
        assert_ne!(&out[..16], &out2[..16]);
    }
}
