//! Cross-process correlation: a frame's path through the stages, from the header stamps.
//!
//! Every message header carries the start and end stamps and the publish times of every stage
//! the frame went through (`FrameHeader::inherit` copies them downstream), and the publish time
//! of its own producer: one header (control's command) is enough to split every upstream
//! stage. A [`FrameRecord`] gathers them; merging the headers of several topics of the same
//! frame fills what one header lacks. [`FrameRecord::breakdown`] then splits the frame's
//! latency per stage:
//!
//! * queueing: publish of the upstream stage → start of this stage (transport through shared
//!   memory, waiting in the subscriber queue and for the wake-up);
//! * compute: start → end of this stage;
//! * transport: end of this stage → its publish (loan, copy out, `send`).
//!
//! The pipeline is a chain (sensor → perception → drive path → longitudinal → control →
//! vehicle); a stage's upstream is the closest earlier stage that ran for the frame.

use aligndrive_contracts::{FrameHeader, STAGES, Stage};

/// The stamps of one frame across every stage (CLOCK_MONOTONIC ns; 0 = unknown).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct FrameRecord {
    /// Camera frame id.
    pub frame_id: u64,
    /// Capture time of the frame.
    pub sensor_time_ns: u64,
    /// Start of each stage's work, indexed by [`Stage`].
    pub stage_start_ns: [u64; STAGES],
    /// End of each stage's work, indexed by [`Stage`].
    pub stage_end_ns: [u64; STAGES],
    /// Publish time of each stage's output, indexed by [`Stage`].
    pub publish_ns: [u64; STAGES],
    /// Union of the validity bits of the merged headers.
    pub validity: u32,
}

/// Latency split of one stage of one frame (ns); `None` where a stamp is missing or the
/// stamps are out of order.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct StageBreakdown {
    /// The stage has start and end stamps.
    pub ran: bool,
    /// Upstream publish → start.
    pub queue_ns: Option<u64>,
    /// Start → end.
    pub compute_ns: Option<u64>,
    /// End → publish.
    pub transport_ns: Option<u64>,
}

/// Latency split of one frame.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct FrameBreakdown {
    /// Camera frame id.
    pub frame_id: u64,
    /// Per stage, indexed by [`Stage`].
    pub stages: [StageBreakdown; STAGES],
    /// Sensor time → end of control (the command); `None` if control did not run or its stamps
    /// are inverted.
    pub end_to_end_ns: Option<u64>,
}

impl FrameRecord {
    /// The record of one header: all its stage stamps and its producer's publish time.
    pub fn from_header(h: &FrameHeader) -> Self {
        let mut r = Self {
            frame_id: h.frame_id,
            sensor_time_ns: h.sensor_time_ns,
            ..Self::default()
        };
        r.merge(h);
        r
    }

    /// Adds another header of the same frame (another topic, or a later stage): fills the
    /// stamps and upstream publish times still unknown, and sets the producer's publish time.
    /// Returns false (and changes nothing) if the header belongs to another frame.
    pub fn merge(&mut self, h: &FrameHeader) -> bool {
        if h.frame_id != self.frame_id {
            return false;
        }
        self.absorb(&FrameRecord {
            frame_id: h.frame_id,
            sensor_time_ns: h.sensor_time_ns,
            stage_start_ns: h.stage_start_ns,
            stage_end_ns: h.stage_end_ns,
            publish_ns: h.stage_publish_ns,
            validity: 0,
        });
        if let Some(p) = h.producer()
            && h.publish_time_ns != 0
        {
            self.publish_ns[p.index()] = h.publish_time_ns;
        }
        self.validity |= h.validity;
        true
    }

    /// Adds what another record of the same frame knows: the capture time and the stamps and
    /// publish times still unknown here, and its validity bits (the frame id is not checked).
    pub fn absorb(&mut self, from: &FrameRecord) {
        if self.sensor_time_ns == 0 {
            self.sensor_time_ns = from.sensor_time_ns;
        }
        for i in 0..STAGES {
            if self.stage_end_ns[i] == 0 && from.stage_end_ns[i] != 0 {
                self.stage_start_ns[i] = from.stage_start_ns[i];
                self.stage_end_ns[i] = from.stage_end_ns[i];
            }
            if self.publish_ns[i] == 0 {
                self.publish_ns[i] = from.publish_ns[i];
            }
        }
        self.validity |= from.validity;
    }

    /// Whether `stage` has both stamps.
    pub fn ran(&self, stage: Stage) -> bool {
        self.stage_start_ns[stage.index()] != 0 && self.stage_end_ns[stage.index()] != 0
    }

    /// Start → end of `stage` (ns); `None` if it did not run or the stamps are inverted.
    pub fn compute_ns(&self, stage: Stage) -> Option<u64> {
        let i = stage.index();
        self.ran(stage)
            .then(|| self.stage_end_ns[i].checked_sub(self.stage_start_ns[i]))
            .flatten()
    }

