//! Reverb's samples-per-insert rate limiter: sampling waits until the table holds
//! `min_size` items; afterwards `diff = inserts · samples_per_insert − samples` must stay
//! within `[min_diff, max_diff]`, with `min_diff = spi · min_size − error_buffer` and
//! `max_diff = spi · min_size + error_buffer`. Inserts wait when they would push `diff`
//! above `max_diff`, samples when they would pull it below `min_diff`. With
//! `samples_per_insert = None` only the minimum size applies.

use serde::{Deserialize, Serialize};

/// Rate limiter settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RateLimiterConfig {
    /// Items needed before the first sample.
    pub min_size: u64,
    /// Target samples per insert; `None` leaves the ratio free.
    pub samples_per_insert: Option<f64>,
    /// Allowed deviation from the target, in samples.
    pub error_buffer: f64,
}

impl Default for RateLimiterConfig {
    fn default() -> Self {
        Self { min_size: 1, samples_per_insert: None, error_buffer: 0.0 }
    }
}

/// The counters the limiter decides on.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Counters {
    /// Items stored now.
    pub size: u64,
    /// Inserts accepted so far.
    pub inserts: u64,
    /// Items sampled so far.
    pub samples: u64,
}

impl RateLimiterConfig {
    /// Checks that the limiter can always make progress: the window between `min_diff`
    /// and `max_diff` must hold at least one insert's worth of samples.
    pub fn validate(&self) -> Result<(), String> {
        if let Some(spi) = self.samples_per_insert {
            if !(spi.is_finite() && spi > 0.0) {
                return Err(format!("samples_per_insert must be positive, got {spi}"));
            }
            if !(self.error_buffer.is_finite() && self.error_buffer >= spi.max(1.0)) {
                return Err(format!(
                    "error_buffer {} must be at least max(1, samples_per_insert) = {} or inserts and samples can block each other",
                    self.error_buffer,
                    spi.max(1.0)
                ));
            }
        }
        Ok(())
    }

    fn bounds(&self, spi: f64) -> (f64, f64) {
        let centre = spi * self.min_size as f64;
        (centre - self.error_buffer, centre + self.error_buffer)
    }

    /// May `n` more items be inserted now?
    pub fn can_insert(&self, c: Counters, n: u64) -> bool {
        let Some(spi) = self.samples_per_insert else { return true };
        if c.size + n <= self.min_size {
            return true;
        }
        let (_, max_diff) = self.bounds(spi);
        (c.inserts + n) as f64 * spi - c.samples as f64 <= max_diff
    }

    /// May `n` items be sampled now?
    pub fn can_sample(&self, c: Counters, n: u64) -> bool {
        if c.size < self.min_size.max(1) {
            return false;
        }
        let Some(spi) = self.samples_per_insert else { return true };
        let (min_diff, _) = self.bounds(spi);
        c.inserts as f64 * spi - (c.samples + n) as f64 >= min_diff
    }

    /// Can a batch of `n` samples ever be granted (the window is wide enough)?
    pub fn batch_possible(&self, n: u64) -> bool {
        match self.samples_per_insert {
            None => true,
            Some(spi) => {
                let (min_diff, max_diff) = self.bounds(spi);
                max_diff - min_diff >= n as f64
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    proptest! {
        /// Under any interleaving of greedy inserters and samplers, the limiter never
        /// blocks both sides, and once past the minimum size the ratio stays in the window.
        #[test]
        fn never_deadlocks_and_keeps_the_ratio(
            spi in 0.25f64..8.0,
            extra in 0.0f64..10.0,
            min_size in 1u64..50,
            choices in proptest::collection::vec(any::<bool>(), 1..400),
        ) {
            let config = RateLimiterConfig { min_size, samples_per_insert: Some(spi), error_buffer: spi.max(1.0) + extra };
            prop_assert!(config.validate().is_ok());
            let mut c = Counters::default();
            for want_insert in choices {
                let (ins, smp) = (config.can_insert(c, 1), config.can_sample(c, 1));
                prop_assert!(ins || smp, "both blocked at {:?}", c);
                if (want_insert && ins) || !smp {
                    c.inserts += 1;
                    c.size += 1;
                } else {
                    c.samples += 1;
                }
                if c.size > min_size {
                    let diff = c.inserts as f64 * spi - c.samples as f64;
                    let (lo, hi) = config.bounds(spi);
                    prop_assert!(diff >= lo - 1e-9 && diff <= hi + spi + 1e-9, "diff {} outside [{}, {}]", diff, lo, hi);
                }
            }
        }
    }

    #[test]
    fn minimum_size_then_ratio() {
        let config = RateLimiterConfig { min_size: 3, samples_per_insert: Some(2.0), error_buffer: 2.0 };
        let mut c = Counters::default();
        assert!(!config.can_sample(c, 1));
        for _ in 0..3 {
            assert!(config.can_insert(c, 1));
            c.inserts += 1;
            c.size += 1;
        }
        // diff = 6 = centre: two more samples allowed down to min_diff 4
        assert!(config.can_sample(c, 2));
        assert!(!config.can_sample(c, 3));
        // inserting moves diff to 8 = max_diff: allowed; one more is not
        assert!(config.can_insert(c, 1));
        assert!(!config.can_insert(c, 2));
        assert!(config.validate().is_ok());
        assert!(RateLimiterConfig { error_buffer: 1.0, ..config }.validate().is_err());
        assert!(config.batch_possible(4) && !config.batch_possible(5));
    }
}
