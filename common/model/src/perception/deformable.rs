//! DeformableFeatureAggregation (spec §6, `blocks.py`): key points → projection → weights
//! (camera encoder, softmax jointly over cam × level × point per group) → aggregation (the CUDA
//! op's semantics, `aligndrive_nn::deformable_aggregation`) → `output_proj` → `[out ‖ f]`.
//!
//! Keys under `{det,map}_deformable.k.`: `kps_generator.*`, `camera_encoder.{0,3}` Linear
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
    lin: Vec<f32>,
    cam: Vec<f32>,
    feat: Vec<f32>,
    weights: Vec<f32>,
    uv: Vec<f32>,
    agg: Vec<f32>,
    seq: SeqScratch,
}

/// One deformable block.
#[derive(Clone, Debug)]
pub(crate) struct Dfa {
    kps: KeyPoints,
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
    pub(crate) fn load(vb: &Vb, kps: KeyPoints, c: usize, groups: usize) -> Self {
        let pts = kps.num_points();
        Self {
            kps,
            camera_encoder: Seq::lrl(&vb.pp("camera_encoder"), c, 1, 2, 12),
            weights_fc: Linear::load(&vb.pp("weights_fc"), c, groups * FPN_LEVELS * pts, true),
            output_proj: Linear::load(&vb.pp("output_proj"), c, c, true),
            c,
            groups,
            pts,
        }
    }

    /// `out[n, 2C] = [output_proj(DFA(f)) ‖ f]`. Allocates only while `s` grows.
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
        let src = if self.kps.uses_embed() { emb } else { f };
        self.kps.forward(anchor, src, n, &mut s.kp, &mut s.lin);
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
        for i in 0..n {
            out[i * 2 * c..i * 2 * c + c].copy_from_slice(&s.feat[i * c..(i + 1) * c]);
            out[i * 2 * c + c..(i + 1) * 2 * c].copy_from_slice(&f[i * c..(i + 1) * c]);
        }
    }
}
