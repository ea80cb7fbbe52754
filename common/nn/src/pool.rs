//! Max pooling and nearest-neighbour upsampling on CHW maps (torch semantics).

use crate::parallel;

/// Output size of a pooling window (floor mode, torch `ceil_mode=False`).
pub fn pool_out_size(n: usize, k: usize, stride: usize, pad: usize) -> usize {
    (n + 2 * pad).saturating_sub(k) / stride + 1
}

/// `out[c, oh, ow] = max_pool2d(x[c, h, w], k, stride, pad)`; padding counts as `-inf` (torch).
/// Returns `(oh, ow)`. The ResNet stem uses `k=3, stride=2, pad=1`. Channels are spread over
/// the crate's pool ([`crate::parallel`]); allocates nothing.
///
/// # Panics
/// If buffers are too short, `stride == 0`, or `pad > k/2` (torch's rule).
#[allow(clippy::too_many_arguments)]
pub fn max_pool2d(
    x: &[f32],
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: usize,
    out: &mut [f32],
) -> (usize, usize) {
    assert!(
        stride > 0 && 2 * pad <= k,
        "max_pool2d: need stride > 0 and pad <= k/2"
    );
    let (oh, ow) = (
        pool_out_size(h, k, stride, pad),
        pool_out_size(w, k, stride, pad),
    );
    assert!(
        x.len() >= c * h * w && out.len() >= c * oh * ow,
        "max_pool2d: buffers too short"
    );
    if c == 0 || oh == 0 || ow == 0 {
        return (oh, ow);
    }
    let win = Window { k, stride, pad };
    let threads = parallel::threads_for(c * oh * ow * k * k, PAR_WORK);
    parallel::for_each_chunk_mut(&mut out[..c * oh * ow], oh * ow, threads, &|ch, o| {
        pool_plane(&x[ch * h * w..(ch + 1) * h * w], w, &win, ow, o);
    });
    (oh, ow)
}

/// A pooling window: size, stride and padding (the same along both axes).
struct Window {
    k: usize,
    stride: usize,
    pad: usize,
}

impl Window {
    /// The input indices `lo..hi` output index `o` covers along an axis of `n` (clipped).
    #[inline]
    fn span(&self, o: usize, n: usize) -> (usize, usize) {
        let start = (o * self.stride) as isize - self.pad as isize;
        let lo = start.clamp(0, n as isize) as usize;
        let hi = (start + self.k as isize).clamp(0, n as isize) as usize;
        (lo, hi.max(lo))
    }
}

/// torch's max, which propagates NaN: the running max `m` becomes `v` when `v` is larger or NaN.
#[inline]
fn nan_max(m: f32, v: f32) -> f32 {
    if v > m || v.is_nan() { v } else { m }
}

/// Input columns the vertical pass of [`pool_plane`] keeps on the stack.
const STRIP: usize = 512;

/// One channel: `out [oh, ow]` from `img [h, w]`, separably: for each output row the max over
/// its window's rows, column by column (contiguous, vectorised), then over each window's
/// columns of that. The max is exact and NaN wins wherever it occurs, so the result equals the
/// direct window scan ([`pool_plane_direct`], which windows wider than [`STRIP`] use).
fn pool_plane(img: &[f32], w: usize, win: &Window, ow: usize, out: &mut [f32]) {
    if win.k > STRIP {
        return pool_plane_direct(img, w, win, ow, out);
    }
    let h = img.len() / w.max(1);
    let mut strip = [f32::NEG_INFINITY; STRIP];
    if (win.k, win.stride, win.pad) == (3, 2, 1) && w + 2 <= STRIP {
        return pool_plane_k3s2p1(img, w, ow, &mut strip[..w + 2], out);
    }
    for (oy, orow) in out.chunks_exact_mut(ow).enumerate() {
        let (y0, y1) = win.span(oy, h);
        let rows = &img[y0 * w..y1 * w];
        let mut ox0 = 0;
        while ox0 < ow {
            // output columns ox0..ox1 whose input columns lo..hi fit the strip
            let lo = win.span(ox0, w).0;
            let mut ox1 = ox0 + 1;
            while ox1 < ow && win.span(ox1, w).1 - lo <= STRIP {
                ox1 += 1;
            }
            let hi = win.span(ox1 - 1, w).1;
            let col = &mut strip[..hi - lo];
            col.fill(f32::NEG_INFINITY);
            for row in rows.chunks_exact(w) {
                for (m, &v) in col.iter_mut().zip(&row[lo..hi]) {
                    *m = nan_max(*m, v);
                }
            }
            for (ox, o) in orow.iter_mut().enumerate().take(ox1).skip(ox0) {
                let (a, b) = win.span(ox, w);
                *o = col[a - lo..b - lo]
                    .iter()
                    .fold(f32::NEG_INFINITY, |m, &v| nan_max(m, v));
            }
            ox0 = ox1;
        }
    }
}

