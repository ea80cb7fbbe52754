//! Winograd F(2×2, 3×3) and F(4×4, 3×3) for 3×3, stride-1, padding-1 convolutions on the
//! packed GEMM (AVX-512 or AVX2 + FMA).
//!
//! Each `m×m` output tile comes from an `α×α` input patch `d` (`α = m + 2`):
//! `Y = Aᵀ [Σ_ci U_ci ⊙ V_ci] A` with `V = Bᵀ d B` (input transform) and `U = G g Gᵀ`
//! (weights, transformed once at load), so the `9·m²` multiplies per tile and channel pair of
//! the direct form become `α²`: F(2×2) 16 for 4 outputs (2.25× fewer), F(4×4) 36 for 16 (4×
//! fewer). They are done as `α²` GEMMs `M[ξ] = U[ξ] · V[ξ]` (`[C_out × C_in] · [C_in ×
//! tiles]`) by [`crate::conv_gemm`]'s micro-kernel. Work goes in blocks of 48 tiles per task
//! (one micro-panel; tiles are numbered over the whole batch, so a block may span images):
//! the task transforms its input block straight into the kernel's panel layout, runs the
//! products, and the output transform adds the bias and residual and applies the ReLU while
//! scattering the tiles into `out`. The matrices are Lavin & Gray's (2016):
//!
//! - F(2×2): `Bᵀ = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1]`, `G = [1 0 0; ½ ½ ½; ½ -½ ½; 0 0 1]`,
//!   `Aᵀ = [1 1 1 0; 0 1 -1 -1]`;
//! - F(4×4): `Bᵀ = [4 0 -5 0 1 0; 0 -4 -4 1 1 0; 0 4 -4 -1 1 0; 0 -2 -1 2 1 0; 0 2 -1 -2 1 0;
//!   0 4 0 -5 0 1]`, `G = [¼ 0 0; -⅙ -⅙ -⅙; -⅙ ⅙ -⅙; 1/24 1/12 ⅙; 1/24 -1/12 ⅙; 0 0 1]`,
//!   `Aᵀ = [1 1 1 1 1 0; 0 1 -1 2 -2 0; 0 1 1 4 4 0; 0 1 -1 8 -8 1]`.
//!
//! Error: `U` is computed in f64 and rounded once. F(2×2)'s transforms only add and halve:
//! results differ from the direct sum by a few fp32 roundings (measured ~1e-6 relative to the
//! output's largest value). F(4×4)'s input transform scales by 4 and 5 and its output
//! transform by up to 8, so it loses about three more bits: measured 4e-6 to 9e-6 at 64 to
//! 512 input channels (the comparison tests bound both at 1e-4 relative).

use crate::conv_gemm::{self, NR, Packed, Residual};
use crate::parallel::{self, SyncPtr};

