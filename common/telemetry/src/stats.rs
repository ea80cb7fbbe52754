//! Online tail statistics over a sliding window of frames.
//!
//! [`StatsWindow`] keeps, per stage and per [`Metric`], the last `capacity` samples in a ring
//! allocated once at construction; recording and summarising never allocate. The summary is a
//! [`StatsTable`], a `#[repr(C)]` plain-old-data struct that can be published on a topic as is.

use aligndrive_contracts::{STAGES, Stage};
use iceoryx2::prelude::ZeroCopySend;

use crate::FrameRecord;

/// p50/p99/max of one latency over the window (ns); all 0 when `count` is 0.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("aligndrive::StageStats::v1")]
pub struct StageStats {
    /// Median (nearest rank).
    pub p50_ns: u64,
    /// 99th percentile (nearest rank).
    pub p99_ns: u64,
    /// Maximum over the window.
    pub max_ns: u64,
    /// Samples in the window.
    pub count: u64,
}

/// The per-stage latency statistics of the window, ready to publish.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("aligndrive::StatsTable::v1")]
pub struct StatsTable {
    /// Upstream publish → start, indexed by [`Stage`].
    pub queue: [StageStats; STAGES],
    /// Start → end, indexed by [`Stage`].
    pub compute: [StageStats; STAGES],
    /// End → publish, indexed by [`Stage`].
    pub transport: [StageStats; STAGES],
    /// Sensor time → end of control.
    pub end_to_end: StageStats,
    /// Frames recorded since construction.
    pub frames: u64,
    /// Window capacity (frames).
    pub window: u64,
}

impl StatsTable {
    /// The statistics of `metric` for `stage`.
    pub fn get(&self, metric: Metric, stage: Stage) -> &StageStats {
        match metric {
            Metric::Queue => &self.queue[stage.index()],
            Metric::Compute => &self.compute[stage.index()],
            Metric::Transport => &self.transport[stage.index()],
        }
    }
}

/// Which per-stage latency.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Metric {
    /// Upstream publish → start.
    Queue = 0,
    /// Start → end.
    Compute = 1,
    /// End → publish.
    Transport = 2,
}

/// The percentile engine of every table of the project: the nearest-rank `q` quantile
/// (0..=1) of `samples`, exact (the value at rank ⌈q·n⌉, 1-based; no interpolation, no
/// buckets). Reorders `samples` (selection, O(n)); 0 for an empty slice.
pub fn nearest_rank(samples: &mut [u64], q: f64) -> u64 {
    let n = samples.len();
    if n == 0 {
        return 0;
    }
    let rank = ((q.clamp(0.0, 1.0) * n as f64).ceil() as usize).clamp(1, n) - 1;
    *samples.select_nth_unstable(rank).1
}

const METRICS: usize = 3;
/// Rings: one per (metric, stage), then end-to-end.
const RINGS: usize = METRICS * STAGES + 1;
const E2E: usize = METRICS * STAGES;

#[derive(Debug)]
struct Ring {
    buf: Box<[u64]>,
    len: usize,
    next: usize,
}

impl Ring {
    fn new(capacity: usize) -> Self {
        Self {
            buf: vec![0; capacity].into_boxed_slice(),
            len: 0,
            next: 0,
        }
    }

    fn push(&mut self, v: u64) {
        self.buf[self.next] = v;
        self.next = (self.next + 1) % self.buf.len();
        self.len = (self.len + 1).min(self.buf.len());
    }

    /// Nearest-rank quantiles, using `scratch` (at least as long as the ring).
    fn summarise(&self, scratch: &mut [u64]) -> StageStats {
        let n = self.len;
        if n == 0 {
            return StageStats::default();
        }
        let s = &mut scratch[..n];
        s.copy_from_slice(&self.buf[..n]);
        let p50 = nearest_rank(s, 0.50);
        let p99 = nearest_rank(s, 0.99);
        let max = s.iter().copied().max().unwrap_or(0);
        StageStats {
            p50_ns: p50,
            p99_ns: p99,
            max_ns: max,
            count: n as u64,
        }
    }
}

/// Sliding-window statistics per stage; allocates only in [`StatsWindow::new`].
#[derive(Debug)]
pub struct StatsWindow {
    rings: [Ring; RINGS],
    scratch: Box<[u64]>,
    frames: u64,
}

