//! The user header of every topic.

use iceoryx2::prelude::ZeroCopySend;

use crate::{STAGES, Stage, Validity};

/// Version of the header and payload schema; bump on any layout change.
pub const SCHEMA_VERSION: u32 = 7;

/// Most named tensors one payload may declare (the plan topic has 34: the longitudinal head's
/// 11 outputs, the selection's 20 and 3 tensors passed through).
pub const MAX_TENSORS: usize = 48;

/// Offset, shape and element type of one named tensor inside a payload of 4-byte words
/// (`[f32]`), as declared by the producer. A `u8` tensor packs four elements per word and is
/// padded to a whole word.
#[derive(
    Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable,
)]
#[repr(C)]
#[type_name("aligndrive::TensorDesc::v3")]
pub struct TensorDesc {
    /// Offset of the first element, in words.
    pub offset: u64,
    /// Number of words the tensor occupies (elements for `f32`, ⌈elements / 4⌉ for `u8`).
    pub len: u64,
    /// Dimensions; the first `rank` are used.
    pub shape: [u32; 4],
    /// Number of used dimensions.
    pub rank: u32,
    /// Index of the tensor in the layout (its name lives in the layout, not in shared memory).
    pub index: u32,
    /// Element type: [`crate::Dtype::code`] (0 = `f32`, 1 = `u8`).
    pub dtype: u32,
    /// Zero; keeps the size a multiple of 8.
    pub reserved: u32,
}

/// Header of every message: frame id, sensor time, per-stage stamps, validity, producer and
/// the declared tensor layout.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
#[type_name("aligndrive::FrameHeader::v7")]
pub struct FrameHeader {
    /// [`SCHEMA_VERSION`] of the producer.
    pub schema_version: u32,
    /// [`Stage`] index of the producer.
    pub producer: u32,
    /// Camera frame this message derives from.
    pub frame_id: u64,
    /// CLOCK_MONOTONIC time (ns) the frame was captured; data age = now − this.
    pub sensor_time_ns: u64,
    /// Time (ns) of the frame on the pipeline's clock (`[runtime] clock`), what temporal
    /// memory and the vehicle's physics see: `sensor_time_ns` under `realtime`, the
    /// simulation time under `lockstep` (frame `n` at `n / frame_hz`; a vehicle state at the
    /// time it integrated to).
    pub sim_time_ns: u64,
    /// CLOCK_MONOTONIC time (ns) of `send()`.
    pub publish_time_ns: u64,
    /// Start of each stage's work on this frame (0: not run), indexed by [`Stage`].
    pub stage_start_ns: [u64; STAGES],
    /// End of each stage's work on this frame (0: not run), indexed by [`Stage`].
    pub stage_end_ns: [u64; STAGES],
    /// Publish time of each upstream stage's output on this frame (0: unknown), indexed by
    /// [`Stage`]: [`FrameHeader::inherit`] adds the upstream producer's `publish_time_ns` to
    /// those it carries, so a downstream consumer can split every stage into queueing, compute
    /// and transport. The producer's own publish time is `publish_time_ns`.
    pub stage_publish_ns: [u64; STAGES],
    /// [`Validity`] reason bits (0 = valid).
    pub validity: u32,
    /// Number of entries of `tensors` in use.
    pub n_tensors: u32,
    /// Hash of the layout's names and shapes ([`crate::TensorLayout::id`]).
    pub layout_id: u64,
    /// [`crate::PipelineId::config`] of the sending process (stamped at send by the transport).
    pub config_hash: u64,
    /// [`crate::PipelineId::weights`] of the sending process (stamped at send by the
    /// transport).
    pub weights_hash: u64,
    /// Ego pose at sensor time: x (m), y (m), yaw (rad), speed (m/s), world frame.
    pub ego: [f32; 4],
    /// 1 when the producer ran its temporal update on this frame (ingested it into its
    /// instance banks / plan memory: it computed the frame with every input valid,
    /// `FrameContext::learn`), 0 otherwise (not computed, an invalid input, or a producer
    /// without temporal memory). Never inherited: each producer states its own; replay reads
    /// it to drive the stage exactly as the run did.
    pub learn: u32,
    /// Zero; keeps `tensors` 8-byte aligned.
    pub reserved: u32,
    /// The declared layout.
    pub tensors: [TensorDesc; MAX_TENSORS],
}

impl Default for FrameHeader {
    fn default() -> Self {
        Self {
            schema_version: 0,
            producer: 0,
            frame_id: 0,
            sensor_time_ns: 0,
            sim_time_ns: 0,
            publish_time_ns: 0,
            stage_start_ns: [0; STAGES],
            stage_end_ns: [0; STAGES],
            stage_publish_ns: [0; STAGES],
            validity: 0,
            n_tensors: 0,
            layout_id: 0,
            config_hash: 0,
            weights_hash: 0,
            ego: [0.0; 4],
            learn: 0,
            reserved: 0,
            tensors: [TensorDesc::default(); MAX_TENSORS],
        }
    }
}

