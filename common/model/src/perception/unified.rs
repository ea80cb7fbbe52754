//! The perception half of `UnifiedHead.forward` (official `models/unified_head.py`).
//!
//! Per layer i = 0..L−1: det stage 0 → map stage 0 → (i ≥ 1) the fusion: its selections are
//! written to `fusion.*` and agent_cross_map + norm update the agents → det stage 1 → map
//! stage 1. (The plan head's stages and the plan-side fusion ops run in the drive-path process
//! from the `fusion.*` tensors; they never change det or map features.) After the last layer:
//! outputs, then `update_instance_bank_and_output` caches the det queries (the map bank has no
//! memory).

use aligndrive_nn::{FeatureMaps, sigmoid};

use super::deformable::Cameras;
use super::det_head::{DetHead, DetState};
use super::fusion::{Fusion, FusionLayerOut, FusionTempOut};
use super::instance_bank::Pose;
use super::map_head::{MapHead, MapState};
use super::trace::PerceptionTrace;
use super::{BOX_DIM, DECODED_BOX_DIM, Dims, PerceptionInput, PerceptionOutputs, Scratch};

/// det head, map head, fusion, their per-frame state and the shared scratch.
#[derive(Debug)]
pub(crate) struct Heads {
    d: Dims,
    det: DetHead,
    map: MapHead,
    fusion: Fusion,
    det_st: DetState,
    map_st: MapState,
    s: Scratch,
}

/// `[n]` rows of `[n, w]` starting at row `row`.
fn rows(v: &mut [f32], row: usize, n: usize, w: usize) -> &mut [f32] {
    &mut v[row * n * w..(row + 1) * n * w]
}

impl Heads {
    /// Loads every head's tensors from the checkpoint root.
    pub(crate) fn load(root: &aligndrive_nn::Vb, d: &Dims) -> Self {
        Self {
            det: DetHead::load(root, d),
            map: MapHead::load(root, d),
            fusion: Fusion::load(root, d),
            det_st: DetState::new(d),
            map_st: MapState::new(d),
            s: Scratch::default(),
            d: d.clone(),
        }
    }

    /// Drops the det bank's memory.
    pub(crate) fn reset(&mut self) {
        self.det.reset();
    }

    /// Copies the temporal memory aside (the det bank: the map bank holds none, as the
    /// official map head never caches) before a frame that must leave no trace.
    pub(crate) fn save_memory(&mut self) {
        self.det.bank.save();
    }

    /// Puts back the memory [`Self::save_memory`] copied.
    pub(crate) fn restore_memory(&mut self) {
        self.det.bank.restore();
    }

