//! The plan refinement: official `MaplikePlanQueryDecoder` with `mutil_head=True`
//! (`models/longitudinal_planning/decoder.py`, with `ConvParallelMLP`).
//!
//! Per mode `m` the four granularity queries are averaged: `f̄ = mean_g f[4m+g]`,
//! `ē = mean_g e[4m+g]`. Then
//! - `Δ = conv2(ReLU(conv1(f̄ + ē)))` (1×1 convolutions = linears; `conv2` has `4·2S` outputs,
//!   granularity-major), `prediction[4m+g] = Δ[g] + anchor[4m+g]`;
//! - mode logit `cls_layers(f̄)` (`lrl(C,1,2)` + Linear(C,1));
//! - ego status `plan_status_branch(f̄)` (Linear, ReLU, Linear, ReLU, Linear(C,10)): computed at
//!   every layer as the official does, unused by the official inference.
//!
//! Keys under `layers.{k}`: `layers.conv1.{weight [C,C,1], bias}`, `layers.conv2.{weight
//! [8S,C,1], bias}`, `cls_layers.{0,2,3,5,6}`, `plan_status_branch.{0,2,4}`.

use aligndrive_nn::{Init, Linear, Seq, SeqScratch, Tensor, Vb, relu_inplace};

use super::grow;

/// Ego-status values per mode (`plan_status_branch` output).
pub const EGO_STATUS_DIM: usize = 10;

/// Work buffers of [`PlanRefine::forward`].
#[derive(Debug, Default)]
pub(crate) struct RefineScratch {
    x: Vec<f32>,
    h: Vec<f32>,
    delta: Vec<f32>,
    seq: SeqScratch,
}

/// One layer's `refine` op.
#[derive(Debug)]
pub(crate) struct PlanRefine {
    conv1: Linear,
    conv2: Linear,
    cls: Seq,
    status: Seq,
    c: usize,
    anchor_dim: usize,
}

/// A `Conv1d(in, out, kernel_size=1)` as the Linear it is (`weight [out, in, 1]`).
fn conv1x1(vb: &Vb, in_dim: usize, out_dim: usize) -> Linear {
    let w = vb.get(&[out_dim, in_dim, 1], "weight", Init::linear(in_dim));
    let b = vb.get(&[out_dim], "bias", Init::linear(in_dim));
    let w2 = Tensor {
        shape: vec![out_dim, in_dim],
        data: w.data,
    };
    Linear::new(w2, Some(b))
}

impl PlanRefine {
    /// Loads the keys in the module docs under `vb` (`…layers.{k}`).
    pub(crate) fn load(vb: &Vb, c: usize, anchor_dim: usize) -> Self {
        let cls = Seq::builder(&vb.pp("cls_layers"), c)
            .linear_relu_ln(c, 1, 2)
            .linear(1)
            .build();
        let status = Seq::builder(&vb.pp("plan_status_branch"), c)
            .linear(c)
            .relu()
            .linear(c)
            .relu()
            .linear(EGO_STATUS_DIM)
            .build();
        Self {
            conv1: conv1x1(&vb.pp("layers").pp("conv1"), c, c),
            conv2: conv1x1(&vb.pp("layers").pp("conv2"), c, 4 * anchor_dim),
            cls,
            status,
            c,
            anchor_dim,
        }
    }

    /// For `modes` modes: `prediction[4M, 2S]`, `cls[M]`, `status[M, 10]` and the mode means
    /// `fbar[M, C]` from `f`, `e` (`[4M, C]`) and `anchor [4M, 2S]`. Allocates only while `s`
    /// grows.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        &self,
        modes: usize,
        f: &[f32],
        e: &[f32],
        anchor: &[f32],
        prediction: &mut [f32],
        cls: &mut [f32],
        status: &mut [f32],
        fbar: &mut [f32],
        s: &mut RefineScratch,
    ) {
        let (c, a) = (self.c, self.anchor_dim);
        grow(&mut s.x, modes * c);
        for m in 0..modes {
            for k in 0..c {
                let (mut sf, mut se) = (0.0f32, 0.0f32);
                for g in 0..4 {
                    sf += f[(4 * m + g) * c + k];
                    se += e[(4 * m + g) * c + k];
                }
                let (mf, me) = (sf / 4.0, se / 4.0);
                fbar[m * c + k] = mf;
                s.x[m * c + k] = mf + me;
            }
        }
        grow(&mut s.h, modes * c);
        self.conv1
            .forward(&s.x[..modes * c], modes, &mut s.h[..modes * c]);
        relu_inplace(&mut s.h[..modes * c]);
        grow(&mut s.delta, modes * 4 * a);
        self.conv2
            .forward(&s.h[..modes * c], modes, &mut s.delta[..modes * 4 * a]);
        for (i, p) in prediction[..modes * 4 * a].iter_mut().enumerate() {
            *p = s.delta[i] + anchor[i];
        }
        self.cls
            .forward(&fbar[..modes * c], modes, &mut cls[..modes], &mut s.seq);
        self.status.forward(
            &fbar[..modes * c],
            modes,
            &mut status[..modes * EGO_STATUS_DIM],
            &mut s.seq,
        );
    }
}
