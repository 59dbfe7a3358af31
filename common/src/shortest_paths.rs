//! All-pairs shortest distances and next hops of one navigation graph (Dijkstra from
//! every viewpoint), the basis of the expert, the rewards and every metric.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use crate::graph::{NavGraph, NodeId};

/// Marker for "no next hop" (source equals target, or unreachable).
pub const NO_HOP: NodeId = NodeId::MAX;

/// Dense all-pairs distances and first hops.
#[derive(Debug, Clone)]
pub struct ShortestPaths {
    n: usize,
    dist: Vec<f64>,
    next: Vec<NodeId>,
}

#[derive(Clone, Copy, PartialEq)]
struct Entry {
    dist: f64,
    node: NodeId,
}
impl Eq for Entry {}
impl Ord for Entry {
    fn cmp(&self, other: &Self) -> Ordering {
        other.dist.total_cmp(&self.dist).then_with(|| other.node.cmp(&self.node))
    }
}
impl PartialOrd for Entry {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl ShortestPaths {
    /// Runs Dijkstra from every node.
    pub fn build(graph: &NavGraph) -> Self {
        let n = graph.len();
        let mut dist = vec![f64::INFINITY; n * n];
        let mut next = vec![NO_HOP; n * n];
        let mut heap = BinaryHeap::with_capacity(n);
        for source in 0..n {
            let row = source * n;
            let d = &mut dist[row..row + n];
            let first = &mut next[row..row + n];
            d[source] = 0.0;
            heap.clear();
            heap.push(Entry { dist: 0.0, node: source as NodeId });
            while let Some(Entry { dist: du, node: u }) = heap.pop() {
                if du > d[u as usize] {
                    continue;
                }
                for (v, w) in graph.edges(u) {
                    let candidate = du + w;
                    if candidate < d[v as usize] {
                        d[v as usize] = candidate;
                        first[v as usize] = if u as usize == source { v } else { first[u as usize] };
                        heap.push(Entry { dist: candidate, node: v });
                    }
                }
            }
        }
        Self { n, dist, next }
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether there are no nodes.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Shortest distance (metres); infinite when unreachable.
    #[inline]
    pub fn distance(&self, from: NodeId, to: NodeId) -> f64 {
        self.dist[from as usize * self.n + to as usize]
    }

    /// First node after `from` on a shortest path to `to`; [`NO_HOP`] when `from == to`
    /// or `to` is unreachable.
    #[inline]
    pub fn next_hop(&self, from: NodeId, to: NodeId) -> NodeId {
        self.next[from as usize * self.n + to as usize]
    }

    /// The shortest path from `from` to `to`, both included; `None` when unreachable.
    pub fn path(&self, from: NodeId, to: NodeId) -> Option<Vec<NodeId>> {
        if !self.distance(from, to).is_finite() {
            return None;
        }
        let mut path = vec![from];
        let mut at = from;
        while at != to {
            at = self.next_hop(at, to);
            path.push(at);
        }
        Some(path)
    }

    /// Length of a node sequence, summing shortest distances between consecutive nodes
    /// (the official evaluation's trajectory length).
    pub fn path_length(&self, nodes: &[NodeId]) -> f64 {
        nodes.windows(2).map(|w| self.distance(w[0], w[1])).sum()
    }
}
