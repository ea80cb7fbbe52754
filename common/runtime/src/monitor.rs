//! Per-input monitoring (openpilot SubMaster style, plus a data-age deadline): alive, rate,
//! valid, stale, producer dead; and validity propagation.

use aligndrive_contracts::messages::InputHealth;
use aligndrive_contracts::{FrameHeader, PipelineId, Stage, TopicQos, Validity};

/// Monitors one input of a stage.
#[derive(Debug, Clone)]
pub struct InputMonitor {
    producer: Stage,
    /// The consumer's own pipeline identity: a sample carrying another is rejected.
    identity: PipelineId,
    /// Whether the first foreign sample was logged (once per input, not per sample).
    foreign_logged: bool,
    expected_hz: f32,
    deadline_ns: u64,
    max_age_ns: u64,
    last_arrival_ns: Option<u64>,
    /// Arrival of the last sample this consumer accepted (liveness counts only those).
    last_good_ns: Option<u64>,
    /// What `last_good_ns`, `last_sensor_ns` and `missed` were before the newest arrival,
    /// restored when its payload check rejects it.
    before_arrival: (Option<u64>, u64, bool),
    last_sensor_ns: u64,
    last_validity: Validity,
    last_age_ns: u64,
    rate_hz: f32,
    /// Start of the current rate window and the arrivals in it.
    rate_window: (u64, u64),
    received: u64,
    deadline_misses: u64,
    last_miss_ns: u64,
    missed: bool,
    producer_dead: bool,
    last_frame_id: Option<u64>,
    last_publish_ns: u64,
    rejected: u64,
    last_rejected_ns: u64,
    last_rejected_reason: u32,
}

/// A sensor time later than now by more than this is a future stamp (every process reads the
/// one CLOCK_MONOTONIC, so only a skewed producer clock gets there).
pub const FUTURE_TOLERANCE_NS: u64 = 1_000_000;

/// Shortest window over which an input's arrival rate is measured (1 s).
const RATE_WINDOW_NS: u64 = 1_000_000_000;

/// Reasons that make a consumer reject a sample (count it, report it, not use it).
pub const REJECT_BITS: u32 = Validity::NON_FINITE
    | Validity::BAD_SHAPE
    | Validity::OUT_OF_RANGE
    | Validity::STALE
    | Validity::FUTURE_STAMP
    | Validity::SCHEMA_MISMATCH
    | Validity::FOREIGN_PIPELINE
    | Validity::REPEATED_FRAME;

impl InputMonitor {
    /// A monitor for an input produced by `producer` at `expected_hz` with the topic's QoS,
    /// in a consumer of pipeline `identity` (its `Ipc::identity`): samples whose header
    /// carries another configuration or weights hash are rejected.
    pub fn new(producer: Stage, expected_hz: f32, qos: &TopicQos, identity: PipelineId) -> Self {
        Self {
            producer,
            identity,
            foreign_logged: false,
            expected_hz,
            deadline_ns: qos.deadline.map_or(u64::MAX, |d| d.as_nanos() as u64),
            max_age_ns: qos.max_age.map_or(u64::MAX, |d| d.as_nanos() as u64),
            last_arrival_ns: None,
            last_good_ns: None,
            before_arrival: (None, 0, false),
            last_sensor_ns: 0,
            last_validity: Validity(Validity::MISSING_INPUT),
            last_age_ns: 0,
            rate_hz: 0.0,
            rate_window: (0, 0),
            received: 0,
            deadline_misses: 0,
            last_miss_ns: 0,
            missed: false,
            producer_dead: false,
            last_frame_id: None,
            last_publish_ns: 0,
            rejected: 0,
            last_rejected_ns: 0,
            last_rejected_reason: 0,
        }
    }

    /// Whether `header` repeats the frame id of the last arrival (a duplicate, or a frozen
    /// producer). Only frame-driven topics carry one frame per id; call it before
    /// [`InputMonitor::on_arrival`] and ignore the sample when true (it is counted as
    /// rejected).
    pub fn is_repeat(&mut self, now_ns: u64, header: &FrameHeader) -> bool {
        let repeat = self.last_frame_id == Some(header.frame_id);
        if repeat {
            self.count_rejection(now_ns, Validity::REPEATED_FRAME);
        }
        repeat
    }