impl StatsWindow {
    /// A window over the last `capacity` samples of each latency (at least 1).
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self {
            rings: std::array::from_fn(|_| Ring::new(capacity)),
            scratch: vec![0; capacity].into_boxed_slice(),
            frames: 0,
        }
    }

    /// Window capacity.
    pub fn capacity(&self) -> usize {
        self.scratch.len()
    }

    /// Records one sample of `metric` for `stage`.
    pub fn record(&mut self, metric: Metric, stage: Stage, ns: u64) {
        self.rings[metric as usize * STAGES + stage.index()].push(ns);
    }

    /// Records one sample of the end-to-end latency.
    pub fn record_end_to_end(&mut self, ns: u64) {
        self.rings[E2E].push(ns);
    }

    /// Records every latency of one frame that its stamps allow.
    pub fn record_frame(&mut self, frame: &FrameRecord) {
        let b = frame.breakdown();
        for stage in Stage::ALL {
            let s = &b.stages[stage.index()];
            if let Some(v) = s.queue_ns {
                self.record(Metric::Queue, stage, v);
            }
            if let Some(v) = s.compute_ns {
                self.record(Metric::Compute, stage, v);
            }
            if let Some(v) = s.transport_ns {
                self.record(Metric::Transport, stage, v);
            }
        }
        if let Some(v) = b.end_to_end_ns {
            self.record_end_to_end(v);
        }
        self.frames += 1;
    }

    /// The statistics of the window.
    pub fn table(&mut self) -> StatsTable {
        let mut t = StatsTable {
            frames: self.frames,
            window: self.capacity() as u64,
            ..StatsTable::default()
        };
        for stage in Stage::ALL {
            let i = stage.index();
            t.queue[i] = self.rings[i].summarise(&mut self.scratch);
            t.compute[i] = self.rings[STAGES + i].summarise(&mut self.scratch);
            t.transport[i] = self.rings[2 * STAGES + i].summarise(&mut self.scratch);
        }
        t.end_to_end = self.rings[E2E].summarise(&mut self.scratch);
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_nearest_rank_over_the_window() {
        let mut w = StatsWindow::new(100);
        for v in 1..=100 {
            w.record(Metric::Compute, Stage::Perception, v);
        }
        let s = w.table().compute[Stage::Perception.index()];
        assert_eq!(
            s,
            StageStats {
                p50_ns: 50,
                p99_ns: 99,
                max_ns: 100,
                count: 100
            }
        );
        // 50 more samples of 1000 push out 1..=50: the window holds 51..=100 and 50 × 1000.
        for _ in 0..50 {
            w.record(Metric::Compute, Stage::Perception, 1000);
        }
        let s = w.table().compute[Stage::Perception.index()];
        assert_eq!(
            (s.p50_ns, s.p99_ns, s.max_ns, s.count),
            (100, 1000, 1000, 100)
        );
        // Other stages untouched.
        assert_eq!(w.table().compute[0], StageStats::default());
    }

    #[test]
    fn max_is_of_the_window_not_of_all_time() {
        let mut w = StatsWindow::new(3);
        for v in [900, 1, 2, 3] {
            w.record(Metric::Queue, Stage::Control, v);
        }
        assert_eq!(w.table().get(Metric::Queue, Stage::Control).max_ns, 3);
    }

    #[test]
    fn record_frame_fills_every_metric() {
        let mut r = FrameRecord {
            frame_id: 1,
            sensor_time_ns: 100,
            ..FrameRecord::default()
        };
        for (i, s) in Stage::ALL.into_iter().enumerate() {
            let t = 1000 * (i as u64 + 1);
            r.stage_start_ns[s.index()] = t;
            r.stage_end_ns[s.index()] = t + 300;
            r.publish_ns[s.index()] = t + 310;
        }
        let mut w = StatsWindow::new(8);
        w.record_frame(&r);
        let t = w.table();
        assert_eq!(t.frames, 1);
        assert_eq!(t.compute[3].p99_ns, 300);
        assert_eq!(t.transport[3].max_ns, 10);
        assert_eq!(t.queue[1].p50_ns, 2000 - 1310);
        assert_eq!(t.queue[0].count, 0);
        assert_eq!(t.end_to_end.max_ns, 5300 - 100);
    }

    #[test]
    fn stats_table_is_plain_old_data() {
        // 19 × 32 bytes + 2 × 8: a layout change is a schema change of the topic.
        assert_eq!(std::mem::size_of::<StatsTable>(), 19 * 32 + 16);
    }
}
