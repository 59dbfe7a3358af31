//! The sampling index of a shard: every stored item keyed by (rank, ordinal), where the
//! rank is its policy version (`u64::MAX` for demonstrations, which are always eligible)
//! and the ordinal its insertion number, in a treap whose nodes carry the subtree sums of
//! each sampler's weight. The items a lag bound admits are the keys at or above
//! `(floor, 0)`: a suffix, split off in O(log n), sampled from in O(log n) per pick,
//! and merged back. Counting, inserting and removing are O(log n) too (expected).
//!
//! Return-prioritized weights are `exp((return − reference) / temperature)` with the
//! shard's fixed temperature; the reference (the largest return seen when the weights
//! were last computed) only moves when a higher return would overflow, which recomputes
//! the weights once. Softmax weights are shift-invariant, so the distribution is the
//! one [`crate::sampler::weight`] defines relative to the eligible maximum.

use rand::Rng;

use crate::sampler::SamplerKind;

const NIL: u32 = u32::MAX;

/// Exponents of prioritized weights stay below this, so a million of them sum finitely.
const MAX_EXPONENT: f64 = 600.0;

/// Which weight of a node a sampler uses.
fn slot(kind: SamplerKind) -> usize {
    match kind {
        SamplerKind::Uniform => 0,
        SamplerKind::LengthWeighted => 1,
        SamplerKind::PrioritizedReturn { .. } => 2,
    }
}

#[derive(Debug, Clone, Copy)]
struct Node {
    key: (u64, u64),
    priority: u32,
    left: u32,
    right: u32,
    total_return: f32,
    weight: [f64; 3],
    sum: [f64; 3],
}

/// The sampling index (see the module docs).
#[derive(Debug)]
pub struct WeightIndex {
    nodes: Vec<Node>,
    free: Vec<u32>,
    root: u32,
    temperature: f64,
    reference: Option<f64>,
    seed: u64,
}

impl WeightIndex {
    /// An empty index for prioritized sampling at `temperature`.
    pub fn new(temperature: f64) -> Self {
        Self {
            nodes: Vec::new(),
            free: Vec::new(),
            root: NIL,
            temperature: temperature.max(1e-6),
            reference: None,
            seed: 0x9E37_79B9_7F4A_7C15,
        }
    }

    /// Items indexed.
    pub fn len(&self) -> u64 {
        self.sum_of(self.root)[0] as u64
    }

    /// Whether nothing is indexed.
    pub fn is_empty(&self) -> bool {
        self.root == NIL
    }

    fn sum_of(&self, n: u32) -> [f64; 3] {
        if n == NIL {
            [0.0; 3]
        } else {
            self.nodes[n as usize].sum
        }
    }

    fn update(&mut self, n: u32) {
        let node = self.nodes[n as usize];
        let (l, r) = (self.sum_of(node.left), self.sum_of(node.right));
        let sum = std::array::from_fn(|k| l[k] + node.weight[k] + r[k]);
        self.nodes[n as usize].sum = sum;
    }

    fn priority_weight(&self, total_return: f32) -> f64 {
        let reference = self.reference.unwrap_or(f64::from(total_return));
        ((f64::from(total_return) - reference) / self.temperature).exp()
    }

    fn next_priority(&mut self) -> u32 {
        // splitmix64: the treap's balance needs independent priorities, not secrecy
        self.seed = self.seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.seed;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        (z ^ (z >> 31)) as u32
    }

    /// Splits `t` into the keys below `key` and the rest.
    fn split(&mut self, t: u32, key: (u64, u64)) -> (u32, u32) {
        if t == NIL {
            return (NIL, NIL);
        }
        if self.nodes[t as usize].key < key {
            let (l, r) = self.split(self.nodes[t as usize].right, key);
            self.nodes[t as usize].right = l;
            self.update(t);
            (t, r)
        } else {
            let (l, r) = self.split(self.nodes[t as usize].left, key);
            self.nodes[t as usize].left = r;
            self.update(t);
            (l, t)
        }
    }

    /// Joins two treaps whose keys are all below (`a`) and above (`b`) each other.
    fn merge(&mut self, a: u32, b: u32) -> u32 {
        if a == NIL {
            return b;
        }
        if b == NIL {
            return a;
        }
        if self.nodes[a as usize].priority > self.nodes[b as usize].priority {
            let right = self.merge(self.nodes[a as usize].right, b);
            self.nodes[a as usize].right = right;
            self.update(a);
            a
        } else {
            let left = self.merge(a, self.nodes[b as usize].left);
            self.nodes[b as usize].left = left;
            self.update(b);
            b
        }
    }

    /// Adds an item. `key` must not be indexed already.
    pub fn insert(&mut self, key: (u64, u64), length: u32, total_return: f32) {
        let exponent = self.reference.map(|r| (f64::from(total_return) - r) / self.temperature);
        if self.reference.is_none() || exponent.is_some_and(|e| e > MAX_EXPONENT) {
            self.rebase(f64::from(total_return));
        }
        let weight = [1.0, f64::from(length), self.priority_weight(total_return)];
        let node =
            Node { key, priority: self.next_priority(), left: NIL, right: NIL, total_return, weight, sum: weight };
        let n = match self.free.pop() {
            Some(n) => {
                self.nodes[n as usize] = node;
                n
            }
            None => {
                self.nodes.push(node);
                (self.nodes.len() - 1) as u32
            }
        };
        let (l, r) = self.split(self.root, key);
        let l = self.merge(l, n);
        self.root = self.merge(l, r);
    }

