//! Deformable feature aggregation: the semantics of SparseDrive's CUDA op
//! (`ops/src/deformable_aggregation_cuda.cu`).
//!
//! Layouts (row-major):
//! - feature maps: channels-last, level-major: per level `l`, per camera, `[H_l, W_l, C]`
//!   ([`FeatureGeometry`] says where each map sits; [`FeatureMaps`] is a borrowed view of a
//!   slice in that layout — the perception sample itself, which the FPN writes in this layout
//!   and every consumer samples in place).
//! - `uv`: `[N, Ncam, P, 2]` normalised image coordinates `(u, v)` in (0, 1), shared by all levels.
//! - `weights`: `[N, Ncam, L, P, G]` (already softmaxed), G fastest.
//! - output: `[N, C]`; channel `c` belongs to group `c / (C/G)`.
//!
//! For each (n, cam, l, p): skip if `u ≤ 0 || u ≥ 1 || v ≤ 0 || v ≥ 1`; else `h = v·H_l − 0.5`,
//! `w = u·W_l − 0.5`, bilinear with zeros for out-of-range corners (grid_sample
//! `align_corners=False`, zero padding), `out[n, c] += weight[n, cam, l, p, g(c)] · sample`.

/// Where the channels-last maps of every camera and level sit in one flat slice: level-major
/// (all cameras of a level are contiguous), each map `[H_l, W_l, C]`. Built once per stage.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FeatureGeometry {
    num_cams: usize,
    channels: usize,
    levels: Vec<(usize, usize)>,
    /// Start of level `l` (its cameras follow each other, `H_l·W_l·C` values each).
    offsets: Vec<usize>,
    len: usize,
}

impl FeatureGeometry {
    /// The layout of `num_cams` cameras, `channels` channels and levels of `(H_l, W_l)`.
    pub fn new(num_cams: usize, channels: usize, level_hw: &[(usize, usize)]) -> Self {
        let mut offsets = Vec::with_capacity(level_hw.len());
        let mut total = 0;
        for &(h, w) in level_hw {
            offsets.push(total);
            total += num_cams * h * w * channels;
        }
        Self {
            num_cams,
            channels,
            levels: level_hw.to_vec(),
            offsets,
            len: total,
        }
    }

    /// Floats of the whole tensor.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the tensor is empty (no cameras, channels or levels).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Number of cameras.
    pub fn num_cams(&self) -> usize {
        self.num_cams
    }

    /// Channels C.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// `(H_l, W_l)` of every level.
    pub fn levels(&self) -> &[(usize, usize)] {
        &self.levels
    }

    /// The range of camera `cam`'s level-`level` map `[H_l, W_l, C]` in the flat tensor.
    ///
    /// # Panics
    /// If `cam` or `level` is out of range.
    pub fn range(&self, cam: usize, level: usize) -> std::ops::Range<usize> {
        assert!(
            cam < self.num_cams && level < self.levels.len(),
            "FeatureGeometry: cam {cam} / level {level} out of range"
        );
        let (h, w) = self.levels[level];
        let n = h * w * self.channels;
        let off = self.offsets[level] + cam * n;
        off..off + n
    }

    /// Writes one camera's channels-first map `chw [C, H_l, W_l]` of `level` into `data` at
    /// its channels-last place. For producers that compute channels-first (references, tests,
    /// the portable conv path); allocates nothing.
    ///
    /// # Panics
    /// If `cam`/`level` is out of range, or `chw` or `data` is too short.
    pub fn write_chw(&self, data: &mut [f32], cam: usize, level: usize, chw: &[f32]) {
        let r = self.range(cam, level);
        let (h, w) = self.levels[level];
        assert!(
            chw.len() >= r.len() && data.len() >= r.end,
            "FeatureGeometry: map shorter than {}x{h}x{w} or tensor shorter than {}",
            self.channels,
            self.len
        );
        crate::transpose::chw_to_hwc(chw, self.channels, h * w, &mut data[r]);
    }