    /// Whether `header` is the last arrival sent again (same frame id and publish time: a
    /// duplicate, or a frozen producer). For fixed-rate topics whose frame id legitimately
    /// repeats (commands carry their plan's, vehicle states their command's); call it before
    /// [`InputMonitor::on_arrival`] and ignore the sample when true (counted as rejected).
    pub fn is_resend(&mut self, now_ns: u64, header: &FrameHeader) -> bool {
        let resend = self.last_arrival_ns.is_some()
            && self.last_frame_id == Some(header.frame_id)
            && self.last_publish_ns == header.publish_time_ns;
        if resend {
            self.count_rejection(now_ns, Validity::REPEATED_FRAME);
        }
        resend
    }

    fn count_rejection(&mut self, now_ns: u64, bits: u32) {
        self.rejected += 1;
        self.last_rejected_ns = now_ns;
        self.last_rejected_reason = bits;
    }

    /// Samples rejected so far.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Records an arrival; returns the validity this input contributes to an output computed
    /// from it now (the producer's flag inherited, plus `STALE` when too old).
    ///
    /// Only an accepted sample (no reason of this consumer's own: stale, future stamp, schema,
    /// and no rejection by a later [`InputMonitor::flag_last`]) refreshes the liveness and the
    /// data age: a producer sending bad samples is as late as a silent one.
    pub fn on_arrival(&mut self, now_ns: u64, header: &FrameHeader) -> Validity {
        // The rate is arrivals per window of at least RATE_WINDOW_NS (or 8 periods of a slow
        // input), not an average of 1 / gap: two samples a microsecond apart (a command on a
        // plan and one on the tick) are two arrivals, not a 10^6 Hz rate.
        let (start, n) = self.rate_window;
        if self.last_arrival_ns.is_none() {
            self.rate_window = (now_ns, 0);
        } else {
            let n = n + 1;
            let span = now_ns.saturating_sub(start);
            let window = RATE_WINDOW_NS.max((8.0e9 / self.expected_hz.max(1e-3)) as u64);
            if span >= window {
                self.rate_hz = (n as f64 / (span as f64 * 1e-9)) as f32;
                self.rate_window = (now_ns, 0);
            } else {
                self.rate_window = (start, n);
            }
        }
        self.last_arrival_ns = Some(now_ns);
        self.last_frame_id = Some(header.frame_id);
        self.last_publish_ns = header.publish_time_ns;
        self.received += 1;
        self.producer_dead = false;
        self.before_arrival = (self.last_good_ns, self.last_sensor_ns, self.missed);
        let mut v = header.validity().inherited();
        if header.schema_version != aligndrive_contracts::SCHEMA_VERSION {
            v.set(Validity::SCHEMA_MISMATCH);
        } else if header.pipeline() != self.identity {
            v.set(Validity::FOREIGN_PIPELINE);
            if !self.foreign_logged {
                self.foreign_logged = true;
                tracing::error!(
                    producer = %self.producer,
                    sample = %header.pipeline(),
                    own = %self.identity,
                    "rejecting samples from another pipeline: the {} sample carries another \
                     configuration or weights hash than this process; every process of a \
                     pipeline must run the same configuration and weights (stop the stray \
                     process, or give one of the pipelines its own runtime.service_prefix)",
                    self.producer
                );
            }
        }
        self.last_age_ns = now_ns.saturating_sub(header.sensor_time_ns);
        if self.last_age_ns > self.max_age_ns {
            v.set(Validity::STALE);
        }
        if header.sensor_time_ns > now_ns.saturating_add(FUTURE_TOLERANCE_NS) {
            v.set(Validity::FUTURE_STAMP);
        }
        let own = v.0 & REJECT_BITS & !header.validity;
        if own != 0 {
            self.count_rejection(now_ns, own);
        } else {
            self.last_good_ns = Some(now_ns);
            self.last_sensor_ns = header.sensor_time_ns;
            self.missed = false;
        }
        self.last_validity = v;
        v
    }