    /// Removes an item; returns whether it was indexed.
    pub fn remove(&mut self, key: (u64, u64)) -> bool {
        let (l, rest) = self.split(self.root, key);
        let (middle, r) = self.split(rest, (key.0, key.1.saturating_add(1)));
        let found = middle != NIL;
        if found {
            self.free.push(middle);
        }
        self.root = self.merge(l, r);
        if self.root == NIL {
            self.nodes.clear();
            self.free.clear();
            self.reference = None;
        }
        found
    }

    /// Recomputes every prioritized weight relative to `reference` (O(n), rare).
    fn rebase(&mut self, reference: f64) {
        let reference = self.reference.map_or(reference, |r| r.max(reference));
        self.reference = Some(reference);
        let mut stack = Vec::new();
        let mut order = Vec::with_capacity(self.nodes.len());
        if self.root != NIL {
            stack.push(self.root);
        }
        while let Some(n) = stack.pop() {
            order.push(n);
            let node = self.nodes[n as usize];
            stack.extend([node.left, node.right].into_iter().filter(|&c| c != NIL));
        }
        for &n in order.iter().rev() {
            let w = self.priority_weight(self.nodes[n as usize].total_return);
            self.nodes[n as usize].weight[2] = w;
            self.update(n);
        }
    }

    /// Items at or above `rank` (eligible under a lag bound whose floor is `rank`).
    pub fn count_from(&self, rank: u64) -> u64 {
        let key = (rank, 0);
        let mut n = self.root;
        let mut count = 0.0;
        while n != NIL {
            let node = &self.nodes[n as usize];
            if node.key >= key {
                count += 1.0 + self.sum_of(node.right)[0];
                n = node.left;
            } else {
                n = node.right;
            }
        }
        count as u64
    }

    /// The lowest and highest rank below `limit` of any item (`None` when there is none):
    /// with `limit = u64::MAX`, the oldest and newest policy version held.
    pub fn rank_bounds_below(&self, limit: u64) -> Option<(u64, u64)> {
        let mut n = self.root;
        let mut low = None;
        while n != NIL {
            let node = &self.nodes[n as usize];
            low = Some(node.key.0);
            n = node.left;
        }
        let low = low.filter(|&r| r < limit)?;
        // the largest key below (limit, 0)
        let (mut n, mut high) = (self.root, low);
        while n != NIL {
            let node = &self.nodes[n as usize];
            if node.key.0 < limit {
                high = high.max(node.key.0);
                n = node.right;
            } else {
                n = node.left;
            }
        }
        Some((low, high))
    }

    /// The ordinals of `n` picks (with replacement) among the items at or above `rank`,
    /// each with probability proportional to its `kind` weight. Empty when no such item
    /// has a positive weight.
    pub fn sample(&mut self, rank: u64, kind: SamplerKind, n: usize, rng: &mut impl Rng) -> Vec<u64> {
        let (low, high) = self.split(self.root, (rank, 0));
        let k = slot(kind);
        let mut picks = Vec::new();
        let total = self.sum_of(high)[k];
        if total > 0.0 && total.is_finite() {
            picks.reserve(n);
            for _ in 0..n {
                picks.push(self.descend(high, rng.random::<f64>() * total, k));
            }
        } else if k == 2 && high != NIL {
            // every eligible weight underflowed against a higher ineligible return:
            // weigh the eligible items relative to their own maximum
            picks = self.sample_exactly(high, n, rng);
        }
        self.root = self.merge(low, high);
        picks
    }

    fn descend(&self, mut n: u32, mut x: f64, k: usize) -> u64 {
        loop {
            let node = &self.nodes[n as usize];
            let left = self.sum_of(node.left)[k];
            if x < left && node.left != NIL {
                n = node.left;
                continue;
            }
            x -= left;
            if x < node.weight[k] || node.right == NIL {
                return node.key.1;
            }
            x -= node.weight[k];
            n = node.right;
        }
    }

