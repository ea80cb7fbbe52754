//! The perception outputs (topic `perception/features`): names, shapes, one flat layout.
//!
//! Names and meanings are the inter-process contract (CONTRACT.md "Perception writes") and the
//! keys of the reference export (`f{k}.<name>`). Na = `det_queries`, Nm = `map_queries`,
//! C = `embed_dims`, L = `decoder_layers`, F_a = `plan_num_det`, F_m = `plan_num_map`,
//! P = `map_points`.

use aligndrive_config::ModelConfig;

use super::{BOX_DIM, DECODED_BOX_DIM, PerceptionError, TRAJ_STEPS};

/// Declares the output list once: the names, [`PerceptionOutputs`]' fields, and the shape rule.
macro_rules! outputs {
    (sizes = $z:ident; $( $(#[doc = $doc:literal])* $field:ident = $name:literal, $shape:expr; )*) => {
        /// Names of the outputs, in layout order (`features` first so it can sit at the sample
        /// start).
        pub const OUTPUT_NAMES: [&str; outputs!(@count $($field)*)] = [$($name),*];

        /// Caller-provided output views (row-major; shapes in [`OutputLayout`]).
        #[derive(Debug, Default)]
        pub struct PerceptionOutputs<'a> {
            $( $(#[doc = $doc])* pub $field: &'a mut [f32], )*
        }

        impl PerceptionOutputs<'_> {
            fn views(&self) -> [(&'static str, &[f32]); OUTPUT_NAMES.len()] {
                [$(($name, &*self.$field)),*]
            }
        }

        fn shapes(cfg: &ModelConfig) -> [Vec<usize>; OUTPUT_NAMES.len()] {
            let $z = Sizes::of(cfg);
            [$($shape),*]
        }

        impl OutputLayout {
            /// Carves the named views out of `buf` (at least [`Self::total_len`] values).
            pub fn split<'a>(
                &self,
                buf: &'a mut [f32],
            ) -> Result<PerceptionOutputs<'a>, PerceptionError> {
                if buf.len() < self.total {
                    return Err(PerceptionError::BufferSize {
                        got: buf.len(),
                        expected: self.total,
                    });
                }
                // Off the front one entry at a time, in OUTPUT_NAMES order (no allocation).
                let mut rest = &mut buf[..self.total];
                let mut lens = self.entries.iter().map(|e| e.len);
                let mut next = || -> &'a mut [f32] {
                    let len = lens.next().unwrap_or(0);
                    let (head, tail) = std::mem::take(&mut rest).split_at_mut(len);
                    rest = tail;
                    head
                };
                Ok(PerceptionOutputs { $($field: next()),* })
            }
        }
    };
    (@count) => { 0 };
    (@count $x:ident $($rest:ident)*) => { 1 + outputs!(@count $($rest)*) };
}

/// The sizes the shapes are written in.
struct Sizes {
    feat: usize,
    c: usize,
    l1: usize,
    na: usize,
    kd: usize,
    nm: usize,
    km: usize,
    p2: usize,
    fa: usize,
    fm: usize,
}

impl Sizes {
    fn of(cfg: &ModelConfig) -> Self {
        Self {
            feat: cfg.feature_len(),
            c: cfg.embed_dims,
            l1: cfg.fusion_layers(),
            na: cfg.det_queries,
            kd: cfg.det_classes,
            nm: cfg.map_queries,
            km: cfg.map_classes,
            p2: 2 * cfg.map_points,
            fa: cfg.plan_num_det,
            fm: cfg.plan_num_map,
        }
    }
}

