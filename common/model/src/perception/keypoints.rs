//! Key-point generators of the deformable aggregation (spec §6).
//!
//! - Box (`SparseBox3DKeyPointsGenerator`): `kps_generator.fix_scale [7,3]` fixed points plus
//!   `n` learnable ones `σ(learnable_fc(src)) − 0.5`; each scaled by `exp(W,L,H)`, rotated by the
//!   anchor's (cos, sin) **without renormalising**, offset by the centre. The official DFA calls
//!   the generator as `kps_generator(anchor, instance_feature)` (`models/blocks.py
//!   DeformableFeatureAggregation.forward`), so the learnable offsets come from the **instance
//!   feature**.
//! - Polyline (`SparsePoint3DKeyPointsGenerator`): `learnable_fc(feat)` → offsets `[S,5,3,2]`
//!   (raw metres) added to the anchor points; `z = −1.84023 + h`, `h ∈ (0, .5, −.5, 1, −1)`;
//!   flattened sample-major, then height, then learnable point (P = 15·S).

use aligndrive_nn::{Init, Linear, Tensor, Vb, sigmoid};

use super::anchor_encoder::grow;
use super::{BOX_DIM, BOX_FIXED_POINTS};

/// Ground height of the lidar frame (HiP-AD B2D).
pub(crate) const GROUND_HEIGHT: f32 = -1.84023;
/// Fixed heights above the ground of the polyline key points.
pub(crate) const FIX_HEIGHTS: [f32; 5] = [0.0, 0.5, -0.5, 1.0, -1.0];
/// Learnable key points per polyline sample and height.
const MAP_LEARNABLE: usize = 3;

/// SparseDrive's 7 fixed box points (centre and ±0.45 along each axis).
const FIX_SCALE: [f32; 21] = [
    0.0, 0.0, 0.0, 0.45, 0.0, 0.0, -0.45, 0.0, 0.0, 0.0, 0.45, 0.0, 0.0, -0.45, 0.0, 0.0, 0.0,
    0.45, 0.0, 0.0, -0.45,
];

/// Which generator a deformable block uses.
#[derive(Clone, Debug)]
pub(crate) enum KeyPoints {
    /// Box key points (learnable offsets from the instance feature).
    Box {
        /// `[7, 3]`.
        fix_scale: Tensor,
        /// `C → 3·n`.
        learnable_fc: Linear,
        /// Learnable points n.
        n: usize,
    },
    /// Polyline key points (offsets from the instance feature).
    Polyline {
        /// `C → S·5·3·2`.
        learnable_fc: Linear,
        /// Points per polyline S.
        s: usize,
    },
}

impl KeyPoints {
    pub(crate) fn load_box(vb: &Vb, c: usize, n: usize) -> Self {
        let fix_scale = vb.get(
            &[BOX_FIXED_POINTS, 3],
            "fix_scale",
            Init::Values(FIX_SCALE.to_vec()),
        );
        Self::Box {
            fix_scale,
            learnable_fc: Linear::load(&vb.pp("learnable_fc"), c, 3 * n, true),
            n,
        }
    }

    pub(crate) fn load_polyline(vb: &Vb, c: usize, s: usize) -> Self {
        let out = s * FIX_HEIGHTS.len() * MAP_LEARNABLE * 2;
        Self::Polyline {
            learnable_fc: Linear::load(&vb.pp("learnable_fc"), c, out, true),
            s,
        }
    }

    /// Points per instance.
    pub(crate) fn num_points(&self) -> usize {
        match self {
            Self::Box { n, .. } => BOX_FIXED_POINTS + n,
            Self::Polyline { s, .. } => s * FIX_HEIGHTS.len() * MAP_LEARNABLE,
        }
    }

    /// `kp[n, P, 3]` from `anchor` and the instance feature `src` (`[n, C]`).
    pub(crate) fn forward(
        &self,
        anchor: &[f32],
        src: &[f32],
        n: usize,
        kp: &mut [f32],
        lin: &mut Vec<f32>,
    ) {
        match self {
            Self::Box {
                fix_scale,
                learnable_fc,
                n: nl,
            } => {
                let p = BOX_FIXED_POINTS + nl;
                grow(lin, n * 3 * nl);
                learnable_fc.forward(src, n, &mut lin[..n * 3 * nl]);
                for i in 0..n {
                    let a = &anchor[i * BOX_DIM..(i + 1) * BOX_DIM];
                    let size = [a[3].exp(), a[4].exp(), a[5].exp()];
                    let (sn, cs) = (a[6], a[7]);
                    for j in 0..p {
                        let local: [f32; 3] = std::array::from_fn(|k| {
                            let unit = if j < BOX_FIXED_POINTS {
                                fix_scale.data[j * 3 + k]
                            } else {
                                sigmoid(lin[(i * nl + j - BOX_FIXED_POINTS) * 3 + k]) - 0.5
                            };
                            unit * size[k]
                        });
                        let o = &mut kp[(i * p + j) * 3..(i * p + j + 1) * 3];
                        o[0] = cs * local[0] - sn * local[1] + a[0];
                        o[1] = sn * local[0] + cs * local[1] + a[1];
                        o[2] = local[2] + a[2];
                    }
                }
            }
            Self::Polyline { learnable_fc, s } => {
                let per = FIX_HEIGHTS.len() * MAP_LEARNABLE;
                let out = s * per * 2;
                grow(lin, n * out);
                learnable_fc.forward(src, n, &mut lin[..n * out]);
                for i in 0..n {
                    for si in 0..*s {
                        let (ax, ay) = (anchor[i * 2 * s + 2 * si], anchor[i * 2 * s + 2 * si + 1]);
                        for (hi, h) in FIX_HEIGHTS.iter().enumerate() {
                            for li in 0..MAP_LEARNABLE {
                                let j = (si * FIX_HEIGHTS.len() + hi) * MAP_LEARNABLE + li;
                                let off = &lin[(i * s * per + j) * 2..(i * s * per + j) * 2 + 2];
                                let o = &mut kp[(i * s * per + j) * 3..(i * s * per + j + 1) * 3];
                                o[0] = off[0] + ax;
                                o[1] = off[1] + ay;
                                o[2] = GROUND_HEIGHT + h;
                            }
                        }
                    }
                }
            }
        }
    }
}