    fn sample_exactly(&self, t: u32, n: usize, rng: &mut impl Rng) -> Vec<u64> {
        let mut members = Vec::new();
        let mut stack = vec![t];
        while let Some(m) = stack.pop() {
            let node = &self.nodes[m as usize];
            members.push((node.key.1, node.total_return));
            stack.extend([node.left, node.right].into_iter().filter(|&c| c != NIL));
        }
        let max = members.iter().map(|m| m.1).fold(f32::MIN, f32::max);
        let weights: Vec<f64> = members
            .iter()
            .map(|m| {
                crate::sampler::weight(SamplerKind::PrioritizedReturn { temperature: self.temperature }, 0, m.1, max)
            })
            .collect();
        crate::sampler::pick_weighted(&weights, n, rng).into_iter().map(|p| members[p].0).collect()
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    use super::*;
    use crate::sampler::{pick_weighted, weight};

    #[derive(Debug, Clone)]
    struct Member {
        rank: u64,
        ordinal: u64,
        length: u32,
        ret: f32,
    }

    fn members() -> impl Strategy<Value = Vec<Member>> {
        proptest::collection::vec((0u64..6, 1u32..20, -30.0f32..30.0, any::<bool>()), 1..60).prop_map(|v| {
            v.into_iter()
                .enumerate()
                .map(|(i, (rank, length, ret, offline))| Member {
                    rank: if offline { u64::MAX } else { rank },
                    ordinal: i as u64,
                    length,
                    ret,
                })
                .collect()
        })
    }

    proptest! {
        /// Counts and picks agree with a linear scan after inserts and removals, and
        /// every pick is eligible.
        #[test]
        fn agrees_with_a_scan(members in members(), removed in proptest::collection::vec(any::<bool>(), 60), floor in 0u64..7, seed in any::<u64>()) {
            let mut index = WeightIndex::new(2.0);
            for m in &members {
                index.insert((m.rank, m.ordinal), m.length, m.ret);
            }
            let live: Vec<&Member> = members.iter().zip(&removed).filter(|(_, r)| !**r).map(|(m, _)| m).collect();
            for (m, r) in members.iter().zip(&removed) {
                if *r {
                    prop_assert!(index.remove((m.rank, m.ordinal)));
                }
            }
            prop_assert_eq!(index.len(), live.len() as u64);
            let eligible: Vec<&Member> = live.iter().copied().filter(|m| m.rank >= floor).collect();
            prop_assert_eq!(index.count_from(floor), eligible.len() as u64);
            let policy: Vec<u64> = live.iter().map(|m| m.rank).filter(|&r| r < u64::MAX).collect();
            let bounds = policy.iter().min().copied().zip(policy.iter().max().copied());
            prop_assert_eq!(index.rank_bounds_below(u64::MAX), bounds);
            let mut rng = Pcg64Mcg::seed_from_u64(seed);
            for kind in [SamplerKind::Uniform, SamplerKind::LengthWeighted, SamplerKind::PrioritizedReturn { temperature: 2.0 }] {
                let picks = index.sample(floor, kind, 20, &mut rng);
                prop_assert_eq!(picks.len(), if eligible.is_empty() { 0 } else { 20 });
                for p in picks {
                    prop_assert!(eligible.iter().any(|m| m.ordinal == p), "picked {p}, not eligible");
                }
            }
            prop_assert_eq!(index.len(), live.len() as u64, "sampling leaves the index whole");
        }
    }

    /// The frequencies of each sampler match the scan-based reference distribution.
    #[test]
    fn distributions_match_the_reference_weights() {
        let members: Vec<(u64, u32, f32)> =
            (0..12).map(|i| (i % 4, 1 + (i as u32 * 7) % 9, (i as f32 * 1.3) % 5.0)).collect();
        let floor = 1;
        let kinds =
            [SamplerKind::Uniform, SamplerKind::LengthWeighted, SamplerKind::PrioritizedReturn { temperature: 1.5 }];
        for kind in kinds {
            let mut index = WeightIndex::new(1.5);
            for (i, &(rank, len, ret)) in members.iter().enumerate() {
                index.insert((rank, i as u64), len, ret);
            }
            let eligible: Vec<usize> = (0..members.len()).filter(|&i| members[i].0 >= floor).collect();
            let max = eligible.iter().map(|&i| members[i].2).fold(f32::MIN, f32::max);
            let weights: Vec<f64> = eligible.iter().map(|&i| weight(kind, members[i].1, members[i].2, max)).collect();
            let total: f64 = weights.iter().sum();
            let mut rng = Pcg64Mcg::seed_from_u64(7);
            let draws = 200_000;
            let picks = index.sample(floor, kind, draws, &mut rng);
            for (e, &i) in eligible.iter().enumerate() {
                let share = picks.iter().filter(|&&p| p == i as u64).count() as f64 / draws as f64;
                let expected = weights[e] / total;
                assert!((share - expected).abs() < 0.006, "{kind:?} item {i}: {share:.4} vs {expected:.4}");
            }
            // the reference sampler on the same weights, as a sanity check of the test
            assert_eq!(pick_weighted(&weights, 10, &mut rng).len(), 10);
        }
    }

    #[test]
    fn far_higher_returns_rebase_instead_of_overflowing() {
        let mut index = WeightIndex::new(0.01);
        index.insert((0, 0), 1, 0.0);
        index.insert((0, 1), 1, 100.0);
        index.insert((5, 2), 1, -100.0);
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        let picks = index.sample(0, SamplerKind::PrioritizedReturn { temperature: 0.01 }, 100, &mut rng);
        assert!(picks.iter().all(|&p| p == 1), "the highest return dominates at a low temperature");
        // only the low-return item is eligible: its weight underflowed, it is still picked
        let picks = index.sample(5, SamplerKind::PrioritizedReturn { temperature: 0.01 }, 10, &mut rng);
        assert_eq!(picks, vec![2; 10]);
    }
}