    /// Reads camera `cam`'s level-`level` map back out of `data` as channels-first
    /// `chw [C, H_l, W_l]` (the inverse of [`Self::write_chw`]; for comparisons with a
    /// channels-first reference).
    ///
    /// # Panics
    /// If `cam`/`level` is out of range, or `data` or `chw` is too short.
    pub fn read_chw(&self, data: &[f32], cam: usize, level: usize, chw: &mut [f32]) {
        let r = self.range(cam, level);
        let (h, w) = self.levels[level];
        let (c, hw) = (self.channels, h * w);
        assert!(
            chw.len() >= r.len() && data.len() >= r.end,
            "FeatureGeometry: map shorter than {c}x{h}x{w} or tensor shorter than {}",
            self.len
        );
        let src = &data[r];
        for p in 0..hw {
            for ch in 0..c {
                chw[ch * hw + p] = src[p * c + ch];
            }
        }
    }

    /// A view of `data` (at least [`Self::len`] floats) in this layout; `None` if too short.
    pub fn view<'a>(&'a self, data: &'a [f32]) -> Option<FeatureMaps<'a>> {
        (data.len() >= self.len).then(|| FeatureMaps {
            geometry: self,
            data: &data[..self.len],
        })
    }
}

/// Channels-last, multi-level, multi-camera feature maps for [`deformable_aggregation`]: a
/// borrowed view (no copy) of a slice laid out by a [`FeatureGeometry`].
#[derive(Clone, Copy, Debug)]
pub struct FeatureMaps<'a> {
    geometry: &'a FeatureGeometry,
    data: &'a [f32],
}

impl<'a> FeatureMaps<'a> {
    /// Number of cameras.
    pub fn num_cams(&self) -> usize {
        self.geometry.num_cams
    }

    /// Channels C.
    pub fn channels(&self) -> usize {
        self.geometry.channels
    }

    /// `(H_l, W_l)` of every level.
    pub fn levels(&self) -> &'a [(usize, usize)] {
        &self.geometry.levels
    }

    /// The HWC map of `(cam, level)`.
    fn map(&self, cam: usize, level: usize) -> &'a [f32] {
        &self.data[self.geometry.range(cam, level)]
    }
}

