//! `plan_deformable.b`: DeformableFeatureAggregation at the drive path's key points, with the
//! map's polyline key-point generator (spec §6): offsets `learnable_fc(f)` reshaped to
//! `[S, 5, 3, 2]` (raw metres) added to each waypoint, heights `z = −1.84023 + (0, .5, −.5, 1,
//! −1)`, so `P = 15·S` points (225 for S = 15); weights from `f + emb + camera_encoder(proj)`,
//! softmaxed jointly over (camera, level, point) per group; CUDA-op sampling; output
//! `cat(output_proj(agg), f)` (2C).

use aligndrive_config::model::FPN_LEVELS;
use aligndrive_nn::{FeatureMaps, Linear, Seq, SeqScratch, Vb, deformable_aggregation};

/// Ground height of the lidar frame (m).
pub const GROUND_HEIGHT: f32 = -1.84023;
/// Fixed key-point heights above the ground (m).
pub const FIX_HEIGHTS: [f32; 5] = [0.0, 0.5, -0.5, 1.0, -1.0];
/// Learnable key points per (sample, height).
pub const LEARNABLE_POINTS: usize = 3;

/// The drive path's deformable aggregation of one block.
#[derive(Clone, Debug)]
pub(crate) struct PathDeformable {
    c: usize,
    samples: usize,
    points: usize,
    groups: usize,
    cams: usize,
    learnable_fc: Linear,
    camera_encoder: Seq,
    weights_fc: Linear,
    output_proj: Linear,
    offsets: Vec<f32>,
    kp: Vec<f32>,
    cam_in: Vec<f32>,
    cam_emb: Vec<f32>,
    feat: Vec<f32>,
    weights: Vec<f32>,
    uv: Vec<f32>,
    agg: Vec<f32>,
    scratch: SeqScratch,
}

impl PathDeformable {
    /// Loads `kps_generator.learnable_fc`, `camera_encoder.{0,2,3,5}`, `weights_fc`,
    /// `output_proj` under `vb`, for `n` queries of `samples` waypoints.
    pub(crate) fn load(
        vb: &Vb,
        c: usize,
        groups: usize,
        cams: usize,
        samples: usize,
        n: usize,
    ) -> Self {
        let points = samples * FIX_HEIGHTS.len() * LEARNABLE_POINTS;
        let wlen = cams * FPN_LEVELS * points * groups;
        Self {
            c,
            samples,
            points,
            groups,
            cams,
            learnable_fc: Linear::load(
                &vb.pp("kps_generator").pp("learnable_fc"),
                c,
                points * 2,
                true,
            ),
            camera_encoder: Seq::lrl(&vb.pp("camera_encoder"), c, 1, 2, 12),
            weights_fc: Linear::load(&vb.pp("weights_fc"), c, FPN_LEVELS * points * groups, true),
            output_proj: Linear::load(&vb.pp("output_proj"), c, c, true),
            offsets: vec![0.0; n * points * 2],
            kp: vec![0.0; n * points * 3],
            cam_in: vec![0.0; cams * 12],
            cam_emb: vec![0.0; cams * c],
            feat: vec![0.0; n * cams * c],
            weights: vec![0.0; n * wlen],
            uv: vec![0.0; n * cams * points * 2],
            agg: vec![0.0; n * c],
            scratch: SeqScratch::default(),
        }
    }

    /// `out[n, 2C] = cat(output_proj(DFA(...)), f)` for `n` queries with polyline anchors
    /// `anchor[n, 2·samples]`; `proj` is `[cams, 4, 4]`, `image_wh` the input size in pixels.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        &mut self,
        f: &[f32],
        anchor: &[f32],
        emb: &[f32],
        n: usize,
        maps: &FeatureMaps,
        proj: &[f32],
        image_wh: [f32; 2],
        out: &mut [f32],
    ) {
        let (c, s, p, g, nc) = (self.c, self.samples, self.points, self.groups, self.cams);
        // key points [n, S, 5, 3] x (x, y, z)
        self.learnable_fc
            .forward(f, n, &mut self.offsets[..n * p * 2]);
        let per_sample = FIX_HEIGHTS.len() * LEARNABLE_POINTS;
        for i in 0..n {
            for si in 0..s {
                let (ax, ay) = (anchor[i * 2 * s + 2 * si], anchor[i * 2 * s + 2 * si + 1]);
                for (hi, h) in FIX_HEIGHTS.iter().enumerate() {
                    for k in 0..LEARNABLE_POINTS {
                        let pt = si * per_sample + hi * LEARNABLE_POINTS + k;
                        let o = (i * p + pt) * 2;
                        let d = (i * p + pt) * 3;
                        self.kp[d] = self.offsets[o] + ax;
                        self.kp[d + 1] = self.offsets[o + 1] + ay;
                        self.kp[d + 2] = GROUND_HEIGHT + h;
                    }
                }
            }
        }
        // camera embedding of each projection's first three rows
        for cam in 0..nc {
            self.cam_in[cam * 12..(cam + 1) * 12].copy_from_slice(&proj[cam * 16..cam * 16 + 12]);
        }
        self.camera_encoder
            .forward(&self.cam_in, nc, &mut self.cam_emb, &mut self.scratch);
        for i in 0..n {
            for cam in 0..nc {
                let row = &mut self.feat[(i * nc + cam) * c..(i * nc + cam + 1) * c];
                for (j, v) in row.iter_mut().enumerate() {
                    *v = f[i * c + j] + emb[i * c + j] + self.cam_emb[cam * c + j];
                }
            }
        }
        let per_inst = nc * FPN_LEVELS * p * g;
        self.weights_fc.forward(
            &self.feat[..n * nc * c],
            n * nc,
            &mut self.weights[..n * per_inst],
        );
        // softmax per (instance, group) over every (camera, level, point)
        for w in self.weights[..n * per_inst].chunks_exact_mut(per_inst) {
            for gi in 0..g {
                let max = w
                    .iter()
                    .skip(gi)
                    .step_by(g)
                    .copied()
                    .fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0.0f32;
                for v in w.iter_mut().skip(gi).step_by(g) {
                    *v = (*v - max).exp();
                    sum += *v;
                }
                let inv = 1.0 / sum;
                w.iter_mut().skip(gi).step_by(g).for_each(|v| *v *= inv);
            }
        }
        // projection to normalised image coordinates, uv [n, cam, P, 2]
        for i in 0..n {
            for cam in 0..nc {
                let m = &proj[cam * 16..cam * 16 + 16];
                for pt in 0..p {
                    let k = &self.kp[(i * p + pt) * 3..(i * p + pt) * 3 + 3];
                    let r = |row: usize| {
                        m[row * 4] * k[0]
                            + m[row * 4 + 1] * k[1]
                            + m[row * 4 + 2] * k[2]
                            + m[row * 4 + 3]
                    };
                    let depth = r(2).max(1e-5);
                    let o = ((i * nc + cam) * p + pt) * 2;
                    self.uv[o] = r(0) / depth / image_wh[0];
                    self.uv[o + 1] = r(1) / depth / image_wh[1];
                }
            }
        }
        deformable_aggregation(maps, &self.uv, &self.weights, n, p, g, &mut self.agg);
        for i in 0..n {
            let row = &mut out[i * 2 * c..(i + 1) * 2 * c];
            self.output_proj
                .forward(&self.agg[i * c..(i + 1) * c], 1, &mut row[..c]);
            row[c..].copy_from_slice(&f[i * c..(i + 1) * c]);
        }
    }
}