    /// Runs every layer; writes the head outputs of `out` and caches the det queries.
    pub(crate) fn forward(
        &mut self,
        maps: &FeatureMaps,
        input: &PerceptionInput<'_>,
        pose: &Pose,
        out: &mut PerceptionOutputs<'_>,
        mut trace: Option<&mut PerceptionTrace>,
    ) {
        let d = &self.d;
        let (c, na, nm, fa, fm) = (d.c, d.na, d.nm, d.fa, d.fm);
        let (det, map, st, mt, s) = (
            &mut self.det,
            &mut self.map,
            &mut self.det_st,
            &mut self.map_st,
            &mut self.s,
        );
        det.begin(input.timestamp, pose, st, s);
        map.begin(input.timestamp, pose, mt, s);
        if let Some(t) = trace.as_deref_mut() {
            t.put("dbg.bank.dt".into(), &[st.dt]);
        }
        self.fusion.temporal(
            &det.bank,
            st,
            FusionTempOut {
                feat: out.fusion_temp_feat,
                embed: out.fusion_temp_embed,
                dist: out.fusion_temp_dist,
                valid: out.fusion_temp_valid,
            },
        );
        if let Some(t) = trace.as_deref_mut()
            && st.has_temp
        {
            t.put("dbg.bank.temp_anchor".into(), &det.bank.cached_anchor);
            t.put("dbg.bank.temp_conf".into(), &det.bank.cached_confidence);
            t.put_idx("dbg.temp_idx".into(), self.fusion.agent_idx());
        }
        let cams = Cameras {
            projection: input.projection,
            ncam: d.ncam,
            image_wh: (d.img_w as f32, d.img_h as f32),
        };
        for i in 0..d.layers {
            let _span = tracing::info_span!("decoder_layer", block = i).entered();
            det.stage0(i, st, s);
            map.stage0(i, mt, s);
            if let Some(t) = trace.as_deref_mut()
                && i >= 1
            {
                t.put(format!("dbg.l{i}.det.stage0"), &st.f);
                t.put(format!("dbg.l{i}.map.stage0"), &mt.f);
            }
            if i >= 1 {
                let l = i - 1;
                let lo = FusionLayerOut {
                    agent_feat: rows(out.fusion_agent_feat, l, fa, c),
                    agent_embed: rows(out.fusion_agent_embed, l, fa, c),
                    agent_dist: rows(out.fusion_agent_dist, l, fa, 1),
                    map_feat: rows(out.fusion_map_feat, l, fm, c),
                    map_embed: rows(out.fusion_map_embed, l, fm, c),
                    map_dist: rows(out.fusion_map_dist, l, fm, 1),
                };
                self.fusion.layer(i, st, mt, lo, s);
                if let Some(t) = trace.as_deref_mut() {
                    t.put(format!("dbg.l{i}.det.fused"), &st.f);
                    t.put_idx(
                        format!("dbg.l{i}.fusion.agent_idx"),
                        self.fusion.agent_idx(),
                    );
                    t.put_idx(format!("dbg.l{i}.fusion.map_idx"), self.fusion.map_idx());
                }
            }
            det.stage1(i, maps, &cams, st, s);
            if let Some(t) = trace.as_deref_mut() {
                t.put(format!("dbg.l{i}.det.anchor"), &st.pred);
                t.put(format!("dbg.l{i}.det.cls"), &st.cls);
                t.put(format!("dbg.l{i}.det.quality"), &st.quality);
                t.put(format!("dbg.l{i}.det.traj"), &st.traj);
                t.put(format!("dbg.l{i}.det.kp"), s.dfa.key_points());
                t.put(format!("dbg.l{i}.det.embed"), &st.e);
            }
            map.stage1(i, maps, &cams, mt, s);
            if let Some(t) = trace.as_deref_mut() {
                t.put(format!("dbg.l{i}.map.anchor"), &mt.a);
                t.put(format!("dbg.l{i}.map.cls"), &mt.cls);
                t.put(format!("dbg.l{i}.map.embed"), &mt.e);
            }
        }
        // Outputs.
        out.det_anchor.copy_from_slice(&st.a);
        out.det_cls.copy_from_slice(&st.cls);
        out.det_quality.copy_from_slice(&st.quality);
        out.det_traj.copy_from_slice(&st.traj);
        out.det_final_feat.copy_from_slice(&st.f);
        out.det_final_embed.copy_from_slice(&st.e);
        let kd = d.det_classes;
        for i in 0..na {
            let row = &st.cls[i * kd..(i + 1) * kd];
            out.det_score[i] = sigmoid(row.iter().copied().fold(f32::NEG_INFINITY, f32::max));
            let a = &st.a[i * BOX_DIM..(i + 1) * BOX_DIM];
            let o = &mut out.det_boxes[i * DECODED_BOX_DIM..(i + 1) * DECODED_BOX_DIM];
            o[..3].copy_from_slice(&a[..3]);
            for k in 0..3 {
                o[3 + k] = a[3 + k].exp();
            }
            o[6] = a[6].atan2(a[7]);
            o[7..].copy_from_slice(&a[8..]);
        }
        out.map_anchor.copy_from_slice(&mt.a);
        out.map_cls.copy_from_slice(&mt.cls);
        out.map_final_feat.copy_from_slice(&mt.f);
        out.map_final_embed.copy_from_slice(&mt.e);
        let km = d.map_classes;
        for i in 0..nm {
            let row = &mt.cls[i * km..(i + 1) * km];
            out.map_score[i] = sigmoid(row.iter().copied().fold(f32::NEG_INFINITY, f32::max));
        }
        det.finish(input.timestamp, pose, st);
    }
}