/// Defines `fn $name::<M, A>(args)` that calls `$body::<M, A>(args)`, compiled for AVX-512F
/// or for AVX2 + FMA as [`conv_gemm::kernel`] says (the generic twin of `simd::wide_twin!`;
/// `$body` is `#[inline(always)]` so that its loops are compiled inside each copy).
macro_rules! wide_transform {
    ($(#[$meta:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) = $body:ident;) => {
        $(#[$meta])*
        fn $name<const M: usize, const A: usize>($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn wide<const M: usize, const A: usize>($($arg: $ty),*) {
                    $body::<M, A>($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn eight<const M: usize, const A: usize>($($arg: $ty),*) {
                    $body::<M, A>($($arg),*)
                }
                match conv_gemm::kernel() {
                    // SAFETY: AVX-512F was detected.
                    Some(conv_gemm::Kernel::Avx512) => return unsafe { wide::<M, A>($($arg),*) },
                    // SAFETY: AVX2 and FMA were detected.
                    Some(conv_gemm::Kernel::Avx2Fma) => {
                        return unsafe { eight::<M, A>($($arg),*) };
                    }
                    None => {}
                }
            }
            $body::<M, A>($($arg),*)
        }
    };
}

/// Tiles per task (one micro-panel).
const TB: usize = NR;

/// One lane-vector per tile of a block.
type Lanes = [f32; TB];

/// The output tile of a Winograd convolution ([`crate::Conv2d::with_winograd_tile`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum WinogradTile {
    /// F(2×2, 3×3): 16 products per 4 outputs, error ~1e-6 relative.
    #[default]
    F2,
    /// F(4×4, 3×3): 36 products per 16 outputs, error ~1e-5 relative; pays on large maps
    /// (a tile block covers 48 tiles of 4×4 pixels).
    F4,
}

impl WinogradTile {
    /// Output pixels per tile side (`m`).
    fn m(self) -> usize {
        match self {
            Self::F2 => 2,
            Self::F4 => 4,
        }
    }

    /// Input pixels per patch side (`α = m + 2`).
    fn alpha(self) -> usize {
        self.m() + 2
    }

    /// `G` (`α × 3`).
    fn g(self) -> &'static [[f64; 3]] {
        const F2: [[f64; 3]; 4] = [
            [1.0, 0.0, 0.0],
            [0.5, 0.5, 0.5],
            [0.5, -0.5, 0.5],
            [0.0, 0.0, 1.0],
        ];
        const F4: [[f64; 3]; 6] = [
            [0.25, 0.0, 0.0],
            [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
            [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
            [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
            [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
            [0.0, 0.0, 1.0],
        ];
        match self {
            Self::F2 => &F2,
            Self::F4 => &F4,
        }
    }
}

/// A 3×3 conv's weights in the Winograd domain: `α²` packed `[C_out × C_in]` matrices.
#[derive(Clone, Debug)]
pub(crate) struct WinogradWeights {
    u: Vec<Packed>,
    bias: Vec<f32>,
    cin: usize,
    cout: usize,
    tile: WinogradTile,
}

impl WinogradWeights {
    /// Transforms `weight [cout, cin, 3, 3]` for `tile` and keeps `bias [cout]` (none = 0).
    pub(crate) fn new(
        weight: &[f32],
        bias: Option<&[f32]>,
        cout: usize,
        cin: usize,
        tile: WinogradTile,
    ) -> Self {
        let (a, gm) = (tile.alpha(), tile.g());
        let mut planes = vec![vec![0.0f32; cout * cin]; a * a];
        for o in 0..cout {
            for i in 0..cin {
                let g = &weight[(o * cin + i) * 9..(o * cin + i + 1) * 9];
                // U = G g Gᵀ in f64, rounded once: each entry sums up to nine weights, and
                // doing that in f32 would add up to three roundings to every product below.
                for (r, gr) in gm.iter().enumerate() {
                    // t = (G g)[r] (1×3)
                    let t: [f64; 3] = std::array::from_fn(|c| {
                        (0..3).map(|k| gr[k] * f64::from(g[k * 3 + c])).sum()
                    });
                    for (c, gc) in gm.iter().enumerate() {
                        let u: f64 = (0..3).map(|k| t[k] * gc[k]).sum();
                        planes[r * a + c][o * cin + i] = u as f32;
                    }
                }
            }
        }
        let u = planes
            .iter()
            .map(|p| Packed::new(p, None, cout, cin))
            .collect();
        let mut b = vec![0.0; cout];
        if let Some(bias) = bias {
            b.copy_from_slice(&bias[..cout]);
        }
        Self {
            u,
            bias: b,
            cin,
            cout,
            tile,
        }
    }

    /// Floats of per-thread scratch one call needs: `V` and `M` blocks and the patch buffer.
    pub(crate) fn scratch_per_thread(&self) -> usize {
        let aa = self.tile.alpha() * self.tile.alpha();
        aa * self.cin * TB + aa * self.cout * TB + aa * TB
    }
}

/// The Winograd convolution of `n` images `x [n, cin, h, w]` → `out [n, cout, h, w]` (3×3,
/// stride 1, padding 1), `+ residual` (a buffer, or `out`'s own values), ReLU (`flags[0]`);
/// `scratch` holds `threads · scratch_per_thread()` floats. With `flags[1]` (channels-last)
/// each image of `out` (and of a residual buffer) is `[h, w, cout]` instead: the output
/// transform scatters into that layout directly.
///
/// # Panics
/// If a buffer is too short or the packed kernel is unavailable (callers check first).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv(
    wts: &WinogradWeights,
    x: &[f32],
    n: usize,
    h: usize,
    w: usize,
    out: &mut [f32],
    residual: Residual<'_>,
    flags: [bool; 2],
    scratch: &mut [f32],
    threads: usize,
) {
    let run: TilesFn = match wts.tile {
        WinogradTile::F2 => conv_tiles::<2, 4>,
        WinogradTile::F4 => conv_tiles::<4, 6>,
    };
    run(wts, x, n, [h, w], out, residual, flags, scratch, threads);
}

/// [`conv_tiles`] at one tile size.
type TilesFn = fn(
    &WinogradWeights,
    &[f32],
    usize,
    [usize; 2],
    &mut [f32],
    Residual<'_>,
    [bool; 2],
    &mut [f32],
    usize,
);

/// [`conv`] for tiles of `M×M` outputs from `A×A` patches (`A = M + 2`).
#[allow(clippy::too_many_arguments)]
fn conv_tiles<const M: usize, const A: usize>(
    wts: &WinogradWeights,
    x: &[f32],
    n: usize,
    [h, w]: [usize; 2],
    out: &mut [f32],
    residual: Residual<'_>,
    [relu, channels_last]: [bool; 2],
    scratch: &mut [f32],
    threads: usize,
) {
    let (accumulate, residual) = (residual.in_place(), residual.buffer());
    let (cin, cout) = (wts.cin, wts.cout);
    let (in_len, out_len) = (cin * h * w, cout * h * w);
    assert!(x.len() >= n * in_len && out.len() >= n * out_len);
    if let Some(r) = residual {
        assert!(r.len() >= n * out_len);
    }
    assert_eq!(wts.u.len(), A * A, "winograd: weights of another tile size");
    let per = wts.scratch_per_thread();
    assert!(scratch.len() >= threads.max(1) * per);
    let (ty, tx) = (h.div_ceil(M), w.div_ceil(M));
    let tiles = ty * tx;
    if n == 0 || tiles == 0 || cout == 0 {
        return;
    }
    // Tiles are numbered over the whole batch, so a block may span two images: the small late
    // maps (60 tiles of 11 x 20 per image) fill whole 48-tile blocks instead of 1.25 per image.
    let total = n * tiles;
    let blocks = total.div_ceil(TB);
    let outp = SyncPtr(out.as_mut_ptr());
    let scp = SyncPtr(scratch.as_mut_ptr());
    let task = |blk: usize, thread: usize| {
        let t0 = blk * TB;
        let nt = TB.min(total - t0);
        let sp = scp;
        // SAFETY: each pool thread index owns its own `per`-float slice of `scratch`.
        let buf = unsafe { std::slice::from_raw_parts_mut(sp.0.add(thread * per), per) };
        let (v, rest) = buf.split_at_mut(A * A * cin * TB);
        let (m, d) = rest.split_at_mut(A * A * cout * TB);
        let block = Block::new(h, w, tx, tiles, t0, nt);
        input_transform::<M, A>(&x[..n * in_len], cin, &block, v, d);
        // M[ξ] = U[ξ] · V[ξ]
        for (xi, u) in wts.u.iter().enumerate() {
            let vb = &v[xi * cin * TB..(xi + 1) * cin * TB];
            let mb = &mut m[xi * cout * TB..(xi + 1) * cout * TB];
            conv_gemm::gemm_panel(u, vb, cin, mb, TB, nt);
        }
        let o = outp;
        // SAFETY: the task writes only the pixels of its own tiles (tiles are disjoint between
        // tasks) inside `out` (length asserted above).
        let oall = unsafe { std::slice::from_raw_parts_mut(o.0, n * out_len) };
        let rall = residual.map(|r| &r[..n * out_len]);
        output_transform::<M, A>(
            m,
            wts,
            &block,
            oall,
            rall,
            [accumulate, relu, channels_last],
        );
    };
    parallel::parallel_for(blocks, threads, &task);
    crate::matmul::clear_upper_simd_state();
}

/// Where a task's block of tiles lies: the image size, how many of the block's [`TB`] tiles
/// are real, and each tile's (image, tile row, tile column), computed once per block.
struct Block {
    h: usize,
    w: usize,
    nt: usize,
    tiles: [(usize, usize, usize); TB],
}

impl Block {
    /// The block of tiles `t0..t0 + nt` of a batch of `h × w` images with `per_image` tiles
    /// each, `tx` per row.
    fn new(h: usize, w: usize, tx: usize, per_image: usize, t0: usize, nt: usize) -> Self {
        let tiles = std::array::from_fn(|q| {
            let (img, t) = ((t0 + q) / per_image, (t0 + q) % per_image);
            (img, t / tx, t % tx)
        });
        Self { h, w, nt, tiles }
    }
}

/// `o = Bᵀ d` on the block's lanes (`d`, `o`: `A` vectors of [`TB`] tiles).
#[inline(always)]
fn input_rows<const A: usize>(d: &[Lanes; A], o: &mut [Lanes; A]) {
    if A == 4 {
        for q in 0..TB {
            let (d0, d1, d2, d3) = (d[0][q], d[1][q], d[2][q], d[3][q]);
            o[0][q] = d0 - d2;
            o[1][q] = d1 + d2;
            o[2][q] = d2 - d1;
            o[3][q] = d1 - d3;
        }
    } else {
        for q in 0..TB {
            let (d0, d1, d2, d3, d4, d5) = (d[0][q], d[1][q], d[2][q], d[3][q], d[4][q], d[5][q]);
            o[0][q] = 4.0 * d0 - 5.0 * d2 + d4;
            o[1][q] = -4.0 * (d1 + d2) + d3 + d4;
            o[2][q] = 4.0 * (d1 - d2) - d3 + d4;
            o[3][q] = 2.0 * (d3 - d1) - d2 + d4;
            o[4][q] = 2.0 * (d1 - d3) - d2 + d4;
            o[5][q] = 4.0 * d1 - 5.0 * d3 + d5;
        }
    }
}

/// `o = Aᵀ m` on the block's lanes (`m`: `A` vectors, `o`: `M`).
#[inline(always)]
fn output_rows<const M: usize, const A: usize>(m: &[Lanes; A], o: &mut [Lanes; M]) {
    if M == 2 {
        for q in 0..TB {
            o[0][q] = m[0][q] + m[1][q] + m[2][q];
            o[1][q] = m[1][q] - m[2][q] - m[3][q];
        }
    } else {
        for q in 0..TB {
            let (m0, m1, m2, m3, m4, m5) = (m[0][q], m[1][q], m[2][q], m[3][q], m[4][q], m[5][q]);
            let (sp, sm) = (m1 + m2, m1 - m2);
            let (tp, tm) = (m3 + m4, m3 - m4);
            o[0][q] = m0 + sp + tp;
            o[1][q] = sm + 2.0 * tm;
            o[2][q] = sp + 4.0 * tp;
            o[3][q] = sm + 8.0 * tm + m5;
        }
    }
}

wide_transform! {
    /// `v[(ξ·cin + ci)·TB + q] = (Bᵀ d B)[ξ]` for the patches of the block's tiles (0 beyond
    /// `nt`); `d` is the patch buffer (`A²·TB` floats).
    ///
    /// Compiled for AVX-512F or AVX2 + FMA where the packed kernel runs on them (the lane
    /// loops of the transforms then run 16 or 8 wide instead of SSE2's 4; the same values: no
    /// reduction is reordered and nothing is contracted into an FMA).
    fn input_transform(x: &[f32], cin: usize, b: &Block, v: &mut [f32], d: &mut [f32])
        = input_transform_body;
}

/// The body of [`input_transform`].
// (the second pass gathers `t[c][r]` over `c` for each `r`: a range loop reads plainest)
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn input_transform_body<const M: usize, const A: usize>(
    x: &[f32],
    cin: usize,
    b: &Block,
    v: &mut [f32],
    d: &mut [f32],
) {
    let (h, w) = (b.h, b.w);
    let in_len = cin * h * w;
    for ci in 0..cin {
        // d[(r·A + c)·TB + q] = patch value (0 outside the image)
        for q in 0..TB {
            let (img, ty_, tx_) = b.tiles[q];
            // where its channel plane starts (a tile past `nt` belongs to no image and reads nothing)
            let plane_at = img * in_len + ci * h * w;
            let (y0, x0) = ((M * ty_) as isize - 1, (M * tx_) as isize - 1);
            let interior = y0 >= 0 && x0 >= 0 && y0 + A as isize <= h as isize;
            if q < b.nt && interior && x0 + A as isize <= w as isize {
                // interior patch: no bounds checks
                let base = y0 as usize * w + x0 as usize;
                for r in 0..A {
                    let src = &x[plane_at + base + r * w..plane_at + base + r * w + A];
                    for (c, &sv) in src.iter().enumerate() {
                        d[(r * A + c) * TB + q] = sv;
                    }
                }
                continue;
            }
            for r in 0..A {
                let iy = y0 + r as isize;
                let row_ok = q < b.nt && iy >= 0 && iy < h as isize;
                for c in 0..A {
                    let ix = x0 + c as isize;
                    d[(r * A + c) * TB + q] = if row_ok && ix >= 0 && ix < w as isize {
                        x[plane_at + iy as usize * w + ix as usize]
                    } else {
                        0.0
                    };
                }
            }
        }
        // columns: t[·][c] = Bᵀ d[·][c]; then rows: V[r][·] = t[r][·] B
        let mut t = [[[0.0f32; TB]; A]; A]; // t[c][r]
        for (c, tc) in t.iter_mut().enumerate() {
            let col: [Lanes; A] = std::array::from_fn(|r| {
                let mut l = [0.0; TB];
                l.copy_from_slice(&d[(r * A + c) * TB..(r * A + c + 1) * TB]);
                l
            });
            input_rows::<A>(&col, tc);
        }
        for r in 0..A {
            let row: [Lanes; A] = std::array::from_fn(|c| t[c][r]);
            let mut o = [[0.0f32; TB]; A];
            input_rows::<A>(&row, &mut o);
            for (c, oc) in o.iter().enumerate() {
                let at = (r * A + c) * cin * TB + ci * TB;
                v[at..at + TB].copy_from_slice(oc);
            }
        }
    }
}

wide_transform! {
    /// `out[co, M·ty+i, M·tx+j] = act((Aᵀ M A)[i][j] + bias[co] (+ residual) (+ out,
    /// accumulate))` for the block's tiles (`out[M·ty+i, M·tx+j, co]` with `channels_last`;
    /// `residual` in the layout of `out`).
    ///
    /// Compiled wide as [`input_transform`].
    fn output_transform(
        m: &[f32],
        wts: &WinogradWeights,
        b: &Block,
        out: &mut [f32],
        residual: Option<&[f32]>,
        flags: [bool; 3]
    ) = output_transform_body;
}

/// The body of [`output_transform`].
// (the second pass gathers `s[c][i]` over `c` for each `i`: a range loop reads plainest)
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn output_transform_body<const M: usize, const A: usize>(
    m: &[f32],
    wts: &WinogradWeights,
    b: &Block,
    out: &mut [f32],
    residual: Option<&[f32]>,
    [accumulate, relu, channels_last]: [bool; 3],
) {
    let (h, w, cout) = (b.h, b.w, wts.cout);
    // (base, pixel stride) of channel `co`'s values in `out`.
    let (plane_stride, pixel_stride) = if channels_last { (1, cout) } else { (h * w, 1) };
    let out_len = cout * h * w;
    for co in 0..cout {
        let mrow = |xi: usize| &m[(xi * cout + co) * TB..(xi * cout + co + 1) * TB];
        // s[c][i] = (Aᵀ M)[i][c], then Y[i][·] = s[·][i] A
        let mut s = [[[0.0f32; TB]; M]; A];
        for (c, sc) in s.iter_mut().enumerate() {
            let col: [Lanes; A] = std::array::from_fn(|r| {
                let mut l = [0.0; TB];
                l.copy_from_slice(mrow(r * A + c));
                l
            });
            output_rows::<M, A>(&col, sc);
        }
        let bias = wts.bias[co];
        let base = co * plane_stride;
        for i in 0..M {
            let row: [Lanes; A] = std::array::from_fn(|c| s[c][i]);
            let mut y = [[0.0f32; TB]; M];
            output_rows::<M, A>(&row, &mut y);
            for (q, &(img, ty_, tx_)) in b.tiles.iter().enumerate().take(b.nt) {
                let oy = M * ty_ + i;
                if oy >= h {
                    continue;
                }
                for (j, yj) in y.iter().enumerate() {
                    let ox = M * tx_ + j;
                    if ox >= w {
                        continue;
                    }
                    let idx = img * out_len + base + (oy * w + ox) * pixel_stride;
                    let mut val = yj[q] + bias;
                    if accumulate {
                        val += out[idx];
                    }
                    if let Some(r) = residual {
                        val += r[idx];
                    }
                    if relu && val < 0.0 {
                        val = 0.0;
                    }
                    out[idx] = val;
                }
            }
        }
    }
}