/// [`pool_plane`] for the ResNet stem's window (3×3, stride 2, padding 1) on rows that fit
/// the strip: the vertical max of each output row's (up to) three input rows goes to
/// `strip[1..=w]` between two `-inf` pads, so output column `ox` is the max of
/// `strip[2·ox..2·ox + 3]` with no clipping: one fixed-stride loop the compiler vectorises
/// (the general per-column window walk was most of the pool's time).
fn pool_plane_k3s2p1(img: &[f32], w: usize, ow: usize, strip: &mut [f32], out: &mut [f32]) {
    let h = img.len() / w.max(1);
    strip[0] = f32::NEG_INFINITY;
    strip[w + 1] = f32::NEG_INFINITY;
    for (oy, orow) in out.chunks_exact_mut(ow).enumerate() {
        let y0 = (2 * oy).saturating_sub(1);
        let y1 = (2 * oy + 2).min(h);
        let col = &mut strip[1..=w];
        col.copy_from_slice(&img[y0 * w..(y0 + 1) * w]);
        for row in img[(y0 + 1) * w..y1 * w].chunks_exact(w) {
            for (m, &v) in col.iter_mut().zip(row) {
                *m = nan_max(*m, v);
            }
        }
        for (ox, o) in orow.iter_mut().enumerate() {
            let t = &strip[2 * ox..2 * ox + 3];
            *o = nan_max(nan_max(t[0], t[1]), t[2]);
        }
    }
}

/// The direct window scan of one channel (rows outermost): the reference twin of
/// [`pool_plane`], and its path for windows wider than [`STRIP`].
fn pool_plane_direct(img: &[f32], w: usize, win: &Window, ow: usize, out: &mut [f32]) {
    let h = img.len() / w.max(1);
    for (oy, orow) in out.chunks_exact_mut(ow).enumerate() {
        orow.fill(f32::NEG_INFINITY);
        let (y0, y1) = win.span(oy, h);
        for row in img[y0 * w..y1 * w].chunks_exact(w) {
            for (ox, o) in orow.iter_mut().enumerate() {
                let (x0, x1) = win.span(ox, w);
                *o = row[x0..x1].iter().fold(*o, |m, &v| nan_max(m, v));
            }
        }
    }
}

/// Elementwise operations from which a pooling pass is split over the pool.
const PAR_WORK: usize = 1 << 18;

/// torch's nearest source index: `min(floor(dst · (in/out)), in − 1)` with the scale in f32.
#[inline]
fn nearest_src(dst: usize, in_n: usize, out_n: usize) -> usize {
    let scale = in_n as f32 / out_n as f32;
    (((dst as f32) * scale).floor() as usize).min(in_n - 1)
}

