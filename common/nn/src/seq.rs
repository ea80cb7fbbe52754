//! `Seq`: mmcv-numbered sequential MLPs (`linear_relu_ln`, trailing Linear, `Scale`).
//!
//! Every module — including parameter-free ReLUs — takes the next index, exactly as in the
//! PyTorch `nn.Sequential`, so keys line up with checkpoints (spec appendix A):
//! `lrl(256,2,2) + Linear(11) + Scale` gives Linear `0,2,5,7`, LN `4,9`, Linear `10`,
//! `11.scale`.

use crate::activation::{Activation, relu_inplace};
use crate::linear::Linear;
use crate::norm::LayerNorm;
use crate::parallel;
use crate::weights::{Init, Tensor, Vb};

/// One step of a [`Seq`].
#[derive(Clone, Debug)]
pub enum Layer {
    /// Fully connected layer.
    Linear(Linear),
    /// In-place ReLU.
    Relu,
    /// LayerNorm over the current width.
    LayerNorm(LayerNorm),
    /// Elementwise multiply by a learned vector (mmcv `Scale`, key `{idx}.scale`).
    Scale(Tensor),
}

/// A sequential stack of [`Layer`]s over row-major `[n, dim]` activations.
#[derive(Clone, Debug)]
pub struct Seq {
    layers: Vec<Layer>,
    in_dim: usize,
    out_dim: usize,
    max_dim: usize,
}

/// Reusable ping-pong buffers for [`Seq::forward`]; grown on demand, never shrunk, so repeated
/// calls with the same sizes allocate nothing.
#[derive(Clone, Debug, Default)]
pub struct SeqScratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

/// Grows `v` to at least `n` values (the only allocation point in steady state: none).
pub(crate) fn ensure(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    if v.len() < n {
        v.resize(n, 0.0);
    }
    &mut v[..n]
}

/// [`ensure`], but the slice starts on a 64-byte (cache line) boundary: the packed kernels'
/// 64-byte loads and AMX tile rows then never straddle two lines (the allocator only
/// promises 16 bytes). Grows `v` by up to 15 floats for that.
pub(crate) fn ensure_aligned(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    const LINE: usize = 64;
    if v.len() < n + LINE / 4 {
        v.resize(n + LINE / 4, 0.0);
    }
    let off = v.as_ptr().align_offset(LINE).min(LINE / 4 - 1);
    &mut v[off..off + n]
}

/// Builds a [`Seq`] from a vb, numbering modules `0, 1, 2, …` as PyTorch does.
#[derive(Debug)]
pub struct SeqBuilder {
    vb: Vb,
    idx: usize,
    dim: usize,
    in_dim: usize,
    layers: Vec<Layer>,
}

impl SeqBuilder {
    /// Current index (the next module's key).
    pub fn next_index(&self) -> usize {
        self.idx
    }

    /// Current width.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Appends `Linear(dim → out)` (with bias) at the next index.
    pub fn linear(mut self, out: usize) -> Self {
        self.layers.push(Layer::Linear(Linear::load(
            &self.vb.pp(self.idx),
            self.dim,
            out,
            true,
        )));
        self.dim = out;
        self.idx += 1;
        self
    }

    /// Appends `Linear(dim → out)` (with bias) whose generator init is torch's default scaled
    /// by `gain`: weight and bias `U(±gain/√dim)`. For a regression output that a trained model
    /// keeps small (a refinement residual): with torch's default a random network moves its
    /// refined quantity by a large step per layer and the refinement loop turns fp32 rounding
    /// into chaos (`docs/parity-and-benchmarks.md` §2). A loaded checkpoint is unaffected.
    pub fn linear_damped(mut self, out: usize, gain: f32) -> Self {
        let vb = self.vb.pp(self.idx);
        let bound = gain / (self.dim as f32).sqrt();
        let w = vb.get(&[out, self.dim], "weight", Init::Uniform { bound });
        let b = vb.get(&[out], "bias", Init::Uniform { bound });
        self.layers.push(Layer::Linear(Linear::new(w, Some(b))));
        self.dim = out;
        self.idx += 1;
        self
    }

    /// Appends a bias-free `Linear(dim → out)`.
    pub fn linear_no_bias(mut self, out: usize) -> Self {
        self.layers.push(Layer::Linear(Linear::load(
            &self.vb.pp(self.idx),
            self.dim,
            out,
            false,
        )));
        self.dim = out;
        self.idx += 1;
        self
    }

    /// Appends a ReLU (takes an index, no parameters).
    pub fn relu(mut self) -> Self {
        self.layers.push(Layer::Relu);
        self.idx += 1;
        self
    }

    /// Appends `LayerNorm(dim)` at the next index.
    pub fn layer_norm(mut self) -> Self {
        self.layers.push(Layer::LayerNorm(LayerNorm::load(
            &self.vb.pp(self.idx),
            self.dim,
        )));
        self.idx += 1;
        self
    }

