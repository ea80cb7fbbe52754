//! `Conv2d` (groups = 1) with BatchNorm folding at load time.
//!
//! On x86-64 CPUs with AVX-512F, or AVX2 + FMA ([`crate::conv_gemm_avx2`]), convolutions run as
//! a packed GEMM with the bias, residual add and ReLU fused into the store
//! ([`crate::conv_gemm`], see [`Conv2d::forward_fused`]); elsewhere
//! (and in [`Conv2d::forward_portable`]) as im2col + the crate's GEMM ([`crate::matmul`]: faer
//! on x86_64, [`crate::gemm_portable`] elsewhere). [`Conv2d::forward_reference`]
//! is the direct-loop twin both are tested against.
//!
//! Layout: input `[C_in, H, W]`, output `[C_out, H_out, W_out]` (CHW, one image per call);
//! weight `[C_out, C_in, kh, kw]` (torch). `H_out = (H + 2p - kh)/s + 1` (floor).

use crate::conv_amx3x3::{self, Packed3x3};
use crate::conv_bf16::{self, PackedBf16};
use crate::conv_gemm::{self, Geom, Packed, Residual};
use crate::matmul::{matmul_atwt, matmul_nn};
use crate::norm::NORM_EPS;
use crate::parallel;
use crate::precision::{Bf16Kernel, Precision, bf16_kernel, round_bf16};
use crate::seq::{ensure, ensure_aligned};
use crate::weights::{Init, Tensor, Vb};
use crate::winograd::{self, WinogradTile, WinogradWeights};

/// A 2-D convolution with square stride/padding, optional bias (BN folded in when loaded with
/// [`Conv2d::load_with_bn`]).
#[derive(Clone, Debug)]
pub struct Conv2d {
    /// `[out, in·kh·kw]` row-major.
    weight: Vec<f32>,
    bias: Option<Vec<f32>>,
    in_ch: usize,
    out_ch: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    padding: usize,
    /// Weights packed for the AVX-512 kernel (None where it is not available).
    packed: Option<Packed>,
    /// Winograd-domain weights of a 3×3/s1/p1 conv for the AVX-512 kernel (None otherwise or
    /// when switched off with [`Conv2d::with_winograd`]).
    winograd: Option<WinogradWeights>,
    /// Whether [`Conv2d::with_winograd`] allows the Winograd path (default on).
    winograd_on: bool,
    /// The Winograd tile ([`Conv2d::with_winograd_tile`], default F(2×2)).
    winograd_tile: WinogradTile,
    /// The bf16 kernel when [`Conv2d::with_precision`] switched this conv to bf16 (then
    /// `weight` holds the bf16-rounded weights); None for fp32.
    bf16: Option<Bf16Kernel>,
    /// bf16-pair weights for the AVX512-BF16 kernel (bf16 mode on such a CPU only).
    packed_bf16: Option<PackedBf16>,
    /// A 3×3/s1/p1 conv's weights for the implicit-GEMM AMX kernel (bf16 mode on AMX, input
    /// channels a multiple of 32).
    packed_3x3: Option<Packed3x3>,
}

/// Reusable im2col / packing buffers for [`Conv2d::forward`] (grown on demand, never shrunk).
#[derive(Clone, Debug, Default)]
pub struct ConvScratch {
    col: Vec<f32>,
    pack: Vec<f32>,
    /// The channels-first output of [`Conv2d::forward_channels_last`]'s portable path.
    stage: Vec<f32>,
}

/// Parameters of an mmdet BatchNorm2d (eval mode).
#[derive(Clone, Debug)]
pub struct BatchNorm {
    /// Gain γ `[C]`.
    pub weight: Tensor,
    /// Shift β `[C]`.
    pub bias: Tensor,
    /// Running mean `[C]`.
    pub running_mean: Tensor,
    /// Running variance `[C]`.
    pub running_var: Tensor,
    /// Epsilon (1e-5 in mmdet).
    pub eps: f32,
}

impl BatchNorm {
    /// Loads `weight, bias, running_mean, running_var` `[c]` relative to `vb` (eps 1e-5) and
    /// marks `num_batches_tracked` as consumed if present. Generator: γ N(1,0.1), β N(0,0.1),
    /// mean N(0,0.1), var U(0.5,1.5).
    pub fn load(vb: &Vb, c: usize) -> Self {
        Self::load_with_gain(vb, c, 1.0)
    }

    /// As [`BatchNorm::load`], with the generator's γ drawn from N(`gain`, 0.2·`gain`): a
    /// damped gain (e.g. 0.2) on the last BN of a residual block keeps a deep generated ResNet's
    /// activations well scaled ("zero-init residual"). A checkpoint's values are used as they are.
    pub fn load_with_gain(vb: &Vb, c: usize, gain: f32) -> Self {
        let std = if gain == 1.0 { 0.1 } else { 0.2 * gain };
        let bn = Self {
            weight: vb.get(&[c], "weight", Init::Normal { mean: gain, std }),
            bias: vb.get(
                &[c],
                "bias",
                Init::Normal {
                    mean: 0.0,
                    std: 0.1,
                },
            ),
            running_mean: vb.get(
                &[c],
                "running_mean",
                Init::Normal {
                    mean: 0.0,
                    std: 0.1,
                },
            ),
            running_var: vb.get(
                &[c],
                "running_var",
                Init::UniformRange {
                    low: 0.5,
                    high: 1.5,
                },
            ),
            eps: NORM_EPS,
        };
        vb.ignore("num_batches_tracked");
        bn
    }
}

