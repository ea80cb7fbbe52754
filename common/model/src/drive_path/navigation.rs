//! Navigation conditioning: the command codebook and the target-line encoder, added to every
//! plan query at every layer (op `add_navigation`).
//!
//! Official sources: `datasets/pipelines/navigation.py Build_Navaigation.__call__`
//! (`gloalpoint_extend=True`: `tp_line` = `target_line_points` points `p_near + t·(p_far −
//! p_near)`, `t = linspace(0, 1, P)` in float64), `LongitudinalPlanningModule.obtain_queries`
//! (`cmd_codebook[argmax(gt_ego_fut_cmd)]`) and `forward_one_layer` op `add_navigation`
//! (`cmd_embedding + tp_encoder(tp_line.flatten())`, `NavigationAware(mode='sum')` adds it to
//! every query). The sum is rebuilt from the codebook row at every layer, so it never
//! accumulates across layers.

use aligndrive_nn::{Init, Seq, SeqScratch, Tensor, Vb};

/// `tp_line [P, 2]` (flat `x0, y0, x1, y1, …`) from the near and far route points, as the official
/// dataset pipeline builds it: float64 arithmetic with numpy's `linspace` steps, then f32.
pub fn target_line(tp_near: [f32; 2], tp_far: [f32; 2], points: usize, out: &mut [f32]) {
    let (x0, y0) = (f64::from(tp_near[0]), f64::from(tp_near[1]));
    let (x1, y1) = (f64::from(tp_far[0]), f64::from(tp_far[1]));
    let div = (points - 1) as f64;
    let step = 1.0 / div;
    for i in 0..points {
        // numpy.linspace: i·step, with the last sample exactly `stop`.
        let t = if i + 1 == points {
            1.0
        } else {
            i as f64 * step
        };
        out[2 * i] = (x0 + t * (x1 - x0)) as f32;
        out[2 * i + 1] = (y0 + t * (y1 - y0)) as f32;
    }
}

/// `cmd_codebook` and `tp_encoder`.
#[derive(Debug)]
pub(crate) struct Navigation {
    codebook: Tensor,
    tp_encoder: Seq,
    c: usize,
    points: usize,
}

impl Navigation {
    /// Loads `cmd_codebook.weight [commands, C]` (generator: torch's `nn.Embedding` N(0, 1)) and
    /// `tp_encoder.*` (`lrl(C,1,2)` on `2P` inputs) under the head's vb.
    pub(crate) fn load(head: &Vb, c: usize, commands: usize, points: usize) -> Self {
        Self {
            codebook: head.pp("cmd_codebook").get(
                &[commands, c],
                "weight",
                Init::Normal {
                    mean: 0.0,
                    std: 1.0,
                },
            ),
            tp_encoder: Seq::lrl(&head.pp("tp_encoder"), c, 1, 2, 2 * points),
            c,
            points,
        }
    }

    /// Codebook rows.
    pub(crate) fn commands(&self) -> usize {
        self.codebook.shape[0]
    }

    /// `out[C] = cmd_codebook[command] + tp_encoder(tp_line)`; `tp_line [2P]` already built.
    /// `command` must be `< commands()` (checked by the caller).
    pub(crate) fn embed(
        &self,
        command: usize,
        tp_line: &[f32],
        out: &mut [f32],
        s: &mut SeqScratch,
    ) {
        let c = self.c;
        self.tp_encoder
            .forward(&tp_line[..2 * self.points], 1, &mut out[..c], s);
        let row = &self.codebook.data[command * c..(command + 1) * c];
        out[..c].iter_mut().zip(row).for_each(|(o, r)| *o += r);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn target_line_runs_from_near_to_far() {
        let mut l = [0.0; 12];
        target_line([1.0, 10.0], [-4.0, 60.0], 6, &mut l);
        assert_eq!(&l[..2], &[1.0, 10.0]);
        assert_eq!(&l[10..], &[-4.0, 60.0]);
        assert!((l[6] - (1.0 - 3.0)).abs() < 1e-6 && (l[7] - 40.0).abs() < 1e-5);
    }
}
