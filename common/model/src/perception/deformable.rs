//! DeformableFeatureAggregation (spec §6, `blocks.py`): key points → projection → weights
//! (camera encoder, softmax jointly over cam × level × point per group) → aggregation (the CUDA
//! op's semantics, `aligndrive_nn::deformable_aggregation`) → `output_proj` → residual
//! (`residual_mode`: `cat` → `[out ‖ f]` for det and map, `add` → `out + f` for the plan head).
//! Official: `models/blocks.py DeformableFeatureAggregation.{forward,_get_weights,project_points}`.
//!
//! Keys under the op's prefix (e.g. `head.det_head.layers.{7b}.`): `kps_generator.*`, `camera_encoder.{0,3}` Linear
//! `{2,5}` LN (`lrl(C,1,2,in=12)` on `projection_mat[:3,:]` flattened), `weights_fc` (C → L·P·G,
//! G fastest), `output_proj` (C → C).

use aligndrive_config::model::FPN_LEVELS;
use aligndrive_nn::{FeatureMaps, Linear, Seq, SeqScratch, Vb, deformable_aggregation};

use super::anchor_encoder::grow;
use super::keypoints::KeyPoints;

/// Work buffers of one deformable call (shared by every block of a modality).
#[derive(Clone, Debug, Default)]
pub(crate) struct DfaScratch {
    kp: Vec<f32>,
    kp_len: usize,
    lin: Vec<f32>,
    cam: Vec<f32>,
    feat: Vec<f32>,
    weights: Vec<f32>,
    uv: Vec<f32>,
    agg: Vec<f32>,
    seq: SeqScratch,
}

/// How the aggregated feature joins the instance feature (official `residual_mode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Residual {
    /// `[output_proj(agg) ‖ f]`, `[n, 2C]` (det and map heads).
    Cat,
    /// `output_proj(agg) + f`, `[n, C]` (the plan head, in the drive-path process).
    Add,
}

impl DfaScratch {
    /// The key points `[n, P, 3]` of the last [`Dfa::forward`] call.
    pub(crate) fn key_points(&self) -> &[f32] {
        &self.kp[..self.kp_len]
    }
}

/// One deformable block.
#[derive(Clone, Debug)]
pub(crate) struct Dfa {
    kps: KeyPoints,
    residual: Residual,
    camera_encoder: Seq,
    weights_fc: Linear,
    output_proj: Linear,
    c: usize,
    groups: usize,
    pts: usize,
}

/// Per-frame camera data shared by every deformable call.
pub(crate) struct Cameras<'a> {
    /// `[Ncam, 4, 4]`.
    pub projection: &'a [f32],
    /// Number of cameras.
    pub ncam: usize,
    /// Network input width and height in pixels.
    pub image_wh: (f32, f32),
}

impl Dfa {
    /// Loads the op at `vb` (its `kps_generator` already built from `vb.pp("kps_generator")`).
    pub(crate) fn load(
        vb: &Vb,
        kps: KeyPoints,
        c: usize,
        groups: usize,
        residual: Residual,
    ) -> Self {
        let pts = kps.num_points();
        Self {
            kps,
            residual,
            camera_encoder: Seq::lrl(&vb.pp("camera_encoder"), c, 1, 2, 12),
            weights_fc: Linear::load(&vb.pp("weights_fc"), c, groups * FPN_LEVELS * pts, true),
            output_proj: Linear::load(&vb.pp("output_proj"), c, c, true),
            c,
            groups,
            pts,
        }
    }

    /// Output width per instance: 2C for [`Residual::Cat`], C for [`Residual::Add`].
    pub(crate) fn out_dim(&self) -> usize {
        match self.residual {
            Residual::Cat => 2 * self.c,
            Residual::Add => self.c,
        }
    }