impl FrameHeader {
    /// A fresh header for a message of `producer` about `frame_id`, on the wall clock
    /// (`sim_time_ns = sensor_time_ns`; a lockstep producer sets its simulation time).
    pub fn new(producer: Stage, frame_id: u64, sensor_time_ns: u64) -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            producer: producer as u32,
            frame_id,
            sensor_time_ns,
            sim_time_ns: sensor_time_ns,
            ..Self::default()
        }
    }

    /// The identity of the pipeline the sender belongs to.
    pub fn pipeline(&self) -> crate::PipelineId {
        crate::PipelineId {
            config: self.config_hash,
            weights: self.weights_hash,
        }
    }

    /// The validity flag.
    pub fn validity(&self) -> Validity {
        Validity(self.validity)
    }

    /// Whether the producer ran its temporal update on this frame (`learn == 1`).
    pub fn learned(&self) -> bool {
        self.learn == 1
    }

    /// The producing stage, if the index is known.
    pub fn producer(&self) -> Option<Stage> {
        Stage::from_index(self.producer as usize)
    }

    /// Copies the stamps, frame id, sensor and simulation time and ego pose of an upstream header (the trace
    /// of a frame travels with it), records the upstream producer's publish time in
    /// `stage_publish_ns`, and inherits its validity.
    pub fn inherit(&mut self, upstream: &FrameHeader) {
        self.frame_id = upstream.frame_id;
        self.sensor_time_ns = upstream.sensor_time_ns;
        self.sim_time_ns = upstream.sim_time_ns;
        self.ego = upstream.ego;
        for i in 0..STAGES {
            if upstream.stage_end_ns[i] != 0 {
                self.stage_start_ns[i] = upstream.stage_start_ns[i];
                self.stage_end_ns[i] = upstream.stage_end_ns[i];
            }
            if upstream.stage_publish_ns[i] != 0 {
                self.stage_publish_ns[i] = upstream.stage_publish_ns[i];
            }
        }
        if let Some(p) = upstream.producer()
            && upstream.publish_time_ns != 0
        {
            self.stage_publish_ns[p.index()] = upstream.publish_time_ns;
        }
        self.validity |= upstream.validity().inherited().0;
    }

    /// Processing time of `stage` (ns), if it ran.
    pub fn stage_duration_ns(&self, stage: Stage) -> Option<u64> {
        let (s, e) = (
            self.stage_start_ns[stage.index()],
            self.stage_end_ns[stage.index()],
        );
        (s != 0 && e >= s).then(|| e - s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inherit_carries_trace_and_validity() {
        let mut up = FrameHeader::new(Stage::Sensor, 7, 100);
        up.stage_start_ns[0] = 90;
        up.stage_end_ns[0] = 100;
        up.validity = Validity::STALE;
        assert_eq!(up.sim_time_ns, 100, "a fresh header is on the wall clock");
        up.sim_time_ns = 700_000_000;
        let mut h = FrameHeader::new(Stage::Perception, 0, 0);
        h.inherit(&up);
        assert_eq!((h.frame_id, h.sensor_time_ns), (7, 100));
        assert_eq!(h.sim_time_ns, 700_000_000);
        assert_eq!(h.stage_duration_ns(Stage::Sensor), Some(10));
        assert_eq!(h.stage_duration_ns(Stage::Perception), None);
        assert!(h.validity().has(Validity::STALE | Validity::INVALID_INPUT));
        assert_eq!(h.producer(), Some(Stage::Perception));
        // `learn` is the producer's own statement, never inherited.
        up.learn = 1;
        let mut d = FrameHeader::new(Stage::DrivePath, 0, 0);
        d.inherit(&up);
        assert!(up.learned() && !d.learned());
    }

    #[test]
    fn inherit_carries_every_upstream_publish_time() {
        let mut s = FrameHeader::new(Stage::Sensor, 3, 100);
        s.stage_end_ns[0] = 110;
        s.publish_time_ns = 111;
        let mut p = FrameHeader::new(Stage::Perception, 0, 0);
        p.inherit(&s);
        p.stage_end_ns[1] = 200;
        p.publish_time_ns = 201;
        let mut d = FrameHeader::new(Stage::DrivePath, 0, 0);
        d.inherit(&p);
        assert_eq!(d.stage_publish_ns[..3], [111, 201, 0]);
        // The producer's own publish time stays in `publish_time_ns` only.
        assert_eq!(p.stage_publish_ns[1], 0);
    }

    #[test]
    fn header_is_plain_old_data_of_stable_size() {
        // The header lives in shared memory; a size change is a schema change.
        assert_eq!(std::mem::size_of::<TensorDesc>(), 48);
        assert_eq!(std::mem::align_of::<FrameHeader>(), 8);
    }
}
