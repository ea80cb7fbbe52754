//! Winograd F(2×2, 3×3) for 3×3, stride-1, padding-1 convolutions on the packed AVX-512 GEMM.
//!
//! Each 2×2 output tile comes from a 4×4 input patch `d`: `Y = Aᵀ [Σ_ci U_ci ⊙ V_ci] A` with
//! `V = Bᵀ d B` (input transform) and `U = G g Gᵀ` (weights, transformed once at load), so the
//! 36 multiplies per tile and channel pair of the direct form become 16, done as 16 GEMMs
//! `M[ξ] = U[ξ] · V[ξ]` (`[C_out × C_in] · [C_in × tiles]`) by [`crate::conv_gemm`]'s
//! micro-kernel. Work goes in blocks of 48 tiles per task (one micro-panel): the task
//! transforms its input block straight into the kernel's panel layout, runs the 16 products,
//! and the output transform adds the bias and residual and applies the ReLU while scattering
//! the tiles into `out`. The transforms are the standard Lavin & Gray (2016) matrices:
//! `Bᵀ = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1]`, `G = [1 0 0; ½ ½ ½; ½ -½ ½; 0 0 1]`,
//! `Aᵀ = [1 1 1 0; 0 1 -1 -1]`.
//!
//! Error: the transforms only add and halve, so results differ from the direct sum by a few
//! fp32 rounding steps (the comparison test bounds it at 1e-4 relative, measured ~1e-6).

use crate::conv_gemm::{self, NR, Packed};
use crate::parallel::{self, SyncPtr};

/// Tiles per task (one micro-panel).
const TB: usize = NR;

/// A 3×3 conv's weights in the Winograd domain: 16 packed `[C_out × C_in]` matrices.
#[derive(Clone, Debug)]
pub(crate) struct WinogradWeights {
    u: Vec<Packed>,
    bias: Vec<f32>,
    cin: usize,
    cout: usize,
}