    /// Appends mmcv `Scale` (`{idx}.scale [dim]`, generator init 1.0).
    pub fn scale(mut self) -> Self {
        let t = self
            .vb
            .pp(self.idx)
            .get(&[self.dim], "scale", Init::Constant(1.0));
        self.layers.push(Layer::Scale(t));
        self.idx += 1;
        self
    }

    /// Appends `linear_relu_ln(c, in_loops, out_loops)`: `out_loops × [(Linear, ReLU) ×
    /// in_loops, LN(c)]`; the first Linear maps the current width to `c`.
    pub fn linear_relu_ln(mut self, c: usize, in_loops: usize, out_loops: usize) -> Self {
        for _ in 0..out_loops {
            for _ in 0..in_loops {
                self = self.linear(c).relu();
            }
            self = self.layer_norm();
        }
        self
    }

    /// Skips `n` indices (e.g. a Dropout or Identity the checkpoint numbers but has no keys).
    pub fn skip(mut self, n: usize) -> Self {
        self.idx += n;
        self
    }

    /// Finishes the stack.
    pub fn build(self) -> Seq {
        Seq::new(self.layers, self.in_dim)
    }
}

impl Seq {
    /// From layers in hand; `in_dim` is the input width.
    ///
    /// # Panics
    /// If a layer's width does not match the running width.
    pub fn new(layers: Vec<Layer>, in_dim: usize) -> Self {
        let mut dim = in_dim;
        let mut max_dim = in_dim;
        for l in &layers {
            match l {
                Layer::Linear(lin) => {
                    assert_eq!(
                        lin.in_dim(),
                        dim,
                        "Seq: Linear input {} != {dim}",
                        lin.in_dim()
                    );
                    dim = lin.out_dim();
                }
                Layer::LayerNorm(ln) => assert_eq!(ln.dim(), dim, "Seq: LayerNorm width mismatch"),
                Layer::Scale(s) => assert_eq!(s.shape, [dim], "Seq: Scale width mismatch"),
                Layer::Relu => {}
            }
            max_dim = max_dim.max(dim);
        }
        Self {
            layers,
            in_dim,
            out_dim: dim,
            max_dim,
        }
    }

    /// Starts a builder at `vb` with input width `in_dim`.
    pub fn builder(vb: &Vb, in_dim: usize) -> SeqBuilder {
        SeqBuilder {
            vb: vb.clone(),
            idx: 0,
            dim: in_dim,
            in_dim,
            layers: Vec::new(),
        }
    }