outputs! {
    sizes = z;
    /// FPN features of every camera and level, channels-last and level-major: per level `l`,
    /// per camera, `[H_l, W_l, C]` (`aligndrive_nn::FeatureGeometry`; the layout the
    /// deformable sampler reads in place).
    features = "features", vec![z.feat];
    /// Final box states `[Na, 11]` (the last refine's `prediction`).
    det_anchor = "det.anchor", vec![z.na, BOX_DIM];
    /// Final class logits `[Na, det_classes]`.
    det_cls = "det.cls", vec![z.na, z.kd];
    /// Final quality logits (centerness, yawness) `[Na, 2]`.
    det_quality = "det.quality", vec![z.na, 2];
    /// The last layer's `traj_layers` output `[Na, 6, 2]`: per-step (dx, dy) at 2 Hz.
    det_traj = "det.traj", vec![z.na, TRAJ_STEPS, 2];
    /// Final det instance features `[Na, C]`.
    det_final_feat = "det.final_feat", vec![z.na, z.c];
    /// Anchor embedding of the final boxes `[Na, C]`.
    det_final_embed = "det.final_embed", vec![z.na, z.c];
    /// Decoded boxes `[Na, 10]`: xyz, exp(wlh), yaw = atan2(sin, cos), vxyz (`decode_box`).
    det_boxes = "det.boxes", vec![z.na, DECODED_BOX_DIM];
    /// `max σ(cls)` `[Na]` (the confidence every official top-k on agents uses).
    det_score = "det.score", vec![z.na];
    /// Final polylines `[Nm, 2P]` (x0, y0, x1, y1, …).
    map_anchor = "map.anchor", vec![z.nm, z.p2];
    /// Map class logits `[Nm, map_classes]`.
    map_cls = "map.cls", vec![z.nm, z.km];
    /// Final map features `[Nm, C]`.
    map_final_feat = "map.final_feat", vec![z.nm, z.c];
    /// Anchor embedding of the final polylines `[Nm, C]`.
    map_final_embed = "map.final_embed", vec![z.nm, z.c];
    /// `max σ(cls)` `[Nm]`.
    map_score = "map.score", vec![z.nm];
    /// Layers 1..L−1: the top-F_a agents' features after det stage 0 (before agent_cross_map)
    /// `[L−1, F_a, C]`, top-k order.
    fusion_agent_feat = "fusion.agent_feat", vec![z.l1, z.fa, z.c];
    /// Their anchor embeddings `[L−1, F_a, C]`.
    fusion_agent_embed = "fusion.agent_embed", vec![z.l1, z.fa, z.c];
    /// `‖xy‖` of their `prediction[-1]` `[L−1, F_a]`.
    fusion_agent_dist = "fusion.agent_dist", vec![z.l1, z.fa];
    /// The top-F_m map queries' features after map stage 0 `[L−1, F_m, C]`.
    fusion_map_feat = "fusion.map_feat", vec![z.l1, z.fm, z.c];
    /// Their anchor embeddings `[L−1, F_m, C]`.
    fusion_map_embed = "fusion.map_embed", vec![z.l1, z.fm, z.c];
    /// `‖mean xy of the polyline‖` `[L−1, F_m]`.
    fusion_map_dist = "fusion.map_dist", vec![z.l1, z.fm];
    /// The det bank's top-F_a cached agents (previous frame) `[F_a, C]`.
    fusion_temp_feat = "fusion.temp_feat", vec![z.fa, z.c];
    /// Anchor embedding of their projected anchors `[F_a, C]`.
    fusion_temp_embed = "fusion.temp_embed", vec![z.fa, z.c];
    /// `‖xy‖` of their projected anchors `[F_a]`.
    fusion_temp_dist = "fusion.temp_dist", vec![z.fa];
    /// `[1]`: 1.0 when the bank had memory this frame, else 0.0 (then the three above are 0).
    fusion_temp_valid = "fusion.temp_valid", vec![1];
}

/// One named tensor of an [`OutputLayout`].
pub type OutputEntry = crate::layout::TensorEntry;

/// Named offsets of every perception output inside one flat `[f32]` buffer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OutputLayout {
    entries: Vec<OutputEntry>,
    total: usize,
}

impl OutputLayout {
    /// The layout for a model config.
    pub fn new(cfg: &ModelConfig) -> Self {
        let (entries, total) = crate::layout::pack(OUTPUT_NAMES.iter().copied().zip(shapes(cfg)));
        Self { entries, total }
    }

    /// Total number of f32 values.
    pub fn total_len(&self) -> usize {
        self.total
    }

    /// Every output in layout order.
    pub fn entries(&self) -> &[OutputEntry] {
        &self.entries
    }

    /// The entry called `name`.
    pub fn entry(&self, name: &str) -> Option<&OutputEntry> {
        self.entries.iter().find(|e| e.name == name)
    }
}

impl PerceptionOutputs<'_> {
    /// The view called `name` (read-only), if any.
    pub fn get(&self, name: &str) -> Option<&[f32]> {
        self.views()
            .into_iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v)
    }

    /// Checks every view's length against `layout`.
    pub fn check(&self, layout: &OutputLayout) -> Result<(), PerceptionError> {
        for ((name, v), e) in self.views().into_iter().zip(layout.entries()) {
            if v.len() != e.len {
                return Err(PerceptionError::OutputSize {
                    name,
                    got: v.len(),
                    expected: e.len,
                    shape: e.shape.clone(),
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_contiguous_and_split_matches() {
        let cfg = aligndrive_config::Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny")
            .expect("tiny");
        let layout = OutputLayout::new(&cfg.model);
        let mut off = 0;
        for e in layout.entries() {
            assert_eq!(e.offset, off, "{}", e.name);
            assert_eq!(e.len, e.shape.iter().product::<usize>());
            off += e.len;
        }
        assert_eq!(off, layout.total_len());
        assert_eq!(
            layout.entry("features").map(|e| e.len),
            Some(cfg.model.feature_len())
        );
        let m = &cfg.model;
        assert_eq!(
            layout.entry("fusion.agent_feat").map(|e| e.shape.clone()),
            Some(vec![m.decoder_layers - 1, m.plan_num_det, m.embed_dims])
        );
        let mut buf = vec![0.0; layout.total_len()];
        let out = layout.split(&mut buf).expect("split");
        out.check(&layout).expect("lengths");
        assert_eq!(
            out.get("det.traj").map(<[f32]>::len),
            Some(m.det_queries * TRAJ_STEPS * 2)
        );
        assert_eq!(out.get("fusion.temp_valid").map(<[f32]>::len), Some(1));
        let mut short = vec![0.0; 3];
        assert!(matches!(
            layout.split(&mut short),
            Err(PerceptionError::BufferSize { .. })
        ));
    }
}
