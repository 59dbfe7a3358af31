//! Choosing items to sample among the eligible ones: uniform, proportional to length
//! (ODT), or proportional to `exp(return / temperature)`. Sampling is with replacement.

use rand::Rng;

/// Which selector to use.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SamplerKind {
    /// Every eligible item equally likely.
    Uniform,
    /// Probability proportional to trajectory length.
    LengthWeighted,
    /// Probability proportional to `exp(return / temperature)`.
    PrioritizedReturn {
        /// Softmax temperature.
        temperature: f64,
    },
}

/// Picks `n` positions of `weights`' items (with replacement); `weights` are the items'
/// unnormalised probabilities. Returns nothing when every weight is zero.
pub fn pick_weighted(weights: &[f64], n: usize, rng: &mut impl Rng) -> Vec<usize> {
    let mut cumulative = Vec::with_capacity(weights.len());
    let mut total = 0.0;
    for &w in weights {
        total += w.max(0.0);
        cumulative.push(total);
    }
    if total <= 0.0 || !total.is_finite() {
        return Vec::new();
    }
    (0..n)
        .map(|_| {
            let x = rng.random::<f64>() * total;
            cumulative.partition_point(|&c| c <= x).min(weights.len() - 1)
        })
        .collect()
}

/// The weight of an item of `length` steps and `total_return` under `kind`, before
/// normalisation; `max_return` stabilises the softmax.
pub fn weight(kind: SamplerKind, length: u32, total_return: f32, max_return: f32) -> f64 {
    match kind {
        SamplerKind::Uniform => 1.0,
        SamplerKind::LengthWeighted => f64::from(length),
        SamplerKind::PrioritizedReturn { temperature } => {
            ((f64::from(total_return) - f64::from(max_return)) / temperature.max(1e-6)).exp()
        }
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    use super::*;

    proptest! {
        #[test]
        fn picks_are_in_range_and_skip_zero_weights(
            weights in proptest::collection::vec(prop_oneof![Just(0.0f64), 0.1f64..10.0], 1..50),
            n in 0usize..100,
            seed in any::<u64>(),
        ) {
            let mut rng = Pcg64Mcg::seed_from_u64(seed);
            let picks = pick_weighted(&weights, n, &mut rng);
            if weights.iter().all(|&w| w == 0.0) {
                prop_assert!(picks.is_empty());
            } else {
                prop_assert_eq!(picks.len(), n);
                for p in picks {
                    prop_assert!(weights[p] > 0.0);
                }
            }
        }
    }

    #[test]
    fn length_weighting_follows_lengths() {
        let weights: Vec<f64> = [1u32, 3].iter().map(|&l| weight(SamplerKind::LengthWeighted, l, 0.0, 0.0)).collect();
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        let picks = pick_weighted(&weights, 40_000, &mut rng);
        let share = picks.iter().filter(|&&p| p == 1).count() as f64 / picks.len() as f64;
        assert!((share - 0.75).abs() < 0.01, "share of the 3-step item {share}");
    }
}