    /// `out[n, out_dim]` = residual of `output_proj(DFA(f))` with `f` (see [`Residual`]); key
    /// points from `anchor` and `f`, weights from `f + emb` and the camera embedding.
    /// Allocates only while `s` grows.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        &self,
        f: &[f32],
        anchor: &[f32],
        emb: &[f32],
        n: usize,
        maps: &FeatureMaps,
        cams: &Cameras<'_>,
        out: &mut [f32],
        s: &mut DfaScratch,
    ) {
        let (c, g, p, nc) = (self.c, self.groups, self.pts, cams.ncam);
        let lpg = FPN_LEVELS * p * g;
        // Key points.
        grow(&mut s.kp, n * p * 3);
        s.kp_len = n * p * 3;
        self.kps.forward(anchor, f, n, &mut s.kp, &mut s.lin);
        // Camera embeddings from projection_mat[:3, :].
        grow(&mut s.lin, nc * 12);
        for cam in 0..nc {
            s.lin[cam * 12..cam * 12 + 12]
                .copy_from_slice(&cams.projection[cam * 16..cam * 16 + 12]);
        }
        grow(&mut s.cam, nc * c);
        self.camera_encoder
            .forward(&s.lin[..nc * 12], nc, &mut s.cam[..nc * c], &mut s.seq);
        // feat[n, cam] = f + emb + cam_embed → weights_fc → softmax over (cam, l, p) per group.
        grow(&mut s.feat, n * nc * c);
        for i in 0..n {
            for cam in 0..nc {
                let row = &mut s.feat[(i * nc + cam) * c..(i * nc + cam + 1) * c];
                for (k, r) in row.iter_mut().enumerate() {
                    *r = f[i * c + k] + emb[i * c + k] + s.cam[cam * c + k];
                }
            }
        }
        grow(&mut s.weights, n * nc * lpg);
        self.weights_fc.forward(
            &s.feat[..n * nc * c],
            n * nc,
            &mut s.weights[..n * nc * lpg],
        );
        for i in 0..n {
            let w = &mut s.weights[i * nc * lpg..(i + 1) * nc * lpg];
            for gi in 0..g {
                let mut m = f32::NEG_INFINITY;
                for j in (gi..w.len()).step_by(g) {
                    m = m.max(w[j]);
                }
                let mut sum = 0.0f32;
                for j in (gi..w.len()).step_by(g) {
                    w[j] = (w[j] - m).exp();
                    sum += w[j];
                }
                let inv = 1.0 / sum;
                for j in (gi..w.len()).step_by(g) {
                    w[j] *= inv;
                }
            }
        }
        // Projection: uv[n, cam, p] = (M·[x,y,z,1])[:2] / max(w, 1e-5) / image_wh.
        grow(&mut s.uv, n * nc * p * 2);
        let (iw, ih) = cams.image_wh;
        for i in 0..n {
            for cam in 0..nc {
                let m = &cams.projection[cam * 16..cam * 16 + 16];
                for j in 0..p {
                    let k = &s.kp[(i * p + j) * 3..(i * p + j) * 3 + 3];
                    let r = |row: usize| {
                        m[row * 4] * k[0]
                            + m[row * 4 + 1] * k[1]
                            + m[row * 4 + 2] * k[2]
                            + m[row * 4 + 3]
                    };
                    let z = r(2).max(1e-5);
                    let o = ((i * nc + cam) * p + j) * 2;
                    s.uv[o] = r(0) / z / iw;
                    s.uv[o + 1] = r(1) / z / ih;
                }
            }
        }
        grow(&mut s.agg, n * c);
        {
            let _span = tracing::info_span!("deformable_aggregation", n, points = p).entered();
            deformable_aggregation(maps, &s.uv, &s.weights, n, p, g, &mut s.agg[..n * c]);
        }
        // `feat` is free again: reuse it for output_proj's result.
        self.output_proj
            .forward(&s.agg[..n * c], n, &mut s.feat[..n * c]);
        match self.residual {
            Residual::Cat => {
                for i in 0..n {
                    out[i * 2 * c..i * 2 * c + c].copy_from_slice(&s.feat[i * c..(i + 1) * c]);
                    out[i * 2 * c + c..(i + 1) * 2 * c].copy_from_slice(&f[i * c..(i + 1) * c]);
                }
            }
            Residual::Add => {
                for ((o, a), x) in out[..n * c]
                    .iter_mut()
                    .zip(&s.feat[..n * c])
                    .zip(&f[..n * c])
                {
                    *o = a + x;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_nn::{FeatureGeometry, WeightSource};

    #[test]
    fn add_residual_is_the_sum_of_the_cat_halves() {
        let src = WeightSource::generator(5);
        let vb = src.root().pp("dfa");
        let (c, g, n, s_pts) = (16, 4, 3, 4);
        let kps = KeyPoints::load_polyline(&vb.pp("kps_generator"), c, s_pts);
        let cat = Dfa::load(&vb, kps.clone(), c, g, Residual::Cat);
        let add = Dfa::load(&vb, kps, c, g, Residual::Add);
        assert_eq!((cat.out_dim(), add.out_dim()), (2 * c, c));
        let hw = [(8, 16), (4, 8), (2, 4), (1, 2)];
        let geo = FeatureGeometry::new(1, c, &hw);
        let mut data = vec![0.0; geo.len()];
        for (l, &(h, w)) in hw.iter().enumerate() {
            let v: Vec<f32> = (0..c * h * w)
                .map(|i| ((i * 7 + l) % 13) as f32 / 6.0 - 1.0)
                .collect();
            geo.write_chw(&mut data, 0, l, &v);
        }
        let maps = geo.view(&data).unwrap();
        // Pinhole looking along +y: u = 20x/y + 32, v = −20z/y + 16, depth y.
        let projection = [
            20.0, 32.0, 0.0, 0.0, 0.0, 16.0, -20.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        let cams = Cameras {
            projection: &projection,
            ncam: 1,
            image_wh: (64.0, 32.0),
        };
        let anchor: Vec<f32> = (0..n * s_pts)
            .flat_map(|k| [k as f32 * 0.5 - 2.0, 10.0])
            .collect();
        let f: Vec<f32> = (0..n * c).map(|i| (i % 5) as f32 * 0.1).collect();
        let e: Vec<f32> = (0..n * c).map(|i| (i % 3) as f32 * 0.2).collect();
        let (mut oc, mut oa) = (vec![0.0; n * 2 * c], vec![0.0; n * c]);
        let mut s = DfaScratch::default();
        cat.forward(&f, &anchor, &e, n, &maps, &cams, &mut oc, &mut s);
        add.forward(&f, &anchor, &e, n, &maps, &cams, &mut oa, &mut s);
        assert_eq!(s.key_points().len(), n * add.pts * 3);
        for i in 0..n {
            for k in 0..c {
                let (agg, skip) = (oc[i * 2 * c + k], oc[i * 2 * c + c + k]);
                assert_eq!(skip, f[i * c + k]);
                assert!((oa[i * c + k] - (agg + skip)).abs() < 1e-6);
            }
        }
        assert!(oc.iter().step_by(2 * c).any(|v| v.abs() > 1e-3), "{oc:?}");
    }
}
