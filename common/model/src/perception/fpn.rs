//! SparseDrive's FPN (mmdet `FPN`, 4 inputs → 4 outputs, no extra convs): 1×1 laterals with
//! bias, nearest top-down upsample + add, 3×3 output convs with bias (no BN). Keys under
//! `img_neck.`: `lateral_convs.{i}.conv.{weight,bias}`, `fpn_convs.{i}.conv.{weight,bias}`.
//!
//! The output convs write straight into the caller's slice (the shared-memory sample),
//! channels-last at each map's place in the [`FeatureGeometry`]: the layout the deformable
//! sampler reads, so nobody copies or transposes the features afterwards.

use aligndrive_nn::{
    Conv2d, ConvScratch, FeatureGeometry, Precision, Vb, WinogradTile, upsample_nearest_add,
};

use super::Dims;
use super::backbone::BackboneScratch;

/// The feature pyramid.
#[derive(Debug)]
pub(crate) struct Fpn {
    lateral: Vec<Conv2d>,
    output: Vec<Conv2d>,
    c: usize,
}

/// Lateral buffers `[C, H_l, W_l]` and the im2col scratch.
#[derive(Debug)]
pub(crate) struct FpnScratch {
    lat: Vec<Vec<f32>>,
    conv: ConvScratch,
}

impl FpnScratch {
    pub(crate) fn new(d: &Dims) -> Self {
        let lat = d
            .level_hw
            .iter()
            .map(|&(h, w)| vec![0.0; d.c * h * w])
            .collect();
        Self {
            lat,
            conv: ConvScratch::default(),
        }
    }
}

impl Fpn {
    /// Loads the lateral and output convs, each at `precision`; the output convs of levels 0
    /// and 1 (1/4 and 1/8 of the image) take Winograd tile `large_map_tile`, the others
    /// F(2×2) (see `Backbone::load`).
    pub(crate) fn load(
        vb: &Vb,
        in_ch: &[usize; 4],
        c: usize,
        precision: Precision,
        large_map_tile: WinogradTile,
    ) -> Self {
        let lateral = in_ch
            .iter()
            .enumerate()
            .map(|(i, &ci)| {
                Conv2d::load(
                    &vb.pp("lateral_convs").pp(i).pp("conv"),
                    ci,
                    c,
                    1,
                    1,
                    0,
                    true,
                )
                .with_precision(precision)
            })
            .collect();
        let output = (0..in_ch.len())
            .map(|i| {
                let conv = Conv2d::load(&vb.pp("fpn_convs").pp(i).pp("conv"), c, c, 3, 1, 1, true)
                    .with_precision(precision);
                // levels 0 and 1 are the 1/4- and 1/8-resolution maps
                if i <= 1 {
                    conv.with_winograd_tile(large_map_tile)
                } else {
                    conv
                }
            })
            .collect();
        Self { lateral, output, c }
    }

    /// C2..C5 of camera `cam` ([`BackboneScratch::level`]) → its maps `[H_l, W_l, C]` in `features`, laid out by
    /// `geometry` (the output convs store channels-last directly).
    pub(crate) fn forward(
        &self,
        bb: &BackboneScratch,
        s: &mut FpnScratch,
        geometry: &FeatureGeometry,
        cam: usize,
        features: &mut [f32],
    ) {
        let n = self.lateral.len();
        for l in 0..n {
            let (h, w) = bb.hw[l];
            self.lateral[l].forward(bb.level(l, cam), h, w, &mut s.lat[l], &mut s.conv);
        }
        for l in (1..n).rev() {
            let (sh, sw) = bb.hw[l];
            let (dh, dw) = bb.hw[l - 1];
            let (lo, hi) = s.lat.split_at_mut(l);
            upsample_nearest_add(&hi[0], self.c, sh, sw, &mut lo[l - 1], dh, dw);
        }
        for l in 0..n {
            let (h, w) = bb.hw[l];
            let dst = &mut features[geometry.range(cam, l)];
            self.output[l].forward_channels_last(&s.lat[l], h, w, dst, &mut s.conv);
        }
    }
}
