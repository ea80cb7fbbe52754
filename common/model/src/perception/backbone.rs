//! ResNet-18/34/50 (mmdet "pytorch" style: the stride sits in conv2 of the Bottleneck), eval-mode
//! BatchNorm folded into every conv at load time. Keys under `img_backbone.`: `conv1`, `bn1`,
//! `layer{1..4}.{b}.conv{1,2,3}`, `.bn{1,2,3}`, `.downsample.{0,1}`.
//!
//! Generator init: Kaiming-normal convs; BN γ N(1, 0.1) except the **last BN of every residual
//! block**, γ N(0.2, 0.04) (a "zero-init residual"-like damping: with γ≈1 the activations of a
//! random ResNet-50 grow to ~3000 at C5; with 0.2 they stay ~5).

use aligndrive_nn::conv::BatchNorm;
use aligndrive_nn::{Conv2d, ConvScratch, Precision, Vb, WinogradTile, max_pool2d, pool_out_size};

/// One residual block (BasicBlock: 2 convs; Bottleneck: 3 convs), BN folded.
#[derive(Debug)]
struct ResBlock {
    convs: Vec<Conv2d>,
    downsample: Option<Conv2d>,
}

/// The ResNet trunk returning C2..C5.
#[derive(Debug)]
pub(crate) struct Backbone {
    stem: Conv2d,
    stages: Vec<Vec<ResBlock>>,
    out_ch: [usize; 4],
}

/// Stages from this one on (ResNet `layer3`, `layer4`) run on every camera at once; the
/// stages before it run camera by camera. The late stages' maps are small (1024 x 22 x 40 at
/// the default size) while their weights are large (`layer4` alone 60 MB, more in the Winograd
/// domain): one pass over the weights for all cameras instead of one per camera, and six
/// times the tasks for the pool on the 11 x 20 maps. The early stages' maps are large (14 MB
/// per camera per tensor at `layer1`) and stay per camera, so that they remain in cache.
pub(crate) const BATCHED_FROM: usize = 2;

/// Work buffers of the backbone; after [`Backbone::forward_camera`] for every camera and
/// [`Backbone::forward_batched`], `c[l]` holds stage `l`'s output of every camera
/// `[ncam, ch[l], hw[l].0, hw[l].1]` ([`BackboneScratch::level`] gives one camera's). Each
/// stage runs in its `c[l]` slot: the first block writes its identity (the downsample conv)
/// there, and every block adds its branch onto the identity in place.
#[derive(Debug)]
pub(crate) struct BackboneScratch {
    pooled: Vec<f32>,
    t1: Vec<f32>,
    t2: Vec<f32>,
    conv: ConvScratch,
    c: [Vec<f32>; 4],
    pub hw: [(usize, usize); 4],
    pub ch: [usize; 4],
}

/// Where a residual block's input is.
#[derive(Clone, Copy)]
enum BlockInput<'a> {
    /// A buffer of its own: the stage's input (the stem's pooled map or the stage before).
    Separate(&'a [f32]),
    /// The block's output buffer: the identity stays there and the branch is added onto it
    /// (every block after a stage's first; none of them has a downsample conv).
    InOut,
}

/// A BN whose γ is damped for the generator (the last BN of a residual block): N(0.2, 0.04).
fn damped_bn(vb: &Vb, c: usize) -> BatchNorm {
    BatchNorm::load_with_gain(vb, c, 0.2)
}

#[allow(clippy::too_many_arguments)]
fn conv_bn(
    vb: &Vb,
    i: usize,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    last: bool,
    precision: Precision,
) -> Conv2d {
    let conv = Conv2d::load(
        &vb.pp(format!("conv{i}")),
        cin,
        cout,
        k,
        stride,
        k / 2,
        false,
    );
    let bnvb = vb.pp(format!("bn{i}"));
    let bn = if last {
        damped_bn(&bnvb, cout)
    } else {
        BatchNorm::load(&bnvb, cout)
    };
    conv.fold_bn(&bn).with_precision(precision)
}