impl WinogradWeights {
    /// Transforms `weight [cout, cin, 3, 3]` and keeps `bias [cout]` (none = 0).
    pub(crate) fn new(weight: &[f32], bias: Option<&[f32]>, cout: usize, cin: usize) -> Self {
        let mut planes = vec![vec![0.0f32; cout * cin]; 16];
        for o in 0..cout {
            for i in 0..cin {
                let g = &weight[(o * cin + i) * 9..(o * cin + i + 1) * 9];
                let g: [f64; 9] = std::array::from_fn(|j| f64::from(g[j]));
                // In f64, rounded once: each `U` entry sums up to nine weights, and doing
                // that in f32 would add up to three roundings to every product below.
                // t = G g  (4×3)
                let mut t = [[0.0f64; 3]; 4];
                for c in 0..3 {
                    let (g0, g1, g2) = (g[c], g[3 + c], g[6 + c]);
                    t[0][c] = g0;
                    t[1][c] = 0.5 * (g0 + g1 + g2);
                    t[2][c] = 0.5 * (g0 - g1 + g2);
                    t[3][c] = g2;
                }
                // U = t Gᵀ  (4×4)
                for (r, tr) in t.iter().enumerate() {
                    let u = [
                        tr[0],
                        0.5 * (tr[0] + tr[1] + tr[2]),
                        0.5 * (tr[0] - tr[1] + tr[2]),
                        tr[2],
                    ];
                    for (c, &v) in u.iter().enumerate() {
                        planes[r * 4 + c][o * cin + i] = v as f32;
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
        }
    }

    /// Floats of per-thread scratch one call needs: `V` and `M` blocks and the patch buffer.
    pub(crate) fn scratch_per_thread(&self) -> usize {
        16 * self.cin * TB + 16 * self.cout * TB + 16 * TB
    }
}

/// The Winograd convolution of `n` images `x [n, cin, h, w]` → `out [n, cout, h, w]` (3×3,
/// stride 1, padding 1), `+ residual`, ReLU; `scratch` holds `threads ·
/// scratch_per_thread()` floats. With `channels_last` each image of `out` (and of `residual`)
/// is `[h, w, cout]` instead: the output transform scatters into that layout directly.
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
    residual: Option<&[f32]>,
    relu: bool,
    channels_last: bool,
    scratch: &mut [f32],
    threads: usize,
) {
    let (cin, cout) = (wts.cin, wts.cout);
    let (in_len, out_len) = (cin * h * w, cout * h * w);
    assert!(x.len() >= n * in_len && out.len() >= n * out_len);
    if let Some(r) = residual {
        assert!(r.len() >= n * out_len);
    }
    let per = wts.scratch_per_thread();
    assert!(scratch.len() >= threads.max(1) * per);
    let (ty, tx) = (h.div_ceil(2), w.div_ceil(2));
    let tiles = ty * tx;
    if n == 0 || tiles == 0 || cout == 0 {
        return;
    }
    let blocks = tiles.div_ceil(TB);
    let outp = SyncPtr(out.as_mut_ptr());
    let scp = SyncPtr(scratch.as_mut_ptr());
    let task = |t: usize, thread: usize| {
        let (img, blk) = (t / blocks, t % blocks);
        let t0 = blk * TB;
        let nt = TB.min(tiles - t0);
        let sp = scp;
        // SAFETY: each pool thread index owns its own `per`-float slice of `scratch`.
        let buf = unsafe { std::slice::from_raw_parts_mut(sp.0.add(thread * per), per) };
        let (v, rest) = buf.split_at_mut(16 * cin * TB);
        let (m, d) = rest.split_at_mut(16 * cout * TB);
        input_transform(
            &x[img * in_len..(img + 1) * in_len],
            cin,
            h,
            w,
            tx,
            t0,
            nt,
            v,
            d,
        );
        // M[ξ] = U[ξ] · V[ξ]
        for (xi, u) in wts.u.iter().enumerate() {
            let vb = &v[xi * cin * TB..(xi + 1) * cin * TB];
            let mb = &mut m[xi * cout * TB..(xi + 1) * cout * TB];
            conv_gemm::gemm_panel(u, vb, cin, mb, TB, nt);
        }
        let o = outp;
        // SAFETY: the task writes only the pixels of its own tiles of image `img` (tiles are
        // disjoint between tasks) inside `out` (length asserted above).
        let oimg = unsafe { std::slice::from_raw_parts_mut(o.0.add(img * out_len), out_len) };
        let rimg = residual.map(|r| &r[img * out_len..(img + 1) * out_len]);
        output_transform(m, wts, h, w, tx, t0, nt, oimg, rimg, relu, channels_last);
    };
    parallel::parallel_for(n * blocks, threads, &task);
    crate::matmul::clear_upper_simd_state();
}

/// `v[(ξ·cin + ci)·TB + q] = (Bᵀ d B)[ξ]` for the patches of tiles `t0..t0+nt` (0 beyond `nt`).
#[allow(clippy::too_many_arguments)]
fn input_transform(
    x: &[f32],
    cin: usize,
    h: usize,
    w: usize,
    tx: usize,
    t0: usize,
    nt: usize,
    v: &mut [f32],
    d: &mut [f32],
) {
    for ci in 0..cin {
        let plane = &x[ci * h * w..(ci + 1) * h * w];
        // d[(r·4 + c)·TB + q] = patch value (0 outside the image)
        for q in 0..TB {
            let valid = q < nt;
            let (ty_, tx_) = ((t0 + q) / tx, (t0 + q) % tx);
            let (y0, x0) = (2 * ty_ as isize - 1, 2 * tx_ as isize - 1);
            if valid && y0 >= 0 && x0 >= 0 && y0 + 4 <= h as isize && x0 + 4 <= w as isize {
                // interior patch: no bounds checks
                let base = y0 as usize * w + x0 as usize;
                for r in 0..4 {
                    let src = &plane[base + r * w..base + r * w + 4];
                    for (c, &sv) in src.iter().enumerate() {
                        d[(r * 4 + c) * TB + q] = sv;
                    }
                }
                continue;
            }
            for r in 0..4 {
                let iy = y0 + r as isize;
                let row_ok = valid && iy >= 0 && iy < h as isize;
                for c in 0..4 {
                    let ix = x0 + c as isize;
                    d[(r * 4 + c) * TB + q] = if row_ok && ix >= 0 && ix < w as isize {
                        plane[iy as usize * w + ix as usize]
                    } else {
                        0.0
                    };
                }
            }
        }
        // rows: t = Bᵀ d; then columns: V = t B (vectorised over the TB tiles)
        let mut t = [[0.0f32; TB]; 16];
        for c in 0..4 {
            let row = |r: usize| &d[(r * 4 + c) * TB..(r * 4 + c + 1) * TB];
            let (d0, d1, d2, d3) = (row(0), row(1), row(2), row(3));
            for q in 0..TB {
                t[c][q] = d0[q] - d2[q];
                t[4 + c][q] = d1[q] + d2[q];
                t[8 + c][q] = d2[q] - d1[q];
                t[12 + c][q] = d1[q] - d3[q];
            }
        }
        for r in 0..4 {
            let (a0, a1, a2, a3) = (&t[r * 4], &t[r * 4 + 1], &t[r * 4 + 2], &t[r * 4 + 3]);
            let at = |c: usize| (r * 4 + c) * cin * TB + ci * TB;
            let (o0, o1, o2, o3) = (at(0), at(1), at(2), at(3));
            for q in 0..TB {
                v[o0 + q] = a0[q] - a2[q];
                v[o1 + q] = a1[q] + a2[q];
                v[o2 + q] = a2[q] - a1[q];
                v[o3 + q] = a1[q] - a3[q];
            }
        }
    }
}

/// `out[co, 2ty+i, 2tx+j] = act((Aᵀ M A)[i][j] + bias[co] (+ residual))` for the block's tiles
/// (`out[2ty+i, 2tx+j, co]` with `channels_last`; `residual` in the same layout as `out`).
#[allow(clippy::too_many_arguments)]
fn output_transform(
    m: &[f32],
    wts: &WinogradWeights,
    h: usize,
    w: usize,
    tx: usize,
    t0: usize,
    nt: usize,
    out: &mut [f32],
    residual: Option<&[f32]>,
    relu: bool,
    channels_last: bool,
) {
    let cout = wts.cout;
    // (base, pixel stride) of channel `co`'s values in `out`.
    let (plane_stride, pixel_stride) = if channels_last { (1, cout) } else { (h * w, 1) };
    for co in 0..cout {
        let mrow = |xi: usize| &m[(xi * cout + co) * TB..(xi * cout + co + 1) * TB];
        // s = Aᵀ M (2×4 per tile), then Y = s A (2×2)
        let mut s = [[0.0f32; TB]; 8];
        for c in 0..4 {
            let (m0, m1, m2, m3) = (mrow(c), mrow(4 + c), mrow(8 + c), mrow(12 + c));
            for q in 0..TB {
                s[c][q] = m0[q] + m1[q] + m2[q];
                s[4 + c][q] = m1[q] - m2[q] - m3[q];
            }
        }
        let bias = wts.bias[co];
        let base = co * plane_stride;
        for i in 0..2 {
            let (s0, s1, s2, s3) = (&s[i * 4], &s[i * 4 + 1], &s[i * 4 + 2], &s[i * 4 + 3]);
            for q in 0..nt {
                let (ty_, tx_) = ((t0 + q) / tx, (t0 + q) % tx);
                let oy = 2 * ty_ + i;
                if oy >= h {
                    continue;
                }
                let y = [s0[q] + s1[q] + s2[q], s1[q] - s2[q] - s3[q]];
                for (j, &yv) in y.iter().enumerate() {
                    let ox = 2 * tx_ + j;
                    if ox >= w {
                        continue;
                    }
                    let idx = base + (oy * w + ox) * pixel_stride;
                    let mut val = yv + bias;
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