/// Fast deformable aggregation over `n` instances with `num_pts` points and `groups` groups;
/// writes `out[n, C]` (overwritten). Parallel over instances; allocates nothing.
///
/// # Panics
/// If buffer lengths disagree with the dims or `C % groups != 0`.
pub fn deformable_aggregation(
    maps: &FeatureMaps,
    uv: &[f32],
    weights: &[f32],
    n: usize,
    num_pts: usize,
    groups: usize,
    out: &mut [f32],
) {
    let (nc, c, nl) = (maps.num_cams(), maps.channels(), maps.levels().len());
    assert!(
        groups > 0 && c % groups == 0,
        "DFA: C={c} not divisible by G={groups}"
    );
    assert!(
        uv.len() >= n * nc * num_pts * 2,
        "DFA: uv must be [N, Ncam, P, 2]"
    );
    assert!(
        weights.len() >= n * nc * nl * num_pts * groups,
        "DFA: weights must be [N, Ncam, L, P, G]"
    );
    assert!(out.len() >= n * c, "DFA: out must be [N, C]");
    let cg = c / groups;
    let threads = crate::parallel::threads_for(n * nc * nl * num_pts * c, 1 << 16);
    crate::parallel::for_each_chunk_mut(&mut out[..n * c], c, threads, &|i, o| {
        o.fill(0.0);
        for cam in 0..nc {
            for (l, &(h, w)) in maps.levels().iter().enumerate() {
                let fm = maps.map(cam, l);
                for p in 0..num_pts {
                    let ui = ((i * nc + cam) * num_pts + p) * 2;
                    let (u, v) = (uv[ui], uv[ui + 1]);
                    // NaN fails every comparison below and is skipped too.
                    if !(u > 0.0 && u < 1.0 && v > 0.0 && v < 1.0) {
                        continue;
                    }
                    let wb = (((i * nc + cam) * nl + l) * num_pts + p) * groups;
                    let wg = &weights[wb..wb + groups];
                    let h_im = v * h as f32 - 0.5;
                    let w_im = u * w as f32 - 0.5;
                    let (hl, wl) = (h_im.floor(), w_im.floor());
                    let (lh, lw) = (h_im - hl, w_im - wl);
                    let (hh, hw) = (1.0 - lh, 1.0 - lw);
                    let (hl, wl) = (hl as isize, wl as isize);
                    // Corners (y, x, weight); invalid corners get weight 0 and a safe index 0.
                    let corner = |y: isize, x: isize, bw: f32| -> (usize, f32) {
                        if y >= 0 && x >= 0 && y < h as isize && x < w as isize {
                            ((y as usize * w + x as usize) * c, bw)
                        } else {
                            (0, 0.0)
                        }
                    };
                    let (i1, w1) = corner(hl, wl, hh * hw);
                    let (i2, w2) = corner(hl, wl + 1, hh * lw);
                    let (i3, w3) = corner(hl + 1, wl, lh * hw);
                    let (i4, w4) = corner(hl + 1, wl + 1, lh * lw);
                    let (f1, f2, f3, f4) = (
                        &fm[i1..i1 + c],
                        &fm[i2..i2 + c],
                        &fm[i3..i3 + c],
                        &fm[i4..i4 + c],
                    );
                    for (g, &wt) in wg.iter().enumerate() {
                        if wt == 0.0 {
                            continue;
                        }
                        let r = g * cg..(g + 1) * cg;
                        for ((((oc, a), b), cc), d) in o[r.clone()]
                            .iter_mut()
                            .zip(&f1[r.clone()])
                            .zip(&f2[r.clone()])
                            .zip(&f3[r.clone()])
                            .zip(&f4[r])
                        {
                            *oc += wt * (w1 * a + w2 * b + w3 * cc + w4 * d);
                        }
                    }
                }
            }
        }
    });
}