    /// `linear_relu_ln(c, in_loops, out_loops)` with input width `in_dim` (mmdet `blocks.py`).
    pub fn lrl(vb: &Vb, c: usize, in_loops: usize, out_loops: usize, in_dim: usize) -> Self {
        Self::builder(vb, in_dim)
            .linear_relu_ln(c, in_loops, out_loops)
            .build()
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// The layers.
    pub fn layers(&self) -> &[Layer] {
        &self.layers
    }

    /// `out[n, out_dim] = seq(x[n, in_dim])`. Allocates only if `scratch` is smaller than
    /// `n × max width` (first call); steady state allocates nothing.
    ///
    /// # Panics
    /// If `x` or `out` is shorter than `n` rows.
    pub fn forward(&self, x: &[f32], n: usize, out: &mut [f32], scratch: &mut SeqScratch) {
        assert!(
            x.len() >= n * self.in_dim,
            "Seq: input shorter than {n}x{}",
            self.in_dim
        );
        assert!(
            out.len() >= n * self.out_dim,
            "Seq: output shorter than {n}x{}",
            self.out_dim
        );
        let cap = n * self.max_dim;
        ensure(&mut scratch.a, cap);
        ensure(&mut scratch.b, cap);
        let (w, o, i) = (self.max_dim, self.out_dim, self.in_dim);
        let bufs = [(&mut scratch.a[..], w), (&mut scratch.b[..], w), (out, o)];
        // Rows are independent: each pool thread runs the whole stack on its own rows.
        parallel::for_each_row_block_mut(
            n,
            parallel::MIN_BLOCK_ROWS,
            bufs,
            &|r0, r1, [a, b, out]| self.rows(&x[r0 * i..r1 * i], r1 - r0, out, a, b),
        );
    }

    /// [`Seq::forward`] on `n` rows with scratch `a`, `b` of `n × max width` each, on this
    /// thread's share of the pool.
    fn rows(&self, x: &[f32], n: usize, out: &mut [f32], a: &mut [f32], b: &mut [f32]) {
        let (mut cur, mut nxt) = (a, b);
        // The values live in `x` until the first in-place layer or Linear has moved them to
        // `cur`; a Linear followed by a ReLU runs as one product with the ReLU in its epilogue,
        // and a final Linear writes straight into `out`.
        let mut in_x = true;
        let mut dim = self.in_dim;
        let mut i = 0;
        while i < self.layers.len() {
            match &self.layers[i] {
                Layer::Linear(lin) => {
                    let relu = matches!(self.layers.get(i + 1), Some(Layer::Relu));
                    let act = if relu {
                        Activation::Relu
                    } else {
                        Activation::Identity
                    };
                    i += 1 + usize::from(relu);
                    let src = if in_x { &x[..n * dim] } else { &cur[..n * dim] };
                    dim = lin.out_dim();
                    if i == self.layers.len() {
                        lin.forward_act(src, n, &mut out[..n * dim], act);
                        return;
                    }
                    lin.forward_act(src, n, &mut nxt[..n * dim], act);
                    std::mem::swap(&mut cur, &mut nxt);
                    in_x = false;
                    continue;
                }
                _ if in_x => {
                    cur[..n * dim].copy_from_slice(&x[..n * dim]);
                    in_x = false;
                    continue;
                }
                Layer::Relu => relu_inplace(&mut cur[..n * dim]),
                Layer::LayerNorm(ln) => ln.forward_inplace(&mut cur[..n * dim], n),
                Layer::Scale(s) => {
                    for row in cur[..n * dim].chunks_exact_mut(dim) {
                        row.iter_mut().zip(s.data.iter()).for_each(|(v, s)| *v *= s);
                    }
                }
            }
            i += 1;
        }
        let src = if in_x { &x[..n * dim] } else { &cur[..n * dim] };
        out[..n * dim].copy_from_slice(src);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{assert_close, randn};
    use crate::weights::WeightSource;

    fn reference(seq: &Seq, x: &[f32], n: usize) -> Vec<f32> {
        let mut cur = x.to_vec();
        for l in seq.layers() {
            match l {
                Layer::Linear(lin) => {
                    let mut o = vec![0.0; n * lin.out_dim()];
                    lin.forward_reference(&cur, n, &mut o);
                    cur = o;
                }
                Layer::Relu => cur.iter_mut().for_each(|v| *v = v.max(0.0)),
                Layer::LayerNorm(ln) => {
                    let mut o = vec![0.0; cur.len()];
                    ln.forward_reference(&cur, n, &mut o);
                    cur = o;
                }
                Layer::Scale(s) => {
                    let d = s.numel();
                    cur.iter_mut()
                        .enumerate()
                        .for_each(|(i, v)| *v *= s.data[i % d]);
                }
            }
        }
        cur
    }

    #[test]
    fn refine_head_key_numbering() {
        let src = WeightSource::generator(3);
        let seq = Seq::builder(&src.root().pp("layers"), 256)
            .linear_relu_ln(256, 2, 2)
            .linear(11)
            .scale()
            .build();
        let mut names: Vec<String> = src.resolved_tensors().into_iter().map(|t| t.0).collect();
        names.sort();
        let mut want: Vec<String> = ["0", "2", "5", "7", "4", "9", "10"]
            .iter()
            .flat_map(|i| [format!("layers.{i}.weight"), format!("layers.{i}.bias")])
            .chain(["layers.11.scale".to_string()])
            .collect();
        want.sort();
        assert_eq!(names, want);
        assert_eq!(seq.out_dim(), 11);

        let x = randn(4 * 256, 2);
        let mut out = vec![0.0; 4 * 11];
        let mut sc = SeqScratch::default();
        seq.forward(&x, 4, &mut out, &mut sc);
        assert_close(&out, &reference(&seq, &x, 4), 1e-4);
    }

    #[test]
    fn lrl_1_2_numbering() {
        let src = WeightSource::generator(3);
        let seq = Seq::lrl(&src.root(), 32, 1, 2, 12);
        let names: Vec<String> = src.resolved_tensors().into_iter().map(|t| t.0).collect();
        assert!(names.contains(&"0.weight".to_string()) && names.contains(&"5.bias".to_string()));
        assert!(names.contains(&"3.weight".to_string()) && names.contains(&"2.weight".to_string()));
        let first = src
            .resolved_tensors()
            .into_iter()
            .find(|t| t.0 == "0.weight")
            .unwrap();
        assert_eq!(first.1, vec![32, 12]);
        let x = randn(3 * 12, 4);
        let mut out = vec![0.0; 3 * 32];
        seq.forward(&x, 3, &mut out, &mut SeqScratch::default());
        assert_close(&out, &reference(&seq, &x, 3), 1e-4);
    }

    #[test]
    fn fused_relu_and_direct_output_match_the_reference() {
        // Large enough for the pool: the fused ReLU runs in every task's epilogue. Ends on a
        // Linear (written straight into `out`), on a fused Linear + ReLU, and starts on a ReLU
        // (the input copied first).
        let src = WeightSource::generator(8);
        let vb = src.root();
        let seqs = [
            Seq::builder(&vb.pp("a"), 256)
                .linear_relu_ln(256, 2, 1)
                .linear(64)
                .build(),
            Seq::builder(&vb.pp("b"), 256).linear(128).relu().build(),
            Seq::builder(&vb.pp("c"), 256)
                .relu()
                .linear(32)
                .scale()
                .build(),
        ];
        let n = 600;
        let x = randn(n * 256, 9);
        let mut sc = SeqScratch::default();
        for seq in &seqs {
            let mut out = vec![f32::NAN; n * seq.out_dim()];
            seq.forward(&x, n, &mut out, &mut sc);
            assert_close(&out, &reference(seq, &x, n), 1e-4);
        }
    }
}
