//! A lock-free latency histogram: log-spaced buckets (four per doubling, 10 µs to ~3 h)
//! of atomic counters, so recording costs one increment and quantiles are read at any time
//! with a relative error below 19 %.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

const BUCKETS: usize = 4 * 30;
const FIRST_MICROS: f64 = 10.0;

/// The histogram.
#[derive(Debug)]
pub struct LatencyHistogram {
    counts: [AtomicU64; BUCKETS],
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self { counts: std::array::from_fn(|_| AtomicU64::new(0)) }
    }
}

fn upper_micros(bucket: usize) -> f64 {
    FIRST_MICROS * 2f64.powf(bucket as f64 / 4.0)
}

impl LatencyHistogram {
    /// Counts one observation.
    pub fn record(&self, d: Duration) {
        let micros = d.as_secs_f64() * 1e6;
        let bucket = if micros <= FIRST_MICROS { 0 } else { ((micros / FIRST_MICROS).log2() * 4.0).ceil() as usize };
        self.counts[bucket.min(BUCKETS - 1)].fetch_add(1, Ordering::Relaxed);
    }

    /// Adds `other`'s counts to these.
    pub fn absorb(&self, other: &Self) {
        for (a, b) in self.counts.iter().zip(&other.counts) {
            a.fetch_add(b.load(Ordering::Relaxed), Ordering::Relaxed);
        }
    }

    /// Observations counted.
    pub fn count(&self) -> u64 {
        self.counts.iter().map(|c| c.load(Ordering::Relaxed)).sum()
    }

    /// The `q`-quantile (0..=1) in seconds: the upper edge of its bucket; `None` when empty.
    pub fn quantile(&self, q: f64) -> Option<f64> {
        let counts: Vec<u64> = self.counts.iter().map(|c| c.load(Ordering::Relaxed)).collect();
        let total: u64 = counts.iter().sum();
        if total == 0 {
            return None;
        }
        let rank = ((total as f64 * q.clamp(0.0, 1.0)).ceil() as u64).max(1);
        let mut seen = 0;
        for (b, c) in counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return Some(upper_micros(b) / 1e6);
            }
        }
        Some(upper_micros(BUCKETS - 1) / 1e6)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_within_a_bucket_of_the_truth() {
        let h = LatencyHistogram::default();
        assert_eq!(h.quantile(0.5), None);
        for ms in 1..=1000u64 {
            h.record(Duration::from_millis(ms));
        }
        assert_eq!(h.count(), 1000);
        for (q, truth) in [(0.5, 0.5), (0.99, 0.99), (0.01, 0.01)] {
            let got = h.quantile(q).expect("some");
            assert!(got >= truth && got <= truth * 1.19 + 1e-9, "q{q}: {got} vs {truth}");
        }
        h.record(Duration::from_secs(1_000_000));
        assert!(h.quantile(1.0).expect("some") > 5_000.0, "huge values land in the last bucket");
    }
}