    /// Adds reasons found while checking the payload (bad shape, non-finite, out of range);
    /// a rejection reason is counted, and the sample no longer counts as an arrival for the
    /// liveness and the data age.
    pub fn flag_last(&mut self, bits: u32) {
        if bits & REJECT_BITS & !self.last_validity.0 != 0 {
            let t = self.last_arrival_ns.unwrap_or(0);
            self.count_rejection(t, bits & REJECT_BITS);
        }
        if bits & REJECT_BITS != 0 {
            (self.last_good_ns, self.last_sensor_ns, self.missed) = self.before_arrival;
        }
        self.last_validity.set(bits);
    }

    /// Records a missed arrival deadline.
    pub fn on_deadline_miss(&mut self, now_ns: u64) {
        self.missed = true;
        self.deadline_misses += 1;
        self.last_miss_ns = now_ns;
    }

    /// Records that the producer died.
    pub fn on_producer_dead(&mut self) {
        self.producer_dead = true;
    }

    /// Records that a producer (re)appeared.
    pub fn on_producer_created(&mut self) {
        self.producer_dead = false;
    }

    /// Whether an accepted message came within the deadline.
    pub fn alive(&self, now_ns: u64) -> bool {
        !self.producer_dead
            && !self.missed
            && self
                .last_good_ns
                .is_some_and(|t| now_ns.saturating_sub(t) <= self.deadline_ns)
    }

    /// Validity of the newest message as of `now` (what a consumer that uses it now gets):
    /// missing, late (no accepted message within the deadline), stale (the last accepted one
    /// is too old by now), dead, plus the reasons of the newest arrival.
    pub fn status(&self, now_ns: u64) -> Validity {
        if self.last_arrival_ns.is_none() {
            return Validity(Validity::MISSING_INPUT);
        }
        let mut v = self.last_validity;
        match self.last_good_ns {
            None => v.set(Validity::MISSING_INPUT),
            Some(t) => {
                if self.missed || now_ns.saturating_sub(t) > self.deadline_ns {
                    v.set(Validity::LATE);
                }
                if now_ns.saturating_sub(self.last_sensor_ns) > self.max_age_ns {
                    v.set(Validity::STALE);
                }
            }
        }
        if self.producer_dead {
            v.set(Validity::PRODUCER_DEAD);
        }
        v
    }

    /// The arrival deadline (ns; `u64::MAX` when none).
    pub fn deadline_ns(&self) -> u64 {
        self.deadline_ns
    }

    /// Deadline misses so far.
    pub fn deadline_misses(&self) -> u64 {
        self.deadline_misses
    }

    /// Time of the last deadline miss (ns, 0 = never).
    pub fn last_miss_ns(&self) -> u64 {
        self.last_miss_ns
    }

    /// The producing stage.
    pub fn producer(&self) -> Stage {
        self.producer
    }

    /// The shared-memory health row.
    pub fn health(&self, now_ns: u64) -> InputHealth {
        let r = self.rate_hz / self.expected_hz.max(1e-6);
        InputHealth {
            producer: self.producer as u32,
            alive: u32::from(self.alive(now_ns)),
            valid: u32::from(self.status(now_ns).is_valid()),
            freq_ok: u32::from((0.8..=1.2).contains(&r)),
            rate_hz: self.rate_hz,
            age_ms: self.last_age_ns as f32 * 1e-6,
            received: self.received,
            deadline_misses: self.deadline_misses,
            rejected: self.rejected,
            last_rejected_ns: self.last_rejected_ns,
            last_rejected_reason: self.last_rejected_reason,
            _pad: 0,
        }
    }
}

/// The validity of an output computed from these inputs: the union of their reasons.
pub fn propagate(inputs: &[Validity]) -> Validity {
    Validity(inputs.iter().fold(0, |a, v| a | v.0))
}

