//! Uncertainty of evaluation figures: Wilson intervals for rates (SR, OSR), percentile
//! bootstrap intervals for means of per-episode scores (SPL, nDTW), and the paired
//! bootstrap for the difference of two runs on the same episodes. Every resampling is
//! seeded, so the same episodes always give the same interval.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

/// z of a two-sided 95 % interval.
pub const Z95: f64 = 1.959_963_984_540_054;

/// Bootstrap resamples.
pub const BOOTSTRAP_RESAMPLES: usize = 2000;

/// Seed of every bootstrap.
const BOOTSTRAP_SEED: u64 = 0x000B_0075_78A9;

/// Wilson score interval of `successes` out of `n`, in the unit of the rate (`[0, 1]`).
pub fn wilson(successes: f64, n: usize, z: f64) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let n = n as f64;
    let p = successes / n;
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / (1.0 + z2 / n);
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len().max(1) as f64
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

fn resampled_means(values: &[f64], resamples: usize, seed: u64) -> Vec<f64> {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let n = values.len();
    let mut means: Vec<f64> =
        (0..resamples).map(|_| (0..n).map(|_| values[rng.random_range(0..n)]).sum::<f64>() / n as f64).collect();
    means.sort_by(f64::total_cmp);
    means
}

/// 95 % percentile-bootstrap interval of the mean of `values`.
pub fn bootstrap_mean_ci(values: &[f64]) -> [f64; 2] {
    if values.is_empty() {
        return [f64::NAN, f64::NAN];
    }
    let means = resampled_means(values, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED);
    [percentile(&means, 0.025), percentile(&means, 0.975)]
}

/// A paired comparison: B − A on the same episodes.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PairedDifference {
    /// Episodes compared.
    pub episodes: usize,
    /// Mean of A.
    pub mean_a: f64,
    /// Mean of B.
    pub mean_b: f64,
    /// Mean difference B − A.
    pub difference: f64,
    /// 95 % paired-bootstrap interval of the difference.
    pub ci: [f64; 2],
    /// Two-sided p-value of "no difference" (bootstrap of the centred differences).
    pub p_value: f64,
}

/// Paired bootstrap over episodes of `b[i] − a[i]` (the same episodes, the same order).
pub fn paired_bootstrap(a: &[f64], b: &[f64]) -> PairedDifference {
    assert_eq!(a.len(), b.len(), "paired samples must have the same length");
    let diffs: Vec<f64> = a.iter().zip(b).map(|(x, y)| y - x).collect();
    let observed = mean(&diffs);
    if diffs.is_empty() {
        return PairedDifference {
            episodes: 0,
            mean_a: f64::NAN,
            mean_b: f64::NAN,
            difference: f64::NAN,
            ci: [f64::NAN, f64::NAN],
            p_value: f64::NAN,
        };
    }
    let means = resampled_means(&diffs, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED);
    let ci = [percentile(&means, 0.025), percentile(&means, 0.975)];
    // null distribution: the differences centred on zero
    let centred: Vec<f64> = diffs.iter().map(|d| d - observed).collect();
    let null = resampled_means(&centred, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED ^ 1);
    let extreme = null.iter().filter(|m| m.abs() >= observed.abs() - 1e-12).count();
    let p_value = if observed.abs() < 1e-12 { 1.0 } else { (extreme as f64 + 1.0) / (null.len() as f64 + 1.0) };
    PairedDifference { episodes: diffs.len(), mean_a: mean(a), mean_b: mean(b), difference: observed, ci, p_value }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_a_known_value() {
        // 10 of 100: Wilson 95 % interval is [0.0552, 0.1744]
        let [lo, hi] = wilson(10.0, 100, Z95);
        assert!((lo - 0.0552).abs() < 1e-3, "{lo}");
        assert!((hi - 0.1744).abs() < 1e-3, "{hi}");
        let [lo, hi] = wilson(0.0, 20, Z95);
        assert_eq!(lo, 0.0);
        assert!(hi > 0.1 && hi < 0.2);
    }

    #[test]
    fn bootstrap_interval_contains_the_mean_and_shrinks_with_n() {
        let small: Vec<f64> = (0..50).map(|i| f64::from(i % 2)).collect();
        let large: Vec<f64> = (0..2000).map(|i| f64::from(i % 2)).collect();
        let [a, b] = bootstrap_mean_ci(&small);
        let [c, d] = bootstrap_mean_ci(&large);
        assert!(a < 0.5 && 0.5 < b);
        assert!(c < 0.5 && 0.5 < d);
        assert!(d - c < (b - a) / 3.0);
    }

    #[test]
    fn paired_bootstrap_detects_a_shift_and_not_noise() {
        let a: Vec<f64> = (0..300).map(|i| f64::from(u8::from(i % 3 == 0))).collect();
        // B succeeds on every episode A does, and on 60 more
        let b: Vec<f64> = (0..300).map(|i| f64::from(u8::from(i % 3 == 0 || i % 5 == 1))).collect();
        let d = paired_bootstrap(&a, &b);
        assert!(d.difference > 0.1);
        assert!(d.ci[0] > 0.0, "{d:?}");
        assert!(d.p_value < 0.01, "{d:?}");
        let same = paired_bootstrap(&a, &a);
        assert_eq!(same.difference, 0.0);
        assert_eq!(same.p_value, 1.0);
        // a permutation of the same outcomes: no paired gain, a wide interval around 0
        let mut c = a.clone();
        c.rotate_left(1);
        let d = paired_bootstrap(&a, &c);
        assert!(d.ci[0] < 0.0 && d.ci[1] > 0.0, "{d:?}");
        assert!(d.p_value > 0.05, "{d:?}");
    }
}

/// An exponential moving average with bias correction (as Adam's moments): after `n`
/// updates it is the weighted mean of the values so far, so it starts at the first value's
/// level instead of lagging behind it.
#[derive(Debug, Clone, Copy)]
pub struct Ema {
    decay: f64,
    raw: f64,
    weight: f64,
}

impl Ema {
    /// An average with this decay per update (e.g. 0.98).
    pub fn new(decay: f64) -> Self {
        Self { decay, raw: 0.0, weight: 0.0 }
    }

    /// Adds a value; returns the corrected average.
    pub fn update(&mut self, value: f64) -> f64 {
        self.raw = self.decay * self.raw + (1.0 - self.decay) * value;
        self.weight = self.decay * self.weight + (1.0 - self.decay);
        self.value()
    }

    /// The corrected average (NaN before any value).
    pub fn value(&self) -> f64 {
        if self.weight == 0.0 {
            f64::NAN
        } else {
            self.raw / self.weight
        }
    }
}

#[cfg(test)]
mod ema_tests {
    use super::Ema;

    #[test]
    fn corrected_average_tracks_from_the_first_value() {
        let mut e = Ema::new(0.98);
        assert!(e.value().is_nan());
        assert!((e.update(2.0) - 2.0).abs() < 1e-12);
        assert!((e.update(4.0) - (0.98 * 2.0 * 0.02 + 0.02 * 4.0) / (1.0 - 0.98f64.powi(2))).abs() < 1e-9);
        // a falling loss: the average stays within the range of the values seen
        let mut e = Ema::new(0.98);
        for i in 0..300 {
            let v = 5.0 - i as f64 * 0.01;
            let m = e.update(v);
            assert!(m <= 5.0 && m >= v);
        }
    }
}
