//! Per-client limits of a shard: a token bucket of inserts per second for each actor id
//! (a runaway actor is slowed down, never dropped: its stream waits before the batch is
//! stored), and a cap on concurrently open insert streams.

use std::collections::HashMap;
use std::time::{Duration, Instant};

/// Buckets idle this long are forgotten once the table grows large.
const IDLE_FORGET: Duration = Duration::from_secs(120);
/// Size at which idle buckets are swept.
const SWEEP_AT: usize = 10_000;

#[derive(Debug, Clone, Copy)]
struct Bucket {
    tokens: f64,
    last: Instant,
}

/// Inserts-per-second buckets, one per actor id; the burst is one second's worth.
#[derive(Debug)]
pub struct InsertRates {
    per_second: Option<f64>,
    buckets: HashMap<String, Bucket>,
}

impl InsertRates {
    /// Limits every actor to `per_second` inserts (`None`: no limit).
    pub fn new(per_second: Option<f64>) -> Self {
        Self { per_second: per_second.filter(|r| r.is_finite() && *r > 0.0), buckets: HashMap::new() }
    }

    /// Whether any limit applies.
    pub fn is_limited(&self) -> bool {
        self.per_second.is_some()
    }

    /// Takes `n` inserts for `actor` at `now`; returns how long to wait before storing them
    /// (zero when within the limit). The debt is recorded, so the wait is paid once.
    pub fn acquire(&mut self, actor: &str, n: u64, now: Instant) -> Duration {
        let Some(rate) = self.per_second else { return Duration::ZERO };
        if self.buckets.len() >= SWEEP_AT {
            self.buckets.retain(|_, b| now.saturating_duration_since(b.last) < IDLE_FORGET);
        }
        let bucket = self.buckets.entry(actor.to_string()).or_insert(Bucket { tokens: rate, last: now });
        let elapsed = now.saturating_duration_since(bucket.last).as_secs_f64();
        bucket.tokens = (bucket.tokens + elapsed * rate).min(rate);
        bucket.last = now;
        bucket.tokens -= n as f64;
        if bucket.tokens >= 0.0 {
            Duration::ZERO
        } else {
            Duration::from_secs_f64(-bucket.tokens / rate)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bursts_pass_and_excess_waits_in_proportion() {
        let mut rates = InsertRates::new(Some(100.0));
        let t0 = Instant::now();
        assert_eq!(rates.acquire("a", 100, t0), Duration::ZERO, "one second's burst passes");
        let wait = rates.acquire("a", 50, t0);
        assert!((wait.as_secs_f64() - 0.5).abs() < 1e-9, "{wait:?}");
        assert_eq!(rates.acquire("b", 10, t0), Duration::ZERO, "actors have their own buckets");
        // after the debt is paid and a second passes, the burst is back
        assert_eq!(rates.acquire("a", 0, t0 + Duration::from_millis(1500)), Duration::ZERO);
        assert_eq!(rates.acquire("a", 100, t0 + Duration::from_millis(2500)), Duration::ZERO);
        assert_eq!(InsertRates::new(None).acquire("a", 1_000_000, t0), Duration::ZERO);
    }
}