impl Backbone {
    /// Loads ResNet-`depth` (18, 34 or 50; other values are rejected by config validation and
    /// fall back to 50 here), every conv at `precision` (BN folded first, then rounded).
    /// `large_map_tile` is the Winograd tile of the 3×3 stride-1 convs of `layer1` and
    /// `layer2`, which run at 1/4 and 1/8 of the image (`model.winograd`: F(4×4) there is
    /// 1.25-1.48x faster than F(2×2) at 88 x 160 and 1.03-1.18x at 44 x 80 in `bench_conv`,
    /// for 4e-6 to 9e-6 relative error instead of ~1e-6); `layer3` and `layer4` keep F(2×2),
    /// which is faster on their maps. A conv Winograd does not take (1×1, strided, bf16)
    /// ignores it.
    pub(crate) fn load(
        vb: &Vb,
        depth: usize,
        precision: Precision,
        large_map_tile: WinogradTile,
    ) -> Self {
        let (bottleneck, blocks) = match depth {
            18 => (false, [2, 2, 2, 2]),
            34 => (false, [3, 4, 6, 3]),
            _ => (true, [3, 4, 6, 3]),
        };
        let stem = Conv2d::load_with_bn(&vb.pp("conv1"), &vb.pp("bn1"), 3, 64, 7, 2, 3, false)
            .with_precision(precision);
        let expansion = if bottleneck { 4 } else { 1 };
        let mut inplanes = 64;
        let mut stages = Vec::new();
        let mut out_ch = [0; 4];
        for (s, &nb) in blocks.iter().enumerate() {
            let planes = 64 << s;
            let mut stage = Vec::new();
            for b in 0..nb {
                let bvb = vb.pp(format!("layer{}", s + 1)).pp(b);
                let stride = if b == 0 && s > 0 { 2 } else { 1 };
                let mut convs = if bottleneck {
                    vec![
                        conv_bn(&bvb, 1, inplanes, planes, 1, 1, false, precision),
                        conv_bn(&bvb, 2, planes, planes, 3, stride, false, precision),
                        conv_bn(&bvb, 3, planes, planes * 4, 1, 1, true, precision),
                    ]
                } else {
                    vec![
                        conv_bn(&bvb, 1, inplanes, planes, 3, stride, false, precision),
                        conv_bn(&bvb, 2, planes, planes, 3, 1, true, precision),
                    ]
                };
                if s <= 1 {
                    // layer1 and layer2 run at 1/4 and 1/8 of the image (88 x 160 and 44 x 80
                    // at the default size)
                    convs = convs
                        .into_iter()
                        .map(|c| c.with_winograd_tile(large_map_tile))
                        .collect();
                }
                let downsample = (stride != 1 || inplanes != planes * expansion).then(|| {
                    let dvb = bvb.pp("downsample");
                    let conv = Conv2d::load(
                        &dvb.pp(0),
                        inplanes,
                        planes * expansion,
                        1,
                        stride,
                        0,
                        false,
                    );
                    conv.fold_bn(&BatchNorm::load(&dvb.pp(1), planes * expansion))
                        .with_precision(precision)
                });
                stage.push(ResBlock { convs, downsample });
                inplanes = planes * expansion;
            }
            out_ch[s] = inplanes;
            stages.push(stage);
        }
        Self {
            stem,
            stages,
            out_ch,
        }
    }

    /// Channels of C2..C5.
    pub(crate) fn out_channels(&self) -> [usize; 4] {
        self.out_ch
    }

    /// Camera `cam`'s image `[3, h, w]` through the stem and the stages before
    /// [`BATCHED_FROM`] → its place in `scratch.c[..BATCHED_FROM]`: each stage runs in that
    /// place and the next stage reads it there (no copy). Allocates nothing after the first
    /// call.
    pub(crate) fn forward_camera(
        &self,
        img: &[f32],
        h: usize,
        w: usize,
        cam: usize,
        s: &mut BackboneScratch,
    ) {
        let BackboneScratch {
            pooled,
            t1,
            t2,
            conv,
            c,
            hw,
            ch: chans,
        } = s;
        let (sh, sw) = self.stem.forward_fused(img, 1, h, w, t1, None, true, conv);
        let (mut ph, mut pw) = max_pool2d(t1, 64, sh, sw, 3, 2, 1, pooled);
        for (si, stage) in self.stages.iter().enumerate().take(BATCHED_FROM) {
            let n = chans[si] * hw[si].0 * hw[si].1;
            let (before, from_si) = c.split_at_mut(si);
            let x: &[f32] = match si.checked_sub(1) {
                Some(l) => {
                    let nl = chans[l] * hw[l].0 * hw[l].1;
                    &before[l][cam * nl..(cam + 1) * nl]
                }
                None => pooled,
            };
            let out = &mut from_si[0][cam * n..(cam + 1) * n];
            for (bi, blk) in stage.iter().enumerate() {
                let input = if bi == 0 {
                    BlockInput::Separate(x)
                } else {
                    BlockInput::InOut
                };
                (ph, pw, _) = blk.forward(input, 1, ph, pw, out, t1, t2, conv);
            }
            debug_assert_eq!((ph, pw), hw[si]);
        }
    }

