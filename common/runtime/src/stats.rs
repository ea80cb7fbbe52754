//! Latency statistics in fixed logarithmic buckets: recording never allocates.

use aligndrive_contracts::messages::LatencySummary;

const BUCKETS: usize = 256;
/// Bucket `i` covers [base·r^i, base·r^(i+1)) with base 1 µs and r = 2^(1/8): 256 buckets reach
/// 2^32 µs (~70 min) with a relative resolution of ~9 %.
const PER_OCTAVE: f64 = 8.0;

/// A latency histogram (µs resolution, ~9 % relative error), max and count exact.
#[derive(Debug, Clone)]
pub struct LatencyStats {
    buckets: [u32; BUCKETS],
    count: u64,
    max_ns: u64,
    sum_ns: u128,
}

impl Default for LatencyStats {
    fn default() -> Self {
        Self {
            buckets: [0; BUCKETS],
            count: 0,
            max_ns: 0,
            sum_ns: 0,
        }
    }
}

fn bucket_of(ns: u64) -> usize {
    let us = ns as f64 / 1000.0;
    if us < 1.0 {
        return 0;
    }
    ((us.log2() * PER_OCTAVE) as usize + 1).min(BUCKETS - 1)
}

fn bucket_upper_us(i: usize) -> f64 {
    if i == 0 {
        1.0
    } else {
        2f64.powf(i as f64 / PER_OCTAVE)
    }
}

impl LatencyStats {
    /// Records one latency.
    pub fn record_ns(&mut self, ns: u64) {
        self.buckets[bucket_of(ns)] = self.buckets[bucket_of(ns)].saturating_add(1);
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
        self.sum_ns += u128::from(ns);
    }

    /// Samples recorded.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The `q` quantile (0..=1) in µs: the upper edge of the bucket holding it, capped at max.
    pub fn quantile_us(&self, q: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        let target = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0u64;
        for (i, b) in self.buckets.iter().enumerate() {
            seen += u64::from(*b);
            if seen >= target {
                return bucket_upper_us(i).min(self.max_ns as f64 / 1000.0);
            }
        }
        self.max_ns as f64 / 1000.0
    }

    /// Mean in µs.
    pub fn mean_us(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum_ns as f64 / self.count as f64 / 1000.0
        }
    }

    /// Maximum in µs.
    pub fn max_us(&self) -> f64 {
        self.max_ns as f64 / 1000.0
    }

    /// The shared-memory summary.
    pub fn summary(&self) -> LatencySummary {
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
    fn quantiles_are_within_bucket_resolution() {
        let mut s = LatencyStats::default();
        for i in 1..=1000u64 {
            s.record_ns(i * 1000); // 1..1000 µs
        }
        let p50 = s.quantile_us(0.5);
        let p99 = s.quantile_us(0.99);
        assert!((p50 - 500.0).abs() / 500.0 < 0.1, "{p50}");
        assert!((p99 - 990.0).abs() / 990.0 < 0.1, "{p99}");
        assert_eq!(s.max_us(), 1000.0);
        assert_eq!(s.summary().count, 1000);
        assert_eq!(LatencyStats::default().quantile_us(0.5), 0.0);
    }
}