/// `dst[c, dh, dw] += F.interpolate(src[c, sh, sw], size=(dh, dw), mode='nearest')`
/// (the FPN top-down add). Channels are spread over the crate's pool; an exact 2× size (every
/// FPN level of a ResNet on a multiple-of-32 image) takes a fast path, where torch's index
/// `floor(d · 0.5)` is exactly `d / 2`. Allocates nothing.
///
/// # Panics
/// If buffers are too short or a source dim is 0.
#[allow(clippy::too_many_arguments)]
pub fn upsample_nearest_add(
    src: &[f32],
    c: usize,
    sh: usize,
    sw: usize,
    dst: &mut [f32],
    dh: usize,
    dw: usize,
) {
    assert!(sh > 0 && sw > 0, "upsample: empty source");
    assert!(
        src.len() >= c * sh * sw && dst.len() >= c * dh * dw,
        "upsample: buffers too short"
    );
    if c == 0 || dh == 0 || dw == 0 {
        return;
    }
    let twice = dh == 2 * sh && dw == 2 * sw;
    let threads = parallel::threads_for(c * dh * dw, PAR_WORK);
    parallel::for_each_chunk_mut(&mut dst[..c * dh * dw], dh * dw, threads, &|ch, d| {
        let s = &src[ch * sh * sw..(ch + 1) * sh * sw];
        for (y, drow) in d.chunks_exact_mut(dw).enumerate() {
            let sy = if twice { y / 2 } else { nearest_src(y, sh, dh) };
            let srow = &s[sy * sw..(sy + 1) * sw];
            if twice {
                for (pair, &v) in drow.chunks_exact_mut(2).zip(srow) {
                    pair[0] += v;
                    pair[1] += v;
                }
            } else {
                for (x, v) in drow.iter_mut().enumerate() {
                    *v += srow[nearest_src(x, sw, dw)];
                }
            }
        }
    });
}