impl Conv2d {
    /// From tensors in hand: `weight [out, in, kh, kw]`, optional `bias [out]`.
    ///
    /// # Panics
    /// If the shapes are inconsistent or `stride == 0`.
    pub fn new(weight: &Tensor, bias: Option<&Tensor>, stride: usize, padding: usize) -> Self {
        assert_eq!(
            weight.shape.len(),
            4,
            "Conv2d weight must be [out,in,kh,kw]"
        );
        assert!(stride > 0, "Conv2d stride must be > 0");
        let (o, i, kh, kw) = (
            weight.shape[0],
            weight.shape[1],
            weight.shape[2],
            weight.shape[3],
        );
        if let Some(b) = bias {
            assert_eq!(b.shape, [o], "Conv2d bias must be [{o}]");
        }
        Self {
            weight: weight.data.to_vec(),
            bias: bias.map(|b| b.data.to_vec()),
            in_ch: i,
            out_ch: o,
            kh,
            kw,
            stride,
            padding,
            packed: None,
            winograd: None,
            winograd_on: true,
            winograd_tile: WinogradTile::F2,
            bf16: None,
            packed_bf16: None,
            packed_3x3: None,
        }
        .repacked()
    }

    /// Re-packs the weights for the fast kernel (after any change to `weight`/`bias`).
    fn repacked(mut self) -> Self {
        let k = self.in_ch * self.kh * self.kw;
        if let Some(kernel) = self.bf16 {
            self.weight.iter_mut().for_each(|w| *w = round_bf16(*w));
            self.packed = None;
            self.winograd = None;
            let shape_3x3 = self.kh == 3 && self.kw == 3 && self.stride == 1 && self.padding == 1;
            self.packed_3x3 = (kernel == Bf16Kernel::Amx && shape_3x3)
                .then(|| {
                    Packed3x3::new(&self.weight, self.bias.as_deref(), self.out_ch, self.in_ch)
                })
                .flatten();
            // the implicit-GEMM kernel takes every map the im2col one would
            self.packed_bf16 =
                (kernel != Bf16Kernel::Portable && self.packed_3x3.is_none()).then(|| {
                    PackedBf16::new(&self.weight, self.bias.as_deref(), self.out_ch, k, kernel)
                });
            return self;
        }
        self.packed = conv_gemm::available().then(|| {
            Packed::new(
                &self.weight,
                self.bias.as_deref(),
                self.out_ch,
                self.in_ch * self.kh * self.kw,
            )
        });
        let wino_shape = self.kh == 3 && self.kw == 3 && self.stride == 1 && self.padding == 1;
        self.winograd = (self.winograd_on && wino_shape && self.packed.is_some()).then(|| {
            WinogradWeights::new(
                &self.weight,
                self.bias.as_deref(),
                self.out_ch,
                self.in_ch,
                self.winograd_tile,
            )
        });
        self
    }

    /// Whether the packed / Winograd kernels pay for an output of `oh x ow` pixels: they tile
    /// the pixels by [`conv_gemm::NR`], so a smaller map (the last ResNet stages of the tiny
    /// config, 4x4 and 2x2) would compute mostly padding; those run the portable im2col + GEMM
    /// path instead (measured: tiny perception 180 ms with every conv packed).
    fn fast_pays(oh: usize, ow: usize) -> bool {
        oh * ow >= conv_gemm::NR
    }

    /// Runs this conv at `precision`. `Bf16` rounds the weights to bf16 once, here, and each
    /// call rounds its input to bf16 and accumulates in fp32 on this CPU's bf16 kernel
    /// ([`crate::precision`]: AVX512-BF16, or the portable im2col + GEMM path on non-x86
    /// targets; Winograd is not used in bf16). Where the CPU has no bf16 kernel (x86-64
    /// without AVX512-BF16) the conv stays fp32: resolve the precision once per model with
    /// [`crate::precision::resolve`], which logs that fallback. The bias and every epilogue
    /// stay fp32. `Fp32` after `Bf16` does not restore the rounded weights.
    pub fn with_precision(self, precision: Precision) -> Self {
        match (precision, bf16_kernel()) {
            (Precision::Bf16, Some(kernel)) => self.with_bf16_kernel(kernel),
            _ => self,
        }
    }

    /// bf16 on a given kernel (tests run the portable one on x86 as the AVX512-BF16 twin).
    pub(crate) fn with_bf16_kernel(mut self, kernel: Bf16Kernel) -> Self {
        self.bf16 = Some(kernel);
        self.repacked()
    }

    /// The precision this conv runs at.
    pub fn precision(&self) -> Precision {
        if self.bf16.is_some() {
            Precision::Bf16
        } else {
            Precision::Fp32
        }
    }

    /// Allows (`true`, the default) or forbids Winograd F(2×2, 3×3) for this conv. It applies
    /// to 3×3, stride-1, padding-1 convs where the packed AVX-512 kernel runs and cuts their
    /// multiplies 2.25×; results differ from the direct sum by a few fp32 roundings (~1e-6
    /// relative). Off gives the direct packed GEMM.
    pub fn with_winograd(mut self, on: bool) -> Self {
        self.winograd_on = on;
        self.repacked()
    }

