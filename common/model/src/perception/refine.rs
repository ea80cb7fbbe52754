//! Refinement ops of the det and map heads.
//!
//! - det (`models/detection3d/detection3d_blocks.py SparseBox3DRefinementModule.forward`,
//!   `refine_yaw=True, with_quality_estimation=True, with_traj=True`): `layers = lrl(C,2,2) +
//!   Linear(11) + Scale` (keys `0,2,5,7` Linear, `4,9` LN, `10` Linear, `11.scale`) on `f + emb`;
//!   X..COS are residuals on the anchor, velocity `out[VX:]/dt + anchor[VX:]`; `cls_layers =
//!   lrl(C,1,2) + Linear(classes)` on `f`; `quality_layers = lrl(C,1,2) + Linear(2)` on
//!   `f + emb`; `traj_layers = lrl(C,2,2) + Linear(12)` on `f` (no Scale), read as 6 per-step
//!   (dx, dy) at 2 Hz, every layer.
//! - map (`models/map/map_blocks.py SparsePoint3DRefinementModule.forward`): `layers(f + emb) +
//!   anchor`; `cls_layers(f)`.
//!
//! Generator: the regression Linear (`layers.10`) is drawn from `U(±0.1/√C)` instead of torch's
//! `U(±1/√C)`, so that random refinements move boxes by decimetres, not metres, per block.

use aligndrive_config::model::DET_TRAJ_STEPS;
use aligndrive_nn::{Seq, SeqScratch, Vb};

use super::BOX_DIM;
use super::anchor_encoder::grow;

/// Generator gain of the regression Linear (`layers.10`): `U(±0.1/√C)` (module docs).
const REGRESSION_GAIN: f32 = 0.1;

/// `lrl(C,2,2) + Linear(out) + Scale(out)` with a damped generator init of the Linear.
fn regression_layers(vb: &Vb, c: usize, out: usize) -> Seq {
    Seq::builder(&vb.pp("layers"), c)
        .linear_relu_ln(c, 2, 2)
        .linear_damped(out, REGRESSION_GAIN)
        .scale()
        .build()
}

fn cls_layers(vb: &Vb, c: usize, out: usize) -> Seq {
    Seq::builder(vb, c)
        .linear_relu_ln(c, 1, 2)
        .linear(out)
        .build()
}

/// Buffers shared by the refinement heads.
#[derive(Debug, Default)]
pub(crate) struct RefineScratch {
    feat: Vec<f32>,
    reg: Vec<f32>,
    seq: SeqScratch,
}

fn add_into(a: &[f32], b: &[f32], out: &mut Vec<f32>) {
    grow(out, a.len());
    out[..a.len()]
        .iter_mut()
        .zip(a.iter().zip(b))
        .for_each(|(o, (x, y))| *o = x + y);
}

/// SparseBox3DRefinementModule with the quality and single-mode trajectory branches.
#[derive(Debug)]
pub(crate) struct BoxRefine {
    layers: Seq,
    cls: Seq,
    quality: Seq,
    traj: Seq,
}

/// Values per agent written by [`BoxRefine::forward`]'s trajectory branch (`6 × 2`).
pub(crate) const TRAJ_VALUES: usize = 2 * DET_TRAJ_STEPS;

impl BoxRefine {
    pub(crate) fn load(vb: &Vb, c: usize, classes: usize) -> Self {
        Self {
            layers: regression_layers(vb, c, BOX_DIM),
            cls: cls_layers(&vb.pp("cls_layers"), c, classes),
            quality: cls_layers(&vb.pp("quality_layers"), c, 2),
            traj: Seq::builder(&vb.pp("traj_layers"), c)
                .linear_relu_ln(c, 2, 2)
                .linear(TRAJ_VALUES)
                .build(),
        }
    }

    /// Refines `anchor[n, 11]` in place; writes `cls[n, classes]`, `quality[n, 2]` and
    /// `traj[n, 12]` (per-step displacements).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        &self,
        f: &[f32],
        anchor: &mut [f32],
        emb: &[f32],
        n: usize,
        dt: f32,
        cls: &mut [f32],
        quality: &mut [f32],
        traj: &mut [f32],
        s: &mut RefineScratch,
    ) {
        let c = self.layers.in_dim();
        add_into(&f[..n * c], &emb[..n * c], &mut s.feat);
        grow(&mut s.reg, n * BOX_DIM);
        self.layers
            .forward(&s.feat[..n * c], n, &mut s.reg[..n * BOX_DIM], &mut s.seq);
        for (a, r) in anchor[..n * BOX_DIM]
            .chunks_exact_mut(BOX_DIM)
            .zip(s.reg.chunks_exact(BOX_DIM))
        {
            for k in 0..8 {
                a[k] += r[k];
            }
            for k in 8..BOX_DIM {
                a[k] += r[k] / dt;
            }
        }
        self.cls.forward(&f[..n * c], n, cls, &mut s.seq);
        self.quality
            .forward(&s.feat[..n * c], n, quality, &mut s.seq);
        self.traj.forward(&f[..n * c], n, traj, &mut s.seq);
    }
}

/// SparsePoint3DRefinementModule.
#[derive(Debug)]
pub(crate) struct PolylineRefine {
    layers: Seq,
    cls: Seq,
}

impl PolylineRefine {
    pub(crate) fn load(vb: &Vb, c: usize, n_out: usize, classes: usize) -> Self {
        Self {
            layers: regression_layers(vb, c, n_out),
            cls: cls_layers(&vb.pp("cls_layers"), c, classes),
        }
    }

    /// Refines `anchor[n, 2·points]` in place; writes `cls[n, classes]`.
    pub(crate) fn forward(
        &self,
        f: &[f32],
        anchor: &mut [f32],
        emb: &[f32],
        n: usize,
        cls: &mut [f32],
        s: &mut RefineScratch,
    ) {
        let c = self.layers.in_dim();
        let d = self.layers.out_dim();
        add_into(&f[..n * c], &emb[..n * c], &mut s.feat);
        grow(&mut s.reg, n * d);
        self.layers
            .forward(&s.feat[..n * c], n, &mut s.reg[..n * d], &mut s.seq);
        anchor[..n * d]
            .iter_mut()
            .zip(&s.reg[..n * d])
            .for_each(|(a, r)| *a += r);
        self.cls.forward(&f[..n * c], n, cls, &mut s.seq);
    }
}
