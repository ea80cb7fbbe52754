//! Refinement heads (spec §7, §10): boxes, polylines and agent motion.
//!
//! - `det_refine.k` (SparseBox3DRefinementModule): `layers = lrl(C,2,2) + Linear(11) + Scale`
//!   (keys `0,2,5,7` Linear, `4,9` LN, `10` Linear, `11.scale`) on `f + emb`; X..COS are
//!   residuals on the anchor, velocity `out[VX:]/dt + anchor[VX:]`; `cls_layers = lrl(C,1,2) +
//!   Linear(classes)` on `f`; `quality_layers = lrl(C,1,2) + Linear(2)` on `f + emb`.
//! - `map_refine.k` (SparsePoint3DRefinementModule): `layers(f + emb) + anchor`; `cls_layers(f)`.
//! - `motion_refine.{L−1}` (HiP-AD SparseMotionRefinementModule) at the last block only, with
//!   `motion_anchor` and `motion_anchor_encoder` (see [`Motion`]).
//!
//! Generator: the regression Linear (`layers.10`) is drawn from `U(±0.1/√C)` instead of torch's
//! `U(±1/√C)`, so that random refinements move boxes by decimetres, not metres, per block.

use aligndrive_nn::{
    Init, Layer, Linear, Seq, SeqScratch, Tensor, Vb, argmax, gen_sineembed_for_position,
};

use super::anchor_encoder::grow;
use super::{BOX_DIM, Dims, anchors};

