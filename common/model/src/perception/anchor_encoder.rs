//! Anchor encoders (spec §4).
//!
//! - [`BoxEncoder`] — SparseBox3DEncoder, decoupled `cat` form: `pos_fc(X,Y,Z)`,
//!   `size_fc(W,L,H)`, `yaw_fc(SIN,COS)`, `vel_fc(VX,VY,VZ)`, each `lrl(d,1,4)` (keys
//!   `{branch}.{0,3,6,9}` Linear, `{2,5,8,11}` LN), widths `[C/2, C/8, C/8, C/4]`, concatenated.
//! - [`PolylineEncoder`] — SparsePoint3DEncoder: `pos_fc = lrl(C,1,2)` on the flat raw-metre
//!   polyline.

use aligndrive_nn::{Seq, SeqScratch, Vb};

use super::BOX_DIM;

/// Reusable buffers of the encoders.
#[derive(Debug, Default)]
pub(crate) struct EncScratch {
    input: Vec<f32>,
    branch: Vec<f32>,
    seq: SeqScratch,
}

/// SparseBox3DEncoder (decoupled, `mode = cat`, no output_fc).
#[derive(Debug)]
pub(crate) struct BoxEncoder {
    /// (branch, first state column, input width).
    branches: Vec<(Seq, usize, usize)>,
    c: usize,
}

impl BoxEncoder {
    pub(crate) fn load(vb: &Vb, c: usize) -> Self {
        let dims = [c / 2, c / 8, c / 8, c / 4];
        let spec = [
            ("pos_fc", 0, 3),
            ("size_fc", 3, 3),
            ("yaw_fc", 6, 2),
            ("vel_fc", 8, 3),
        ];
        let branches = spec
            .iter()
            .zip(dims)
            .map(|(&(name, col, w), d)| (Seq::lrl(&vb.pp(name), d, 1, 4, w), col, w))
            .collect();
        Self { branches, c }
    }

    /// `out[n, C] = encode(anchor[n, 11])`. Allocates only while `s` grows.
    pub(crate) fn forward(&self, anchor: &[f32], n: usize, out: &mut [f32], s: &mut EncScratch) {
        let c = self.c;
        let mut col_out = 0;
        for (seq, col, w) in &self.branches {
            let d = seq.out_dim();
            grow(&mut s.input, n * w);
            grow(&mut s.branch, n * d);
            for i in 0..n {
                s.input[i * w..(i + 1) * w]
                    .copy_from_slice(&anchor[i * BOX_DIM + col..i * BOX_DIM + col + w]);
            }
            seq.forward(&s.input[..n * w], n, &mut s.branch[..n * d], &mut s.seq);
            for i in 0..n {
                out[i * c + col_out..i * c + col_out + d]
                    .copy_from_slice(&s.branch[i * d..(i + 1) * d]);
            }
            col_out += d;
        }
    }
}

/// SparsePoint3DEncoder.
#[derive(Debug)]
pub(crate) struct PolylineEncoder {
    pos_fc: Seq,
}

impl PolylineEncoder {
    pub(crate) fn load(vb: &Vb, c: usize, n_in: usize) -> Self {
        Self {
            pos_fc: Seq::lrl(&vb.pp("pos_fc"), c, 1, 2, n_in),
        }
    }

    /// `out[n, C] = pos_fc(anchor[n, 2·points])`.
    pub(crate) fn forward(&self, anchor: &[f32], n: usize, out: &mut [f32], s: &mut EncScratch) {
        self.pos_fc.forward(anchor, n, out, &mut s.seq);
    }
}

/// Grows `v` to at least `n` values (first call only in steady state).
pub(crate) fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}