/// Plain reference twin of [`deformable_aggregation`] reading the CHW maps directly:
/// `levels[l]` is `[Ncam, C, H_l, W_l]` with `level_hw[l] = (H_l, W_l)`.
#[allow(clippy::too_many_arguments)]
pub fn deformable_aggregation_reference(
    levels: &[&[f32]],
    level_hw: &[(usize, usize)],
    num_cams: usize,
    channels: usize,
    uv: &[f32],
    weights: &[f32],
    n: usize,
    num_pts: usize,
    groups: usize,
    out: &mut [f32],
) {
    let nl = levels.len();
    let cg = channels / groups;
    out[..n * channels].fill(0.0);
    for i in 0..n {
        for cam in 0..num_cams {
            for l in 0..nl {
                let (h, w) = level_hw[l];
                for p in 0..num_pts {
                    let u = uv[((i * num_cams + cam) * num_pts + p) * 2];
                    let v = uv[((i * num_cams + cam) * num_pts + p) * 2 + 1];
                    if u <= 0.0 || u >= 1.0 || v <= 0.0 || v >= 1.0 {
                        continue;
                    }
                    let h_im = v * h as f32 - 0.5;
                    let w_im = u * w as f32 - 0.5;
                    for ch in 0..channels {
                        let pix = |y: isize, x: isize| -> f32 {
                            if y < 0 || x < 0 || y >= h as isize || x >= w as isize {
                                0.0
                            } else {
                                levels[l][((cam * channels + ch) * h + y as usize) * w + x as usize]
                            }
                        };
                        let (y0, x0) = (h_im.floor(), w_im.floor());
                        let (ly, lx) = (h_im - y0, w_im - x0);
                        let (y0, x0) = (y0 as isize, x0 as isize);
                        let val = (1.0 - ly) * (1.0 - lx) * pix(y0, x0)
                            + (1.0 - ly) * lx * pix(y0, x0 + 1)
                            + ly * (1.0 - lx) * pix(y0 + 1, x0)
                            + ly * lx * pix(y0 + 1, x0 + 1);
                        let g = ch / cg;
                        let wt =
                            weights[(((i * num_cams + cam) * nl + l) * num_pts + p) * groups + g];
                        out[i * channels + ch] += wt * val;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{assert_close, rand_uniform, randn};

    #[test]
    fn fast_matches_reference() {
        let (nc, c, g, n, p) = (3, 16, 4, 7, 5);
        let hw = [(8, 12), (4, 6), (3, 3)];
        let lv: Vec<Vec<f32>> = hw
            .iter()
            .enumerate()
            .map(|(i, &(h, w))| randn(nc * c * h * w, i as u64))
            .collect();
        let geo = FeatureGeometry::new(nc, c, &hw);
        let mut data = vec![f32::NAN; geo.len()];
        for (l, (m, &(h, w))) in lv.iter().zip(&hw).enumerate() {
            for cam in 0..nc {
                geo.write_chw(&mut data, cam, l, &m[cam * c * h * w..]);
            }
        }
        assert!(
            data.iter().all(|v| v.is_finite()),
            "every value written once"
        );
        for (l, (m, &(h, w))) in lv.iter().zip(&hw).enumerate() {
            let mut back = vec![0.0; c * h * w];
            for cam in 0..nc {
                geo.read_chw(&data, cam, l, &mut back);
                assert_eq!(back[..], m[cam * c * h * w..(cam + 1) * c * h * w]);
            }
        }
        let fm = geo.view(&data).unwrap();
        // include out-of-range and border coordinates
        let mut uv = rand_uniform(n * nc * p * 2, -0.1, 1.1, 9);
        uv[0] = 0.0;
        uv[2] = 0.999;
        let w = rand_uniform(n * nc * hw.len() * p * g, 0.0, 1.0, 10);
        let mut a = vec![1.0; n * c];
        let mut b = vec![0.0; n * c];
        deformable_aggregation(&fm, &uv, &w, n, p, g, &mut a);
        let refs: Vec<&[f32]> = lv.iter().map(Vec::as_slice).collect();
        deformable_aggregation_reference(&refs, &hw, nc, c, &uv, &w, n, p, g, &mut b);
        assert_close(&a, &b, 1e-5);
        assert!(geo.view(&data[..geo.len() - 1]).is_none());
    }

    #[test]
    fn pixel_centre_and_skip() {
        // 1 cam, 2 channels, one 2x4 level. Pixel (y=1, x=2) centre is u=(2+0.5)/4, v=(1+0.5)/2.
        let (h, w) = (2, 4);
        let chw: Vec<f32> = (0..2 * h * w).map(|v| v as f32).collect();
        let geo = FeatureGeometry::new(1, 2, &[(h, w)]);
        let mut data = vec![0.0; geo.len()];
        geo.write_chw(&mut data, 0, 0, &chw);
        let fm = geo.view(&data).unwrap();
        let mut out = [0.0; 2];
        deformable_aggregation(&fm, &[0.625, 0.75], &[0.5, 2.0], 1, 1, 2, &mut out);
        assert_eq!(out, [0.5 * 6.0, 2.0 * 14.0]);
        // u == 1 is skipped even though grid_sample would sample the border
        deformable_aggregation(&fm, &[1.0, 0.5], &[1.0, 1.0], 1, 1, 2, &mut out);
        assert_eq!(out, [0.0, 0.0]);
        // half-way between x=0 and x=1 on row 0 (v = 0.25): mean of 0 and 1
        deformable_aggregation(&fm, &[0.25, 0.25], &[1.0, 1.0], 1, 1, 2, &mut out);
        assert_eq!(out, [0.5, 8.5]);
    }
}