/// `dst[c, 2sh, 2sw] += nearest_upsample_x2(src[c, sh, sw])` (`scale_factor=2`).
///
/// # Panics
/// If buffers are too short.
pub fn upsample_nearest2x_add(src: &[f32], c: usize, sh: usize, sw: usize, dst: &mut [f32]) {
    upsample_nearest_add(src, c, sh, sw, dst, 2 * sh, 2 * sw);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::randn;

    fn pool_reference(x: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
        let (oh, ow) = (pool_out_size(h, 3, 2, 1), pool_out_size(w, 3, 2, 1));
        let mut out = vec![f32::NEG_INFINITY; c * oh * ow];
        for ch in 0..c {
            for oy in 0..oh {
                for ox in 0..ow {
                    for i in 0..3 {
                        for j in 0..3 {
                            let (yy, xx) = ((oy * 2 + i) as isize - 1, (ox * 2 + j) as isize - 1);
                            if yy >= 0 && xx >= 0 && yy < h as isize && xx < w as isize {
                                let v = x[(ch * h + yy as usize) * w + xx as usize];
                                let o = &mut out[(ch * oh + oy) * ow + ox];
                                *o = o.max(v);
                            }
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn max_pool_matches_reference() {
        for &(h, w) in &[(7, 9), (8, 8), (1, 1), (176, 320)] {
            let x: Vec<f32> = randn(2 * h * w, 4).iter().map(|v| v - 5.0).collect();
            let mut out = vec![0.0; 2 * pool_out_size(h, 3, 2, 1) * pool_out_size(w, 3, 2, 1)];
            max_pool2d(&x, 2, h, w, 3, 2, 1, &mut out);
            assert_eq!(out, pool_reference(&x, 2, h, w));
        }
        // negative values next to the padding stay negative (padding is -inf, not 0)
        let mut o = [0.0; 1];
        max_pool2d(&[-3.0], 1, 1, 1, 3, 2, 1, &mut o);
        assert_eq!(o, [-3.0]);
    }

    #[test]
    fn max_pool_propagates_nan_and_takes_other_windows() {
        // k=2, stride 2, no padding: each output sees one 2x2 block
        let x = [1.0, f32::NAN, 5.0, 6.0, 3.0, 4.0, 7.0, 8.0];
        let mut o = [0.0; 2];
        max_pool2d(&x, 1, 2, 4, 2, 2, 0, &mut o);
        assert!(o[0].is_nan());
        assert_eq!(o[1], 8.0);
        // pooled on the pool's threads (a map big enough to split) equals the reference
        let (c, h, w) = (64, 40, 72);
        let x = randn(c * h * w, 9);
        let mut out = vec![0.0; c * pool_out_size(h, 3, 2, 1) * pool_out_size(w, 3, 2, 1)];
        max_pool2d(&x, c, h, w, 3, 2, 1, &mut out);
        assert_eq!(out, pool_reference(&x, c, h, w));
    }

    #[test]
    fn separable_pool_equals_the_direct_scan() {
        // wider than one strip, and narrow odd/even maps (the stem window's fixed-stride path)
        for &(h, w) in &[(13, 1100), (13, 301), (12, 300), (3, 2)] {
            let mut x = randn(h * w, 3);
            x[(h / 2) * w + w * 2 / 3] = f32::NAN;
            separable_pool_equals_the_direct_scan_on(&x, h, w);
        }
    }

    fn separable_pool_equals_the_direct_scan_on(x: &[f32], h: usize, w: usize) {
        for &(k, stride, pad) in &[(3, 2, 1), (2, 2, 0), (3, 1, 1), (5, 3, 2), (1, 1, 0)] {
            if k > h || k > w {
                continue;
            }
            let win = Window { k, stride, pad };
            let (oh, ow) = (
                pool_out_size(h, k, stride, pad),
                pool_out_size(w, k, stride, pad),
            );
            let (mut a, mut b) = (vec![0.0; oh * ow], vec![0.0; oh * ow]);
            pool_plane(x, w, &win, ow, &mut a);
            pool_plane_direct(x, w, &win, ow, &mut b);
            let same = a
                .iter()
                .zip(&b)
                .all(|(p, q)| p == q || (p.is_nan() && q.is_nan()));
            assert!(same, "{h}x{w}: k {k} stride {stride} pad {pad}");
            assert!(a.iter().any(|v| v.is_nan()), "the NaN reaches its windows");
        }
    }

    /// The general nearest index per element: the twin of the 2x fast path.
    fn upsample_reference(
        src: &[f32],
        c: usize,
        sh: usize,
        sw: usize,
        dh: usize,
        dw: usize,
    ) -> Vec<f32> {
        let mut d = vec![0.0; c * dh * dw];
        for ch in 0..c {
            for y in 0..dh {
                for x in 0..dw {
                    let (sy, sx) = (nearest_src(y, sh, dh), nearest_src(x, sw, dw));
                    d[(ch * dh + y) * dw + x] = src[(ch * sh + sy) * sw + sx];
                }
            }
        }
        d
    }

    #[test]
    fn upsample_fast_and_general_paths_match_torch_indices() {
        for &(c, sh, sw, dh, dw) in &[
            (3, 11, 20, 22, 40),
            (256, 22, 40, 44, 80),
            (2, 5, 7, 11, 15),
            (2, 4, 6, 8, 13),
        ] {
            let src = randn(c * sh * sw, 5);
            let base = randn(c * dh * dw, 6);
            let mut dst = base.clone();
            upsample_nearest_add(&src, c, sh, sw, &mut dst, dh, dw);
            let up = upsample_reference(&src, c, sh, sw, dh, dw);
            let want: Vec<f32> = base.iter().zip(&up).map(|(b, u)| b + u).collect();
            assert_eq!(dst, want, "{c}x{sh}x{sw} -> {dh}x{dw}");
        }
    }

    #[test]
    fn upsample_hand_checked() {
        let src = [1.0, 2.0, 3.0, 4.0];
        let mut dst = vec![10.0; 16];
        upsample_nearest2x_add(&src, 1, 2, 2, &mut dst);
        assert_eq!(
            dst,
            [
                11., 11., 12., 12., 11., 11., 12., 12., 13., 13., 14., 14., 13., 13., 14., 14.
            ]
        );
        // general size: 3 -> 5 picks floor(d*0.6) = 0,0,1,1,2
        let mut d = vec![0.0; 5];
        upsample_nearest_add(&[1.0, 2.0, 3.0], 1, 1, 3, &mut d, 1, 5);
        assert_eq!(d, [1., 1., 2., 2., 3.]);
    }
}
