//! Max pooling and nearest-neighbour upsampling on CHW maps (torch semantics).

/// Output size of a pooling window (floor mode, torch `ceil_mode=False`).
pub fn pool_out_size(n: usize, k: usize, stride: usize, pad: usize) -> usize {
    (n + 2 * pad).saturating_sub(k) / stride + 1
}

/// `out[c, oh, ow] = max_pool2d(x[c, h, w], k, stride, pad)`; padding counts as `-inf` (torch).
/// Returns `(oh, ow)`. The ResNet stem uses `k=3, stride=2, pad=1`. Allocates nothing.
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
    for ch in 0..c {
        let img = &x[ch * h * w..(ch + 1) * h * w];
        for oy in 0..oh {
            let y0 = (oy * stride) as isize - pad as isize;
            let ys = y0.max(0) as usize..((y0 + k as isize).min(h as isize)).max(0) as usize;
            for ox in 0..ow {
                let x0 = (ox * stride) as isize - pad as isize;
                let xs = x0.max(0) as usize..((x0 + k as isize).min(w as isize)).max(0) as usize;
                let mut m = f32::NEG_INFINITY;
                for yy in ys.clone() {
                    for xx in xs.clone() {
                        let v = img[yy * w + xx];
                        // torch propagates NaN
                        if v > m || v.is_nan() {
                            m = v;
                        }
                    }
                }
                out[(ch * oh + oy) * ow + ox] = m;
            }
        }
    }
    (oh, ow)
}

/// torch's nearest source index: `min(floor(dst · (in/out)), in − 1)` with the scale in f32.
#[inline]
fn nearest_src(dst: usize, in_n: usize, out_n: usize) -> usize {
    let scale = in_n as f32 / out_n as f32;
    (((dst as f32) * scale).floor() as usize).min(in_n - 1)
}

/// `dst[c, dh, dw] += F.interpolate(src[c, sh, sw], size=(dh, dw), mode='nearest')`
/// (the FPN top-down add). Allocates nothing.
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
    for ch in 0..c {
        let s = &src[ch * sh * sw..(ch + 1) * sh * sw];
        let d = &mut dst[ch * dh * dw..(ch + 1) * dh * dw];
        for y in 0..dh {
            let sy = nearest_src(y, sh, dh);
            let srow = &s[sy * sw..(sy + 1) * sw];
            for (x, v) in d[y * dw..(y + 1) * dw].iter_mut().enumerate() {
                *v += srow[nearest_src(x, sw, dw)];
            }
        }
    }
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