/// Whether every float's magnitude is at most `bound` (NaN passes: check finiteness first).
pub fn all_within(xs: &[f32], bound: f32) -> bool {
    xs.iter().fold(0.0f32, |m, x| m.max(x.abs())) <= bound
}

/// Whether every float is finite. One branch-free pass (`x · 0` is NaN exactly for NaN and
/// ±∞, and NaN survives the sum), so it vectorises: ~10 GB/s, cheap next to any model stage.
pub fn all_finite(xs: &[f32]) -> bool {
    const LANES: usize = 16;
    let mut acc = [0.0f32; LANES];
    let chunks = xs.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, x) in acc.iter_mut().zip(c) {
            *a += x * 0.0;
        }
    }
    let tail: f32 = rest.iter().map(|x| x * 0.0).sum();
    (acc.iter().sum::<f32>() + tail) == 0.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_testkit::qos::monitor_qos;

    fn qos() -> TopicQos {
        monitor_qos(100, 200)
    }
    const MS: u64 = 1_000_000;

    #[test]
    fn missing_then_alive_then_late_then_stale_then_dead() {
        let mut m = InputMonitor::new(Stage::Longitudinal, 10.0, &qos(), PipelineId::default());
        assert!(m.status(0).has(Validity::MISSING_INPUT));
        let h = FrameHeader::new(Stage::Longitudinal, 1, 1000 * MS);
        assert!(m.on_arrival(1050 * MS, &h).is_valid());
        assert!(m.alive(1060 * MS));
        assert!(m.status(1100 * MS).is_valid());
        assert!(m.status(1160 * MS).has(Validity::LATE));
        assert!(m.status(1210 * MS).has(Validity::STALE));
        m.on_deadline_miss(1150 * MS);
        assert!(!m.alive(1150 * MS) && m.deadline_misses() == 1);
        m.on_producer_dead();
        assert!(m.status(1150 * MS).has(Validity::PRODUCER_DEAD));
        // A fresh message clears late and dead.
        let h2 = FrameHeader::new(Stage::Longitudinal, 2, 1300 * MS);
        assert!(m.on_arrival(1310 * MS, &h2).is_valid());
        assert!(m.status(1320 * MS).is_valid());
    }

    #[test]
    fn old_or_invalid_arrivals_are_flagged() {
        let mut m = InputMonitor::new(Stage::Perception, 10.0, &qos(), PipelineId::default());
        let old = FrameHeader::new(Stage::Perception, 1, 0);
        assert!(m.on_arrival(500 * MS, &old).has(Validity::STALE));
        let mut bad = FrameHeader::new(Stage::Perception, 2, 500 * MS);
        bad.validity = Validity::NON_FINITE;
        let v = m.on_arrival(510 * MS, &bad);
        assert!(v.has(Validity::NON_FINITE | Validity::INVALID_INPUT));
        assert_eq!(
            propagate(&[Validity::VALID, v, Validity(Validity::LATE)]).0,
            v.0 | Validity::LATE
        );
        assert!(all_finite(&[1.0, 2.0]) && !all_finite(&[1.0, f32::NAN]));
        let mut big = vec![f32::MAX; 1000];
        assert!(all_finite(&big));
        big[517] = f32::NEG_INFINITY;
        assert!(!all_finite(&big));
        big[517] = 0.0;
        big[999] = f32::NAN;
        assert!(!all_finite(&big));
    }

    #[test]
    fn rejected_samples_do_not_keep_an_input_alive() {
        let mut m = InputMonitor::new(Stage::Vehicle, 10.0, &qos(), PipelineId::default());
        let good = |id, t| FrameHeader::new(Stage::Vehicle, id, t);
        assert!(m.on_arrival(1000 * MS, &good(1, 1000 * MS)).is_valid());
        // A stream of non-finite samples: each is rejected, and after the deadline since the
        // last accepted one the input is late although samples keep coming.
        for k in 1..=5u64 {
            let t = (1000 + 30 * k) * MS;
            m.on_arrival(t, &good(1 + k, t));
            m.flag_last(Validity::NON_FINITE);
        }
        let now = 1150 * MS;
        let s = m.status(now);
        assert!(
            s.has(Validity::NON_FINITE | Validity::LATE),
            "{}",
            s.describe()
        );
        assert!(!m.alive(now));
        assert_eq!(m.rejected(), 5);
        // Future stamps never refresh the data age either.
        let mut f = good(9, 5000 * MS);
        f.publish_time_ns = 1160 * MS;
        assert!(m.on_arrival(1160 * MS, &f).has(Validity::FUTURE_STAMP));
        assert!(m.status(1210 * MS).has(Validity::STALE));
        // A wrong schema is rejected the same way.
        let mut w = good(10, 1220 * MS);
        w.schema_version += 1;
        assert!(m.on_arrival(1220 * MS, &w).has(Validity::SCHEMA_MISMATCH));
        assert!(!m.alive(1220 * MS));
        // The first good sample again: alive and valid.
        assert!(m.on_arrival(1230 * MS, &good(11, 1230 * MS)).is_valid());
        assert!(m.status(1240 * MS).is_valid() && m.alive(1240 * MS));
        // Only rejected samples ever: missing, not valid.
        let mut n = InputMonitor::new(Stage::Vehicle, 10.0, &qos(), PipelineId::default());
        n.on_arrival(0, &good(1, 0));
        n.flag_last(Validity::OUT_OF_RANGE);
        assert!(
            n.status(MS)
                .has(Validity::MISSING_INPUT | Validity::OUT_OF_RANGE)
        );
    }

    #[test]
    fn samples_of_another_pipeline_are_rejected() {
        let own = PipelineId {
            config: 0x11,
            weights: 0x22,
        };
        let mut m = InputMonitor::new(Stage::Longitudinal, 10.0, &qos(), own);
        let mut h = FrameHeader::new(Stage::Longitudinal, 1, 1000 * MS);
        (h.config_hash, h.weights_hash) = (0x11, 0x22);
        assert!(m.on_arrival(1000 * MS, &h).is_valid());
        // Another configuration, then other weights: rejected, counted, not alive by them.
        for (k, (c, w)) in [(0x12, 0x22), (0x11, 0x23)].into_iter().enumerate() {
            let t = (1030 + 30 * k as u64) * MS;
            let mut f = FrameHeader::new(Stage::Longitudinal, 2 + k as u64, t);
            (f.config_hash, f.weights_hash) = (c, w);
            assert!(m.on_arrival(t, &f).has(Validity::FOREIGN_PIPELINE));
        }
        assert_eq!(m.rejected(), 2);
        assert!(
            !m.alive(1150 * MS),
            "foreign samples do not refresh the deadline"
        );
        assert_eq!(
            Validity(Validity::FOREIGN_PIPELINE).describe(),
            "foreign_pipeline"
        );
    }

    #[test]
    fn rate_is_estimated() {
        let mut m = InputMonitor::new(Stage::Sensor, 10.0, &qos(), PipelineId::default());
        for i in 0..20u64 {
            let h = FrameHeader::new(Stage::Sensor, i, i * 100 * MS);
            m.on_arrival(i * 100 * MS, &h);
        }
        let h = m.health(1900 * MS);
        assert!((h.rate_hz - 10.0).abs() < 0.1, "{}", h.rate_hz);
        assert_eq!((h.alive, h.valid, h.freq_ok), (1, 1, 1));
    }

    #[test]
    fn bursts_do_not_inflate_the_rate() {
        // 20 Hz, but every second command comes 1 µs after the previous one (control sends
        // on a plan and on its tick): 20 arrivals per second, not 10^6 Hz.
        let mut m = InputMonitor::new(Stage::Control, 20.0, &qos(), PipelineId::default());
        let mut t = 0u64;
        for i in 0..60u64 {
            t += if i % 2 == 0 { 100 * MS - 1000 } else { 1000 };
            let mut h = FrameHeader::new(Stage::Control, i, t);
            h.publish_time_ns = t;
            m.on_arrival(t, &h);
        }
        let r = m.health(t).rate_hz;
        assert!((r - 20.0).abs() < 1.5, "{r}");
    }
}