    /// The stages from [`BATCHED_FROM`] on, for all `ncam` cameras at once, from the
    /// cameras' outputs of the stage before (left by [`Backbone::forward_camera`]), each
    /// stage in its slot of `s.c`. Allocates nothing after the first call.
    pub(crate) fn forward_batched(&self, ncam: usize, s: &mut BackboneScratch) {
        for (si, stage) in self.stages.iter().enumerate().skip(BATCHED_FROM) {
            let (mut ph, mut pw) = s.hw[si - 1];
            let (before, from_si) = s.c.split_at_mut(si);
            let x: &[f32] = &before[si - 1];
            for (bi, blk) in stage.iter().enumerate() {
                let input = if bi == 0 {
                    BlockInput::Separate(x)
                } else {
                    BlockInput::InOut
                };
                (ph, pw, _) = blk.forward(
                    input,
                    ncam,
                    ph,
                    pw,
                    &mut from_si[0],
                    &mut s.t1,
                    &mut s.t2,
                    &mut s.conv,
                );
            }
            debug_assert_eq!((ph, pw), s.hw[si]);
        }
    }
}

impl ResBlock {
    /// `out = relu(branch(x) + identity(x))` for `n` images back to back; returns `(h, w,
    /// channels)` of the output. The identity goes into `out` first (the downsample conv of
    /// `x`, or `x` itself already there for [`BlockInput::InOut`]) and the last conv adds the
    /// branch onto it in place with the ReLU fused: conv1 → t1 → [conv2 → t2] → `out`. A
    /// block without a downsample reading a separate input (ResNet-18/34's first) adds that
    /// input as the residual instead.
    ///
    /// # Panics
    /// If a block with a downsample conv is given [`BlockInput::InOut`] (no block after a
    /// stage's first has one: a construction invariant of [`Backbone::load`]).
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        input: BlockInput<'_>,
        n: usize,
        h: usize,
        w: usize,
        out: &mut [f32],
        t1: &mut [f32],
        t2: &mut [f32],
        cs: &mut ConvScratch,
    ) -> (usize, usize, usize) {
        let last = self.convs.len() - 1;
        if let (BlockInput::Separate(x), Some(d)) = (input, &self.downsample) {
            d.forward_fused(x, n, h, w, out, None, false, cs);
        }
        assert!(
            matches!(input, BlockInput::Separate(_)) || self.downsample.is_none(),
            "ResBlock: a block with a downsample conv needs a separate input"
        );
        let x: &[f32] = match input {
            BlockInput::Separate(x) => x,
            BlockInput::InOut => out,
        };
        let (oh, ow) = self.convs[0].forward_fused(x, n, h, w, t1, None, true, cs);
        let (branch, bh, bw) = if last == 2 {
            let (h2, w2) = self.convs[1].forward_fused(t1, n, oh, ow, t2, None, true, cs);
            (&*t2, h2, w2)
        } else {
            (&*t1, oh, ow)
        };
        let (ch, cw) = match (input, &self.downsample) {
            (BlockInput::Separate(x), None) => {
                self.convs[last].forward_fused(branch, n, bh, bw, out, Some(x), true, cs)
            }
            _ => self.convs[last].forward_fused_accumulate(branch, n, bh, bw, out, true, cs),
        };
        (ch, cw, self.convs[last].out_channels())
    }
}

impl BackboneScratch {
    /// Buffers for `ncam` images of `h × w`: every stage's output of every camera, and work
    /// buffers for the largest activation of any block (per camera before [`BATCHED_FROM`],
    /// all cameras from it on).
    pub(crate) fn new(bb: &Backbone, ncam: usize, h: usize, w: usize) -> Self {
        let (sh, sw) = bb.stem.out_hw(h, w);
        let mut big = 64 * sh * sw;
        let (mut ph, mut pw) = (pool_out_size(sh, 3, 2, 1), pool_out_size(sw, 3, 2, 1));
        let pooled = vec![0.0; 64 * ph * pw];
        let mut c = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
        let mut hw = [(0, 0); 4];
        for (si, stage) in bb.stages.iter().enumerate() {
            let images = if si < BATCHED_FROM { 1 } else { ncam };
            for blk in stage {
                for conv in &blk.convs {
                    let (oh, ow) = conv.out_hw(ph, pw);
                    big = big
                        .max(images * conv.out_channels() * oh * ow)
                        .max(images * conv.in_channels() * ph * pw);
                    (ph, pw) = (oh, ow);
                }
            }
            hw[si] = (ph, pw);
            c[si] = vec![0.0; ncam * bb.out_ch[si] * ph * pw];
        }
        Self {
            pooled,
            t1: vec![0.0; big],
            t2: vec![0.0; big],
            conv: ConvScratch::default(),
            c,
            hw,
            ch: bb.out_ch,
        }
    }

    /// Camera `cam`'s output of stage `l`, `[ch[l], hw[l].0, hw[l].1]`.
    pub(crate) fn level(&self, l: usize, cam: usize) -> &[f32] {
        let n = self.ch[l] * self.hw[l].0 * self.hw[l].1;
        &self.c[l][cam * n..(cam + 1) * n]
    }
}
