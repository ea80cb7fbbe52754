//! Latency statistics of one process (its health report, the benchmarks): the last `window`
//! samples in a ring allocated once, quantiles by the project's one percentile engine
//! ([`aligndrive_telemetry::nearest_rank`], exact nearest rank over the window); count, mean
//! and maximum over the whole run. Recording never allocates.

use aligndrive_contracts::messages::LatencySummary;

/// Samples kept by [`LatencyStats::default`].
pub const DEFAULT_WINDOW: usize = 1024;

/// Latencies (ns): exact nearest-rank quantiles over the last `window` samples.
#[derive(Debug, Clone)]
pub struct LatencyStats {
    ring: Box<[u64]>,
    len: usize,
    next: usize,
    scratch: Box<[u64]>,
    count: u64,
    max_ns: u64,
    sum_ns: u128,
}

impl Default for LatencyStats {
    fn default() -> Self {
        Self::with_window(DEFAULT_WINDOW)
    }
}

impl LatencyStats {
    /// Statistics over the last `window` samples (at least 1).
    pub fn with_window(window: usize) -> Self {
        let window = window.max(1);
        Self {
            ring: vec![0; window].into_boxed_slice(),
            len: 0,
            next: 0,
            scratch: vec![0; window].into_boxed_slice(),
            count: 0,
            max_ns: 0,
            sum_ns: 0,
        }
    }

    /// Records one latency.
    pub fn record_ns(&mut self, ns: u64) {
        self.ring[self.next] = ns;
        self.next = (self.next + 1) % self.ring.len();
        self.len = (self.len + 1).min(self.ring.len());
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
        self.sum_ns += u128::from(ns);
    }

    /// Samples recorded over the run.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The nearest-rank `q` quantile (0..=1) over the window, in ns (0 when empty).
    pub fn quantile_ns(&mut self, q: f64) -> u64 {
        let s = &mut self.scratch[..self.len];
        s.copy_from_slice(&self.ring[..self.len]);
        aligndrive_telemetry::nearest_rank(s, q)
    }

    /// [`LatencyStats::quantile_ns`] in µs.
    pub fn quantile_us(&mut self, q: f64) -> f64 {
        self.quantile_ns(q) as f64 / 1000.0
    }

    /// Mean over the run in µs.
    pub fn mean_us(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum_ns as f64 / self.count as f64 / 1000.0
        }
    }

    /// Maximum over the run in µs.
    pub fn max_us(&self) -> f64 {
        self.max_ns as f64 / 1000.0
    }

    /// The shared-memory summary (p50 and p99 over the window, max over the run).
    pub fn summary(&mut self) -> LatencySummary {
        LatencySummary {
            count: self.count,
            p50_us: self.quantile_us(0.5) as f32,
            p99_us: self.quantile_us(0.99) as f32,
            max_us: self.max_us() as f32,
            _pad: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_exact_nearest_rank_over_the_window() {
        let mut s = LatencyStats::default();
        for i in 1..=1000u64 {
            s.record_ns(i * 1000); // 1..1000 µs
        }
        assert_eq!(s.quantile_us(0.5), 500.0);
        assert_eq!(s.quantile_us(0.99), 990.0);
        assert_eq!(s.max_us(), 1000.0);
        assert_eq!(s.summary().count, 1000);
        assert_eq!(LatencyStats::default().quantile_us(0.5), 0.0);
        // The window keeps the last samples only; count and max stay over the run.
        let mut w = LatencyStats::with_window(10);
        for i in 1..=100u64 {
            w.record_ns(i * 1000);
        }
        assert_eq!(w.quantile_us(0.5), 95.0);
        assert_eq!(w.quantile_us(0.0), 91.0);
        assert_eq!((w.count(), w.max_us()), (100, 100.0));
    }
}