    /// The closest earlier stage that ran for this frame.
    pub fn upstream_of(&self, stage: Stage) -> Option<Stage> {
        Stage::ALL[..stage.index()]
            .iter()
            .rev()
            .copied()
            .find(|s| self.ran(*s))
    }

    /// Splits the frame's latency per stage.
    pub fn breakdown(&self) -> FrameBreakdown {
        let mut out = FrameBreakdown {
            frame_id: self.frame_id,
            ..FrameBreakdown::default()
        };
        for stage in Stage::ALL {
            let i = stage.index();
            if !self.ran(stage) {
                continue;
            }
            let queue_ns = self.upstream_of(stage).and_then(|up| {
                let published = self.publish_ns[up.index()];
                (published != 0)
                    .then(|| self.stage_start_ns[i].checked_sub(published))
                    .flatten()
            });
            let transport_ns = (self.publish_ns[i] != 0)
                .then(|| self.publish_ns[i].checked_sub(self.stage_end_ns[i]))
                .flatten();
            out.stages[i] = StageBreakdown {
                ran: true,
                queue_ns,
                compute_ns: self.compute_ns(stage),
                transport_ns,
            };
        }
        let control = Stage::Control.index();
        out.end_to_end_ns = (self.compute_ns(Stage::Control).is_some() && self.sensor_time_ns != 0)
            .then(|| self.stage_end_ns[control].checked_sub(self.sensor_time_ns))
            .flatten();
        out
    }

    /// Earliest non-zero stamp of the record (ns), if any.
    pub fn earliest_ns(&self) -> Option<u64> {
        std::iter::once(self.sensor_time_ns)
            .chain(self.stage_start_ns)
            .chain(self.stage_end_ns)
            .chain(self.publish_ns)
            .filter(|t| *t != 0)
            .min()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One frame through all six stages: stage i starts at 1000·(i+1) + 100, runs 200·(i+1) ns
    /// and publishes 10 ns after its end.
    pub(crate) fn frame(frame_id: u64) -> Vec<FrameHeader> {
        let mut headers = Vec::new();
        let mut up: Option<FrameHeader> = None;
        for s in Stage::ALL {
            let i = s.index() as u64;
            let mut h = FrameHeader::new(s, frame_id, 1000);
            if let Some(u) = &up {
                h.inherit(u);
            }
            h.stage_start_ns[s.index()] = 1000 * (i + 1) + 100;
            h.stage_end_ns[s.index()] = 1000 * (i + 1) + 100 + 200 * (i + 1);
            h.publish_time_ns = h.stage_end_ns[s.index()] + 10;
            up = Some(h);
            headers.push(h);
        }
        headers
    }

    #[test]
    fn breakdown_of_a_full_frame() {
        let hs = frame(3);
        let mut r = FrameRecord::from_header(&hs[5]);
        // The vehicle's header carries every stamp and every publish time.
        assert!(Stage::ALL.iter().all(|s| r.ran(*s)));
        assert!(r.publish_ns.iter().all(|p| *p != 0));
        let alone = r;
        for h in &hs[..5] {
            assert!(r.merge(h));
        }
        assert_eq!(r, alone, "the other headers add nothing");
        let b = r.breakdown();
        assert_eq!(b.frame_id, 3);
        // Sensor: no upstream.
        assert_eq!(b.stages[0].queue_ns, None);
        assert_eq!(b.stages[0].compute_ns, Some(200));
        assert_eq!(b.stages[0].transport_ns, Some(10));
        // Perception starts at 2100; sensor published at 1310.
        assert_eq!(b.stages[1].queue_ns, Some(2100 - 1310));
        assert_eq!(b.stages[1].compute_ns, Some(400));
        // Control ends at 5100 + 1000; the sensor time is 1000.
        assert_eq!(b.end_to_end_ns, Some(6100 - 1000));
    }

    #[test]
    fn missing_and_inverted_stamps_give_none() {
        let hs = frame(1);
        let mut r = FrameRecord::from_header(&hs[5]);
        // Drive path did not run: longitudinal's upstream is perception.
        r.stage_start_ns[2] = 0;
        r.stage_end_ns[2] = 0;
        assert_eq!(r.upstream_of(Stage::Longitudinal), Some(Stage::Perception));
        r.publish_ns[1] = 2600;
        assert_eq!(r.breakdown().stages[3].queue_ns, Some(4100 - 2600));
        assert!(!r.breakdown().stages[2].ran);
        // End before start.
        r.stage_end_ns[4] = r.stage_start_ns[4] - 1;
        let b = r.breakdown();
        assert_eq!(b.stages[4].compute_ns, None);
        assert_eq!(b.end_to_end_ns, None);
    }

    #[test]
    fn merge_rejects_other_frames() {
        let mut r = FrameRecord::from_header(&frame(1)[0]);
        let before = r;
        assert!(!r.merge(&frame(2)[1]));
        assert_eq!(r, before);
        assert_eq!(r.earliest_ns(), Some(1000));
    }
}