    /// Chooses the Winograd tile where [`Conv2d::with_winograd`] allows Winograd: F(2×2)
    /// (the default) or F(4×4, 3×3), which cuts the multiplies 4× instead of 2.25× for about
    /// ten times the rounding error (~1e-5 relative to the output's largest value; see
    /// [`WinogradTile`]) and pays on large maps only (its tasks cover 48 tiles of 4×4 pixels).
    /// Its weights take 36/9 of the conv's instead of 16/9.
    pub fn with_winograd_tile(mut self, tile: WinogradTile) -> Self {
        self.winograd_tile = tile;
        self.repacked()
    }

    /// Loads `weight [out, in, k, k]` (+ `bias [out]` if `bias`) relative to `vb`.
    /// Generator: Kaiming normal weights, `U(±1/sqrt(fan_in))` bias.
    #[allow(clippy::too_many_arguments)]
    pub fn load(
        vb: &Vb,
        in_ch: usize,
        out_ch: usize,
        k: usize,
        stride: usize,
        padding: usize,
        bias: bool,
    ) -> Self {
        let fan_in = in_ch * k * k;
        let w = vb.get(
            &[out_ch, in_ch, k, k],
            "weight",
            Init::KaimingNormal { fan_in },
        );
        let b = bias.then(|| vb.get(&[out_ch], "bias", Init::linear(fan_in)));
        Self::new(&w, b.as_ref(), stride, padding)
    }

    /// Loads a conv (at `vb_conv`) followed by a BatchNorm (at `vb_bn`) and folds the BN:
    /// `w' = w·γ/√(var+eps)`, `b' = β + (b − mean)·γ/√(var+eps)` (b = 0 without conv bias).
    #[allow(clippy::too_many_arguments)]
    pub fn load_with_bn(
        vb_conv: &Vb,
        vb_bn: &Vb,
        in_ch: usize,
        out_ch: usize,
        k: usize,
        stride: usize,
        padding: usize,
        conv_bias: bool,
    ) -> Self {
        let conv = Self::load(vb_conv, in_ch, out_ch, k, stride, padding, conv_bias);
        let bn = BatchNorm::load(vb_bn, out_ch);
        conv.fold_bn(&bn)
    }

    /// Folds an eval-mode BatchNorm into this conv (see [`Conv2d::load_with_bn`]).
    ///
    /// # Panics
    /// If the BN width differs from `out_ch`.
    pub fn fold_bn(mut self, bn: &BatchNorm) -> Self {
        assert_eq!(
            bn.weight.numel(),
            self.out_ch,
            "BN width != conv out channels"
        );
        let k = self.in_ch * self.kh * self.kw;
        let mut bias = vec![0.0; self.out_ch];
        for (o, b) in bias.iter_mut().enumerate() {
            let f = bn.weight.data[o] / (bn.running_var.data[o] + bn.eps).sqrt();
            self.weight[o * k..(o + 1) * k]
                .iter_mut()
                .for_each(|w| *w *= f);
            let cb = self.bias.as_ref().map_or(0.0, |v| v[o]);
            *b = bn.bias.data[o] + (cb - bn.running_mean.data[o]) * f;
        }
        self.bias = Some(bias);
        self.repacked()
    }

    /// Input channels.
    pub fn in_channels(&self) -> usize {
        self.in_ch
    }

    /// Output channels.
    pub fn out_channels(&self) -> usize {
        self.out_ch
    }

    /// Output spatial size for an `h × w` input.
    pub fn out_hw(&self, h: usize, w: usize) -> (usize, usize) {
        let o = |n: usize, k: usize| (n + 2 * self.padding).saturating_sub(k) / self.stride + 1;
        (o(h, self.kh), o(w, self.kw))
    }

    fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.padding == 0
    }

    /// `out[C_out, H_out, W_out] = conv(x[C_in, h, w])`; returns `(H_out, W_out)`.
    /// Same as [`Conv2d::forward_fused`] with one image, no residual and no ReLU.
    /// Allocates only while `scratch` grows (first call per size); steady state allocates nothing.
    ///
    /// # Panics
    /// If `x` or `out` is too short, or the kernel exceeds the padded input.
    pub fn forward(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        out: &mut [f32],
        scratch: &mut ConvScratch,
    ) -> (usize, usize) {
        self.forward_fused(x, 1, h, w, out, None, false, scratch)
    }

    /// `out[n, C_out, H_out, W_out] = act(conv(x[n, C_in, h, w]) + residual)` for a batch of
    /// `n` images stored back to back; `act` is ReLU when `relu`, `residual` (same shape as
    /// `out`) is added after the bias and before the ReLU — a ResNet block's last conv with
    /// its identity is `forward_fused(.., Some(identity), true, ..)`. Returns `(H_out, W_out)`.
    ///
    /// With AVX-512F or AVX2 + FMA this is one packed GEMM with the epilogue fused into the
    /// store (no im2col buffer, one pass over `out`); batching the cameras gives the pool
    /// more, larger tasks. Elsewhere it is [`Conv2d::forward_portable`] per image plus an
    /// add/ReLU pass. Allocates only while `scratch` grows (first call per size and thread
    /// count).
    ///
    /// # Panics
    /// If `x`, `out` or `residual` is too short, or the kernel exceeds the padded input.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_fused(
        &self,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        out: &mut [f32],
        residual: Option<&[f32]>,
        relu: bool,
        scratch: &mut ConvScratch,
    ) -> (usize, usize) {
        let residual = residual.map_or(Residual::None, Residual::Add);
        self.fused(x, n, h, w, out, residual, relu, scratch)
    }

    /// `out = act(conv(x) + out)` for a batch of `n` images: [`Conv2d::forward_fused`] with
    /// the residual already in `out` (a ResNet block whose identity was left in its output
    /// buffer). Each kernel starts its sums from `out`'s values, so every output line is read
    /// once and written once; a separate residual buffer costs a third stream of the same size
    /// (the 1x1 convs with a residual on the 88 x 160 maps are ~1.35x faster this way).
    /// Returns `(H_out, W_out)`. Allocates only while `scratch` grows.
    ///
    /// # Panics
    /// If `x` or `out` is too short, or the kernel exceeds the padded input.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_fused_accumulate(
        &self,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        out: &mut [f32],
        relu: bool,
        scratch: &mut ConvScratch,
    ) -> (usize, usize) {
        self.fused(x, n, h, w, out, Residual::InPlace, relu, scratch)
    }

    /// [`Conv2d::forward_fused`] (a residual buffer or none) and
    /// [`Conv2d::forward_fused_accumulate`] ([`Residual::InPlace`]).
    #[allow(clippy::too_many_arguments)]
    fn fused(
        &self,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        out: &mut [f32],
        res: Residual<'_>,
        relu: bool,
        scratch: &mut ConvScratch,
    ) -> (usize, usize) {
        let (oh, ow) = self.check_dims(x, n, h, w, out);
        let len = n * self.out_ch * oh * ow;
        if let Some(r) = res.buffer() {
            assert!(
                r.len() >= len,
                "Conv2d: residual has {} values, needs {len}",
                r.len()
            );
        }
        if let Some(p3) = self.packed_3x3.as_ref().filter(|_| Self::fast_pays(oh, ow)) {
            let threads = Self::threads_for(len.saturating_mul(self.in_ch * 9));
            let words = conv_amx3x3::scratch_words(n, self.in_ch, h, w);
            let buf = ensure_aligned(&mut scratch.pack, words);
            conv_amx3x3::conv(p3, x, n, (h, w), out, res, relu, buf, threads);
            return (oh, ow);
        }
        if let Some(packed) = self
            .packed_bf16
            .as_ref()
            .filter(|_| Self::fast_pays(oh, ow))
        {
            let g = self.geom(h, w, oh, ow);
            let threads = Self::threads_for(len.saturating_mul(g.k()));
            let pack = ensure_aligned(
                &mut scratch.pack,
                threads * PackedBf16::scratch_per_thread(),
            );
            conv_bf16::conv(&g, packed, x, n, out, res, relu, pack, threads);
            return (oh, ow);
        }
        if let Some(wg) = self.winograd.as_ref().filter(|_| Self::fast_pays(oh, ow)) {
            let threads = Self::threads_for(len.saturating_mul(self.in_ch * 9));
            let buf = ensure_aligned(&mut scratch.pack, threads * wg.scratch_per_thread());
            winograd::conv(wg, x, n, h, w, out, res, [relu, false], buf, threads);
            return (oh, ow);
        }
        match self.packed.as_ref().filter(|_| Self::fast_pays(oh, ow)) {
            Some(packed) => {
                let g = self.geom(h, w, oh, ow);
                let threads = Self::threads_for(len.saturating_mul(g.k()));
                let pack =
                    ensure_aligned(&mut scratch.pack, threads * Packed::scratch_per_thread());
                conv_gemm::conv(&g, packed, x, n, out, res, relu, pack, threads);
            }
            None => {
                let (in_len, out_len) = (self.in_ch * h * w, self.out_ch * oh * ow);
                for i in 0..n {
                    self.portable(
                        &x[i * in_len..(i + 1) * in_len],
                        h,
                        w,
                        &mut out[i * out_len..(i + 1) * out_len],
                        scratch,
                        self.bf16.is_some(),
                        [false, res.in_place()],
                    );
                }
                let out = &mut out[..len];
                if let Some(r) = res.buffer() {
                    out.iter_mut().zip(&r[..len]).for_each(|(o, r)| *o += r);
                }
                if relu {
                    crate::activation::relu_inplace(out);
                }
            }
        }
        (oh, ow)
    }

    /// `out[H_out, W_out, C_out] = conv(x[C_in, h, w])`: one image, written channels-last (the
    /// layout the deformable sampler reads, [`crate::FeatureMaps`]); returns `(H_out, W_out)`.
    ///
    /// On the Winograd path (3×3 stride-1 padding-1 with the packed kernel) the output
    /// transform stores each value at its channels-last place directly, and so does the
    /// portable path (every conv without the packed kernel, aarch64 included: its GEMM computes
    /// `out[P, C_out] = colᵀ · Wᵀ` into `out`): one write of `out`, no transpose. The packed
    /// kernels (fp32 convs
    /// Winograd does not take, and every bf16 conv on AVX512-BF16/AMX) store channels-first:
    /// they run into a buffer of `scratch` that is transposed into `out`. Allocates only while
    /// `scratch` grows.
    ///
    /// # Panics
    /// If `x` or `out` is too short, or the kernel exceeds the padded input.
    pub fn forward_channels_last(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        out: &mut [f32],
        scratch: &mut ConvScratch,
    ) -> (usize, usize) {
        let (oh, ow) = self.check_dims(x, 1, h, w, out);
        if let Some(wg) = self.winograd.as_ref().filter(|_| Self::fast_pays(oh, ow)) {
            let threads = Self::threads_for((self.out_ch * oh * ow).saturating_mul(self.in_ch * 9));
            let buf = ensure_aligned(&mut scratch.pack, threads * wg.scratch_per_thread());
            winograd::conv(
                wg,
                x,
                1,
                h,
                w,
                out,
                Residual::None,
                [false, true],
                buf,
                threads,
            );
            return (oh, ow);
        }
        let pays = Self::fast_pays(oh, ow);
        let packed =
            self.packed_bf16.is_some() || self.packed_3x3.is_some() || self.packed.is_some();
        if !(pays && packed) {
            // The portable path: its GEMM writes each value at its channels-last place.
            self.portable(x, h, w, out, scratch, self.bf16.is_some(), [true, false]);
            return (oh, ow);
        }
        let len = self.out_ch * oh * ow;
        let mut stage = std::mem::take(&mut scratch.stage);
        if stage.len() < len {
            stage.resize(len, 0.0);
        }
        self.forward(x, h, w, &mut stage, scratch);
        crate::transpose::chw_to_hwc(&stage[..len], self.out_ch, oh * ow, &mut out[..len]);
        scratch.stage = stage;
        (oh, ow)
    }

    /// The packed kernels' geometry of one `h × w → oh × ow` image.
    fn geom(&self, h: usize, w: usize, oh: usize, ow: usize) -> Geom {
        Geom {
            cin: self.in_ch,
            h,
            w,
            kh: self.kh,
            kw: self.kw,
            stride: self.stride,
            pad: self.padding,
            oh,
            ow,
        }
    }

    /// Pool threads for a packed call of `macs` multiply-adds (small convs stay on one).
    fn threads_for(macs: usize) -> usize {
        crate::parallel::threads_for(macs, 1 << 20)
    }

    /// Checks buffer sizes for `n` images of `h × w`; returns `(H_out, W_out)`.
    fn check_dims(&self, x: &[f32], n: usize, h: usize, w: usize, out: &[f32]) -> (usize, usize) {
        assert!(
            x.len() >= n * self.in_ch * h * w,
            "Conv2d: input shorter than {n}x{}x{h}x{w}",
            self.in_ch
        );
        assert!(
            h + 2 * self.padding >= self.kh && w + 2 * self.padding >= self.kw,
            "Conv2d: kernel larger than input"
        );
        let (oh, ow) = self.out_hw(h, w);
        assert!(
            out.len() >= n * self.out_ch * oh * ow,
            "Conv2d: output shorter than {n}x{}x{oh}x{ow}",
            self.out_ch
        );
        (oh, ow)
    }

    /// The portable path of [`Conv2d::forward`] (one image): bias fill, then a 1×1 stride-1
    /// conv as a plain matmul and others through im2col in `scratch`, with the crate's GEMM
    /// ([`crate::matmul`]) split over the pool. Used where the packed kernel is missing; public
    /// for side-by-side benchmarks. In bf16 mode ([`Conv2d::with_precision`]) the input is rounded
    /// to bf16 on its way into the im2col buffer: the portable bf16 path.
    ///
    /// # Panics
    /// If `x` or `out` is too short, or the kernel exceeds the padded input.
    pub fn forward_portable(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        out: &mut [f32],
        scratch: &mut ConvScratch,
    ) -> (usize, usize) {
        self.portable(x, h, w, out, scratch, self.bf16.is_some(), [false, false])
    }

    /// [`Conv2d::forward_portable`], rounding the input to bf16 when `round`; `out` is
    /// `[C_out, H_out·W_out]`, or `[H_out·W_out, C_out]` when `channels_last`; with
    /// `accumulate` (channels-first only) the conv is added to what `out` holds.
    #[allow(clippy::too_many_arguments)]
    fn portable(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        out: &mut [f32],
        scratch: &mut ConvScratch,
        round: bool,
        [channels_last, accumulate]: [bool; 2],
    ) -> (usize, usize) {
        let (oh, ow) = self.check_dims(x, 1, h, w, out);
        let (p, co) = (oh * ow, self.out_ch);
        let k = self.in_ch * self.kh * self.kw;
        let out = &mut out[..co * p];
        debug_assert!(
            !(channels_last && accumulate),
            "no channels-last accumulate caller"
        );
        match (&self.bias, channels_last, accumulate) {
            (Some(b), false, false) => {
                for (row, &bv) in out.chunks_exact_mut(p).zip(b) {
                    row.fill(bv);
                }
            }
            (Some(b), false, true) => {
                for (row, &bv) in out.chunks_exact_mut(p).zip(b) {
                    row.iter_mut().for_each(|o| *o += bv);
                }
            }
            (Some(b), true, _) => {
                for px in out.chunks_exact_mut(co) {
                    px.copy_from_slice(&b[..co]);
                }
            }
            (None, _, false) => out.fill(0.0),
            (None, _, true) => {}
        }
        let src: &[f32] = if self.is_pointwise() && !round {
            &x[..k * p]
        } else {
            let col = ensure(&mut scratch.col, k * p);
            if self.is_pointwise() {
                col.copy_from_slice(&x[..k * p]);
            } else {
                self.im2col(x, h, w, oh, ow, col);
            }
            if round {
                col.iter_mut().for_each(|v| *v = round_bf16(*v));
            }
            col
        };
        if channels_last {
            matmul_atwt(out, src, &self.weight, p, k, co, true);
        } else {
            matmul_nn(out, &self.weight, src, co, k, p, true);
        }
        (oh, ow)
    }

    /// `col[(ci·kh + i)·kw + j, oy·ow + ox] = x[ci, oy·s − p + i, ox·s − p + j]` (0 outside).
    fn im2col(&self, x: &[f32], h: usize, w: usize, oh: usize, ow: usize, col: &mut [f32]) {
        let (kh, kw, s, pad) = (self.kh, self.kw, self.stride, self.padding);
        let fill = |(r, row): (usize, &mut [f32])| {
            let ci = r / (kh * kw);
            let i = (r / kw) % kh;
            let j = r % kw;
            let img = &x[ci * h * w..(ci + 1) * h * w];
            for oy in 0..oh {
                let dst = &mut row[oy * ow..(oy + 1) * ow];
                let iy = (oy * s + i) as isize - pad as isize;
                if iy < 0 || iy >= h as isize {
                    dst.fill(0.0);
                    continue;
                }
                let src = &img[iy as usize * w..(iy as usize + 1) * w];
                for (ox, d) in dst.iter_mut().enumerate() {
                    let ix = (ox * s + j) as isize - pad as isize;
                    *d = if ix >= 0 && ix < w as isize {
                        src[ix as usize]
                    } else {
                        0.0
                    };
                }
            }
        };
        let p = oh * ow;
        let threads = parallel::threads_for(col.len(), 1 << 16);
        parallel::for_each_chunk_mut(col, p.max(1), threads, &|r, row| fill((r, row)));
    }

    /// Direct (7-loop) reference twin of [`Conv2d::forward`] (f64 sums). In bf16 mode its
    /// weights are the bf16-rounded ones and the input is rounded to bf16 as it is read: the
    /// exact bf16 products the bf16 kernels sum in fp32.
    pub fn forward_reference(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        out: &mut [f32],
    ) -> (usize, usize) {
        let read: fn(f32) -> f32 = if self.bf16.is_some() {
            round_bf16
        } else {
            std::convert::identity
        };
        let (oh, ow) = self.out_hw(h, w);
        let (kh, kw, s, pad) = (
            self.kh,
            self.kw,
            self.stride as isize,
            self.padding as isize,
        );
        for o in 0..self.out_ch {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut acc = self.bias.as_ref().map_or(0.0, |b| f64::from(b[o]));
                    for ci in 0..self.in_ch {
                        for i in 0..kh {
                            for j in 0..kw {
                                let iy = oy as isize * s + i as isize - pad;
                                let ix = ox as isize * s + j as isize - pad;
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                    continue;
                                }
                                let wv = self.weight[((o * self.in_ch + ci) * kh + i) * kw + j];
                                let xv = read(x[(ci * h + iy as usize) * w + ix as usize]);
                                acc += f64::from(wv) * f64::from(xv);
                            }
                        }
                    }
                    out[(o * oh + oy) * ow + ox] = acc as f32;
                }
            }
        }
        (oh, ow)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{assert_close, randn, rel_l2};
    use crate::weights::WeightSource;

    /// Reference for [`Conv2d::forward_fused`]: per image `forward_reference`, + residual, ReLU.
    #[allow(clippy::too_many_arguments)]
    fn fused_reference(
        conv: &Conv2d,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        residual: Option<&[f32]>,
        relu: bool,
    ) -> Vec<f32> {
        let (oh, ow) = conv.out_hw(h, w);
        let (il, ol) = (conv.in_channels() * h * w, conv.out_channels() * oh * ow);
        let mut out = vec![0.0; n * ol];
        for i in 0..n {
            conv.forward_reference(
                &x[i * il..(i + 1) * il],
                h,
                w,
                &mut out[i * ol..(i + 1) * ol],
            );
        }
        if let Some(r) = residual {
            out.iter_mut().zip(r).for_each(|(o, r)| *o += r);
        }
        if relu {
            crate::activation::relu_inplace(&mut out);
        }
        out
    }

    #[test]
    fn matches_reference_for_all_used_shapes() {
        let src = WeightSource::generator(11);
        // (in, out, k, stride, pad, h, w): the ResNet/FPN kinds, odd channel counts, outputs
        // wider than one task block (`conv_gemm::NB`, 768 positions) and receptive fields
        // deeper than one depth block (128; the stem's 147 is one block of its own).
        let cases = [
            (5, 9, 1, 1, 0, 30, 41),
            (4, 8, 3, 2, 1, 61, 70),
            (3, 8, 7, 2, 3, 23, 30),
            (5, 6, 3, 1, 1, 9, 12),
            (5, 6, 3, 2, 1, 9, 12),
            (7, 4, 1, 1, 0, 6, 5),
            (7, 4, 1, 2, 0, 7, 5),
            (40, 13, 3, 1, 1, 20, 25),
            (300, 70, 1, 1, 0, 11, 20),
            (33, 72, 3, 2, 1, 17, 26),
            // stride 2 with output rows of 16+ (the vectorised gather) and odd widths
            (6, 16, 3, 2, 1, 9, 70),
            (3, 9, 7, 2, 3, 11, 75),
            (10, 8, 1, 2, 0, 5, 67),
        ];
        for (n, &(ci, co, k, s, p, h, w)) in cases.iter().enumerate() {
            let conv = Conv2d::load(&src.root().pp(n), ci, co, k, s, p, n % 2 == 0);
            let x = randn(ci * h * w, n as u64);
            let (oh, ow) = conv.out_hw(h, w);
            let mut a = vec![0.0; co * oh * ow];
            let mut b = vec![0.0; co * oh * ow];
            let mut c = vec![0.0; co * oh * ow];
            let mut sc = ConvScratch::default();
            assert_eq!(conv.forward(&x, h, w, &mut a, &mut sc), (oh, ow));
            conv.forward_reference(&x, h, w, &mut b);
            conv.forward_portable(&x, h, w, &mut c, &mut sc);
            assert_close(&a, &b, 1e-4);
            assert_close(&c, &b, 1e-4);
            let direct = conv.clone().with_winograd(false);
            direct.forward(&x, h, w, &mut c, &mut sc);
            assert_close(&c, &b, 1e-4);
            let f4 = conv.clone().with_winograd_tile(WinogradTile::F4);
            f4.forward(&x, h, w, &mut c, &mut sc);
            assert_close(&c, &b, 1e-4);
        }
    }

    #[test]
    fn fused_batch_residual_relu_matches_reference() {
        let src = WeightSource::generator(12);
        // (in, out, k, stride, pad, h, w); the first has two position blocks per image
        let cases = [
            (8, 16, 1, 1, 0, 29, 31),
            (16, 24, 1, 1, 0, 13, 17),
            (16, 20, 3, 1, 1, 13, 17),
            (70, 9, 3, 1, 1, 14, 30),
            (300, 16, 3, 1, 1, 7, 5),
            (9, 64, 3, 2, 1, 15, 22),
            (3, 8, 7, 2, 3, 23, 30),
        ];
        for (t, &(ci, co, k, s, p, h, w)) in cases.iter().enumerate() {
            let f2 = Conv2d::load(&src.root().pp(t), ci, co, k, s, p, true);
            for conv in [f2.clone(), f2.with_winograd_tile(WinogradTile::F4)] {
                let n = 3;
                let (oh, ow) = conv.out_hw(h, w);
                let x = randn(n * ci * h * w, 10 + t as u64);
                let mut res = randn(n * co * oh * ow, 20 + t as u64);
                res[5] = f32::NAN; // NaN must survive the fused ReLU, as in torch
                let mut sc = ConvScratch::default();
                for (residual, relu) in [(None, false), (None, true), (Some(&res[..]), true)] {
                    let mut out = vec![7.0; n * co * oh * ow];
                    conv.forward_fused(&x, n, h, w, &mut out, residual, relu, &mut sc);
                    let mut expected = fused_reference(&conv, &x, n, h, w, residual, relu);
                    if residual.is_some() {
                        assert!(out[5].is_nan() && expected[5].is_nan());
                        (out[5], expected[5]) = (0.0, 0.0);
                    }
                    let (o, e) = (&out, &expected);
                    assert_close(o, e, 1e-4);
                    // the same with the residual already in `out` (0 without one)
                    let mut acc = residual.map_or(vec![0.0; out.len()], <[f32]>::to_vec);
                    conv.forward_fused_accumulate(&x, n, h, w, &mut acc, relu, &mut sc);
                    if residual.is_some() {
                        assert!(acc[5].is_nan());
                        acc[5] = 0.0;
                    }
                    assert_close(&acc, e, 1e-4);
                }
            }
        }
    }

    #[test]
    fn channels_last_output_matches_the_transposed_reference() {
        let src = WeightSource::generator(13);
        // Winograd shapes (3x3 s1 p1, odd sizes, more channels than one register block) and
        // the transposing fallback (a 1x1 and a strided conv, Winograd switched off).
        let cases = [
            (16, 20, 3, 1, 1, 13, 17),
            (40, 33, 3, 1, 1, 9, 22),
            (7, 4, 1, 1, 0, 6, 5),
            (9, 12, 3, 2, 1, 15, 22),
        ];
        for (t, &(ci, co, k, s, p, h, w)) in cases.iter().enumerate() {
            let conv = Conv2d::load(&src.root().pp(t), ci, co, k, s, p, true);
            let x = randn(ci * h * w, 30 + t as u64);
            let (oh, ow) = conv.out_hw(h, w);
            let mut chw = vec![0.0; co * oh * ow];
            conv.forward_reference(&x, h, w, &mut chw);
            let mut expected = vec![0.0; co * oh * ow];
            for c in 0..co {
                for px in 0..oh * ow {
                    expected[px * co + c] = chw[c * oh * ow + px];
                }
            }
            let mut sc = ConvScratch::default();
            let variants = [
                conv.clone(),
                conv.clone().with_winograd(false),
                conv.clone().with_winograd_tile(WinogradTile::F4),
            ];
            for conv in variants {
                let mut out = vec![f32::NAN; co * oh * ow];
                assert_eq!(
                    conv.forward_channels_last(&x, h, w, &mut out, &mut sc),
                    (oh, ow)
                );
                assert_close(&out, &expected, 1e-4);
            }
            // The portable path's own channels-last GEMM (what aarch64 runs), fp32 and bf16.
            let mut out = vec![f32::NAN; co * oh * ow];
            conv.portable(&x, h, w, &mut out, &mut sc, false, [true, false]);
            assert_close(&out, &expected, 1e-4);
            let mut first = vec![f32::NAN; co * oh * ow];
            conv.portable(&x, h, w, &mut first, &mut sc, true, [false, false]);
            conv.portable(&x, h, w, &mut out, &mut sc, true, [true, false]);
            for c in 0..co {
                for px in 0..oh * ow {
                    let (a, b) = (out[px * co + c], first[c * oh * ow + px]);
                    assert!(
                        (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                        "bf16 {c} {px}: {a} {b}"
                    );
                }
            }
        }
    }

    #[test]
    fn bf16_kernels_match_the_bf16_reference_and_stay_near_fp32() {
        let src = WeightSource::generator(14);
        // The ResNet/FPN kinds: the 7x7/2 stem (odd depth 147), 3x3 s1 and s2, 1x1 s1 and s2,
        // a deep 1x1 (several depth blocks), odd channel counts, maps below one pixel tile,
        // an output of two position blocks.
        let cases = [
            (8, 16, 1, 1, 0, 29, 31),
            (3, 16, 7, 2, 3, 23, 30),
            (40, 13, 3, 1, 1, 20, 25),
            (33, 72, 3, 2, 1, 17, 26),
            (300, 70, 1, 1, 0, 11, 20),
            (9, 24, 1, 2, 0, 15, 22),
            (64, 32, 3, 1, 1, 4, 4),
            // AMX: a deep field in more than one position block (four panels of 1152 pairs)
            // and one deeper than a panel of its buffer (two depth blocks)
            (256, 20, 3, 1, 1, 12, 20),
            (1300, 18, 3, 1, 1, 5, 7),
            // the implicit-GEMM 3x3 on AMX (input channels a multiple of 32): three channel
            // blocks of 16 (a 2-block pair and a single one), rows of 37 and 50 columns (a
            // 32-column block plus a short one of 5 or 18)
            (64, 40, 3, 1, 1, 9, 37),
            (32, 16, 3, 1, 1, 7, 50),
        ];
        let native = bf16_kernel();
        if native.is_none() {
            eprintln!("bf16: this CPU has no bf16 kernel; only the portable path is tested");
        }
        for (t, &(ci, co, k, s, p, h, w)) in cases.iter().enumerate() {
            let fp32 = Conv2d::load(&src.root().pp(t), ci, co, k, s, p, true);
            let n = 2;
            let (oh, ow) = fp32.out_hw(h, w);
            let x = randn(n * ci * h * w, 40 + t as u64);
            let res = randn(n * co * oh * ow, 50 + t as u64);
            let mut convs = vec![fp32.clone().with_bf16_kernel(Bf16Kernel::Portable)];
            if crate::precision::avx512_bf16() {
                convs.push(fp32.clone().with_bf16_kernel(Bf16Kernel::Avx512Bf16));
            }
            if native.is_some() {
                let c = fp32.clone().with_precision(Precision::Bf16);
                assert_eq!(c.precision(), Precision::Bf16);
                assert_eq!(c.bf16, native);
                convs.push(c);
            }
            let mut sc = ConvScratch::default();
            for conv in &convs {
                for (residual, relu) in [(None, false), (Some(&res[..]), true)] {
                    let mut out = vec![f32::NAN; n * co * oh * ow];
                    conv.forward_fused(&x, n, h, w, &mut out, residual, relu, &mut sc);
                    // Same bf16 products, summed in fp32 here and in f64 by the twin.
                    let twin = fused_reference(conv, &x, n, h, w, residual, relu);
                    assert_close(&out, &twin, 1e-4);
                    let mut acc = residual.map_or(vec![0.0; out.len()], <[f32]>::to_vec);
                    conv.forward_fused_accumulate(&x, n, h, w, &mut acc, relu, &mut sc);
                    assert_close(&acc, &twin, 1e-4);
                    let exact = fused_reference(&fp32, &x, n, h, w, residual, relu);
                    let err = rel_l2(&out, &exact);
                    eprintln!(
                        "bf16 conv case {t} ({:?}): rel. L2 error vs fp32 {err:.2e}",
                        conv.bf16
                    );
                    assert!(err < 8e-3, "case {t}: bf16 rel. error {err}");
                }
            }
            let mut cl = vec![0.0; co * oh * ow];
            let mut chw = vec![0.0; co * oh * ow];
            let conv = convs.last().expect("one conv at least");
            conv.forward_channels_last(&x, h, w, &mut cl, &mut sc);
            conv.forward(&x, h, w, &mut chw, &mut sc);
            for c in 0..co {
                for px in 0..oh * ow {
                    assert_eq!(cl[px * co + c], chw[c * oh * ow + px]);
                }
            }
        }
    }

    #[test]
    fn hand_checked_kernel_and_bn_fold() {
        // 3x3 all-ones kernel, pad 1, on a 3x3 image of ones: corner 4, edge 6, centre 9.
        let w = Tensor::new(&[1, 1, 3, 3], vec![1.0; 9]).unwrap();
        let conv = Conv2d::new(&w, None, 1, 1);
        let mut out = [0.0; 9];
        conv.forward(&[1.0; 9], 3, 3, &mut out, &mut ConvScratch::default());
        assert_eq!(out, [4., 6., 4., 6., 9., 6., 4., 6., 4.]);

        let t = |v: f32| Tensor::new(&[1], vec![v]).unwrap();
        let bn = BatchNorm {
            weight: t(2.0),
            bias: t(0.5),
            running_mean: t(1.0),
            running_var: t(3.0),
            eps: 1.0,
        };
        let folded = Conv2d::new(&w, Some(&t(0.25)), 1, 1).fold_bn(&bn);
        folded.forward(&[1.0; 9], 3, 3, &mut out, &mut ConvScratch::default());
        // centre: ((9 + 0.25) - 1) * 2 / 2 + 0.5 = 8.75
        assert!((out[4] - 8.75).abs() < 1e-6);
    }
}