/// `lrl(C,2,2) + Linear(out) + Scale(out)` with a damped generator init of the Linear.
fn regression_layers(vb: &Vb, c: usize, out: usize) -> Seq {
    let lvb = vb.pp("layers");
    let base = Seq::builder(&lvb, c).linear_relu_ln(c, 2, 2).build();
    let mut layers = base.layers().to_vec();
    let bound = 0.1 / (c as f32).sqrt();
    let w = lvb.pp(10).get(&[out, c], "weight", Init::Uniform { bound });
    let b = lvb.pp(10).get(&[out], "bias", Init::Uniform { bound });
    layers.push(Layer::Linear(Linear::new(w, Some(b))));
    layers.push(Layer::Scale(lvb.pp(11).get(
        &[out],
        "scale",
        Init::Constant(1.0),
    )));
    Seq::new(layers, c)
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

/// SparseBox3DRefinementModule.
#[derive(Debug)]
pub(crate) struct BoxRefine {
    layers: Seq,
    cls: Seq,
    quality: Seq,
}

impl BoxRefine {
    pub(crate) fn load(vb: &Vb, c: usize, classes: usize) -> Self {
        Self {
            layers: regression_layers(vb, c, BOX_DIM),
            cls: cls_layers(&vb.pp("cls_layers"), c, classes),
            quality: cls_layers(&vb.pp("quality_layers"), c, 2),
        }
    }

    /// Refines `anchor[n, 11]` in place; writes `cls[n, classes]` and `quality[n, 2]`.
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

/// Output views of the motion head.
pub(crate) struct MotionOut<'a> {
    /// `[Na, modes, steps, 2]`.
    pub traj: &'a mut [f32],
    /// `[Na, modes]`.
    pub cls: &'a mut [f32],
    /// `[Na, traj_steps, 2]`.
    pub traj_5hz: &'a mut [f32],
}

/// HiP-AD motion: mode queries from the class-specific motion anchor rotated into the lidar
/// frame, `cumsum` of the predicted deltas plus the box centre, then the top-1 mode resampled.
#[derive(Debug)]
pub(crate) struct Motion {
    /// `[classes, modes, steps, 2]` (agent frame, x = heading).
    anchor: Tensor,
    /// `lrl(C,1,1) + Linear(C,C)` (keys 0, 2, 3) on the sine embedding of the end point.
    encoder: Seq,
    cls_branch: Seq,
    reg_branch: Seq,
    d: Dims,
}

/// Buffers of the motion head.
#[derive(Debug, Default)]
pub(crate) struct MotionScratch {
    pos: Vec<f32>,
    sine: Vec<f32>,
    query: Vec<f32>,
    logits: Vec<f32>,
    reg: Vec<f32>,
    seq: SeqScratch,
}

impl Motion {
    /// `head` is the decoder's vb (`head.onedecoder_head`).
    pub(crate) fn load(head: &Vb, d: &Dims) -> Self {
        let c = d.c;
        let values =
            anchors::default_motion_anchors(d.det_classes, d.modes, d.steps, d.motion_interval);
        let anchor = head.get(
            &[d.det_classes, d.modes, d.steps, 2],
            "motion_anchor",
            Init::Values(values),
        );
        let encoder = Seq::builder(&head.pp("motion_anchor_encoder"), c)
            .linear_relu_ln(c, 1, 1)
            .linear(c)
            .build();
        let mvb = head.pp("motion_refine").pp(d.layers - 1);
        let cls_branch = cls_layers(&mvb.pp("motion_cls_branch"), c, 1);
        let reg_branch = Seq::builder(&mvb.pp("motion_reg_branch"), c)
            .linear(c)
            .relu()
            .linear(c)
            .relu()
            .linear(d.steps * 2)
            .build();
        Self {
            anchor,
            encoder,
            cls_branch,
            reg_branch,
            d: d.clone(),
        }
    }

    /// Runs on the final det state (`anchor`, class logits `cls`) of the last block.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        &self,
        f: &[f32],
        anchor: &[f32],
        emb: &[f32],
        cls: &[f32],
        out: MotionOut<'_>,
        s: &mut MotionScratch,
    ) {
        let d = &self.d;
        let (na, m, t, c) = (d.na, d.modes, d.steps, d.c);
        // Rotated end point of each (agent, mode) motion anchor.
        grow(&mut s.pos, na * m * 2);
        for i in 0..na {
            let a = &anchor[i * BOX_DIM..(i + 1) * BOX_DIM];
            let k = argmax(&cls[i * d.det_classes..(i + 1) * d.det_classes]).unwrap_or(0);
            let yaw = a[6].atan2(a[7]);
            let (sn, cs) = (yaw.sin(), yaw.cos());
            for mi in 0..m {
                let e =
                    &self.anchor.data[((k * m + mi) * t + t - 1) * 2..((k * m + mi) * t + t) * 2];
                s.pos[(i * m + mi) * 2] = e[0] * cs - e[1] * sn;
                s.pos[(i * m + mi) * 2 + 1] = e[0] * sn + e[1] * cs;
            }
        }
        let rows = na * m;
        grow(&mut s.sine, rows * c);
        gen_sineembed_for_position(&s.pos[..rows * 2], rows, 2, c, &mut s.sine[..rows * c]);
        grow(&mut s.query, rows * c);
        self.encoder.forward(
            &s.sine[..rows * c],
            rows,
            &mut s.query[..rows * c],
            &mut s.seq,
        );
        for i in 0..na {
            for mi in 0..m {
                let q = &mut s.query[(i * m + mi) * c..(i * m + mi + 1) * c];
                for (k, v) in q.iter_mut().enumerate() {
                    *v += f[i * c + k] + emb[i * c + k];
                }
            }
        }
        grow(&mut s.logits, rows);
        self.cls_branch.forward(
            &s.query[..rows * c],
            rows,
            &mut s.logits[..rows],
            &mut s.seq,
        );
        out.cls[..rows].copy_from_slice(&s.logits[..rows]);
        grow(&mut s.reg, rows * t * 2);
        self.reg_branch.forward(
            &s.query[..rows * c],
            rows,
            &mut s.reg[..rows * t * 2],
            &mut s.seq,
        );
        for i in 0..na {
            let (cx, cy) = (anchor[i * BOX_DIM], anchor[i * BOX_DIM + 1]);
            for mi in 0..m {
                let base = (i * m + mi) * t * 2;
                let (mut x, mut y) = (0.0f32, 0.0f32);
                for k in 0..t {
                    x += s.reg[base + 2 * k];
                    y += s.reg[base + 2 * k + 1];
                    out.traj[base + 2 * k] = x + cx;
                    out.traj[base + 2 * k + 1] = y + cy;
                }
            }
            // Top-1 mode, t=0 at the box centre, linearly resampled onto traj_dt steps.
            let best = argmax(&s.logits[i * m..(i + 1) * m]).unwrap_or(0);
            let tr = &out.traj[(i * m + best) * t * 2..(i * m + best + 1) * t * 2];
            let pt = |j: usize| {
                if j == 0 {
                    (cx, cy)
                } else {
                    (tr[2 * (j - 1)], tr[2 * (j - 1) + 1])
                }
            };
            for j in 0..d.traj_steps {
                let (i0, frac) = interp_coeff(j, d.traj_dt, d.motion_interval, t);
                let (a, b) = (pt(i0), pt(i0 + 1));
                let o = (i * d.traj_steps + j) * 2;
                out.traj_5hz[o] = a.0 * (1.0 - frac) + b.0 * frac;
                out.traj_5hz[o + 1] = a.1 * (1.0 - frac) + b.1 * frac;
            }
        }
    }
}

/// Segment and fraction of output step `j` on the `interval` grid (f64 maths; clamps at the end).
pub(crate) fn interp_coeff(j: usize, dt: f32, interval: f32, steps: usize) -> (usize, f32) {
    let s = (j as f64 * f64::from(dt) / f64::from(interval)).clamp(0.0, steps as f64);
    let i0 = (s.floor() as usize).min(steps - 1);
    (i0, (s - i0 as f64) as f32)
}

#[cfg(test)]
mod tests {
    use super::interp_coeff;

    #[test]
    fn interp_grid() {
        assert_eq!(interp_coeff(0, 0.2, 0.5, 6), (0, 0.0));
        let (i, f) = interp_coeff(3, 0.2, 0.5, 6);
        assert_eq!(i, 1);
        assert!((f - 0.2).abs() < 1e-6);
        let (i, f) = interp_coeff(15, 0.2, 0.5, 6);
        assert_eq!(i, 5);
        assert!((f - 1.0).abs() < 1e-6);
        // Beyond the horizon: clamped to the last point.
        let (i, f) = interp_coeff(40, 0.2, 0.5, 6);
        assert_eq!((i, f), (5, 1.0));
    }
}
