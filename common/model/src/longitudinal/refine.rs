//! The refine op of the longitudinal head (official `longitudinal_planning/decoder.py
//! SpeedAwarePlanQueryDecoder.forward`, `mutil_head=False`, `prediction_mode='distance'`,
//! `offset_learn=True`, `mutil_step_query=16`).
//!
//! Per query set `q` with step features `f [16, E]` and anchor embedding `e [E]`:
//! `r_t = regress_layers(f_t + e)` (one value per step; keys `regress_layers.{0,2,5,7}` Linear,
//! `{4,9}` LN, `10` Linear E→1, `11.scale`), `score_q = mean_t score_layer(f_t)` (keys
//! `score_layer.{0,3}` Linear, `{2,5}` LN, `6` Linear E→1); step 0 is dropped and the anchor's
//! per-step length added: `predicted_distance[t−1] = r_t + ‖anchor_{t−1}‖`; the distances are
//! placed on the query's drive path ([`PathGeometry::project_distances`]) as the new per-step
//! anchor.

use aligndrive_nn::{Seq, SeqScratch, Vb};

/// Generator gain of the distance-residual Linear (`regress_layers.10`): `U(±0.1/√E)` instead
/// of torch's `U(±1/√E)`, as the perception refines do. With torch's default a random head
/// moves each step by up to a metre per layer, and the refine → projection → anchor encoder loop
/// amplifies fp32 rounding about 3× per layer (torch-f32 alone lands 3.6e-4 from float64 at
/// default); damped, the residuals are decimetres, as a trained refine on the speed anchors
/// emits (`docs/parity-and-benchmarks.md` §2). A loaded checkpoint is unaffected.
const REGRESSION_GAIN: f32 = 0.1;

/// `regress_layers` and `score_layer` of one refine op.
#[derive(Clone, Debug)]
pub struct SpeedAwareRefine {
    regress: Seq,
    score: Seq,
}

impl SpeedAwareRefine {
    /// Loads `regress_layers.*` and `score_layer.*` relative to `vb` (`…layers.{i}`).
    pub fn load(vb: &Vb, e: usize) -> Self {
        Self {
            regress: Seq::builder(&vb.pp("regress_layers"), e)
                .linear_relu_ln(e, 2, 2)
                .linear_damped(1, REGRESSION_GAIN)
                .scale()
                .build(),
            score: Seq::builder(&vb.pp("score_layer"), e)
                .linear_relu_ln(e, 1, 2)
                .linear(1)
                .build(),
        }
    }

    /// `reg_out[n] = regress_layers(reg_in[n, E])`, `score_out[n] = score_layer(feat[n, E])`.
    pub fn heads(
        &self,
        reg_in: &[f32],
        feat: &[f32],
        n: usize,
        reg_out: &mut [f32],
        score_out: &mut [f32],
        s: &mut SeqScratch,
    ) {
        self.regress.forward(reg_in, n, reg_out, s);
        self.score.forward(feat, n, score_out, s);
    }
}
