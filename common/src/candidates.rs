//! Navigable candidates of a viewpoint as HAMT and EnvDrop build them: every neighbour is
//! represented by the panorama view whose direction is closest to it (its `pointId`),
//! with its heading, elevation and distance.

use crate::geometry::{closest_view, elevation_between, euclidean, heading_between, wrap_signed};
use crate::graph::{NavGraph, NodeId};

/// A navigable neighbour seen from a viewpoint, in absolute (scan) angles.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// The neighbour viewpoint.
    pub viewpoint: NodeId,
    /// The view (0..36) whose direction is closest to the neighbour (`pointId`).
    pub view_index: u8,
    /// Absolute heading of the neighbour, `[0, 2*pi)`, clockwise from +y.
    pub heading: f64,
    /// Elevation of the neighbour relative to the horizon.
    pub elevation: f64,
    /// Euclidean distance to the neighbour, metres.
    pub distance: f64,
}

impl Candidate {
    /// Heading of the candidate relative to an agent facing `agent_heading`, in
    /// `(-pi, pi]` (positive is to the right).
    #[inline]
    pub fn relative_heading(&self, agent_heading: f64) -> f64 {
        wrap_signed(self.heading - agent_heading)
    }

    /// Elevation of the candidate relative to the agent's elevation.
    #[inline]
    pub fn relative_elevation(&self, agent_elevation: f64) -> f64 {
        self.elevation - agent_elevation
    }
}

/// Candidates of every node of a graph, in compressed form. Each viewpoint's candidates
/// are ordered by view index, then by neighbour node, so the order is deterministic.
#[derive(Debug, Clone)]
pub struct CandidateTable {
    offsets: Vec<u32>,
    candidates: Vec<Candidate>,
}

impl CandidateTable {
    /// Computes the candidates of every node.
    pub fn build(graph: &NavGraph) -> Self {
        let mut offsets = Vec::with_capacity(graph.len() + 1);
        let mut candidates = Vec::with_capacity(graph.edge_count() * 2);
        offsets.push(0);
        for node in 0..graph.len() as NodeId {
            let from = graph.position(node);
            let start = candidates.len();
            for &target in graph.neighbours(node) {
                let to = graph.position(target);
                let heading = heading_between(from, to);
                let elevation = elevation_between(from, to);
                candidates.push(Candidate {
                    viewpoint: target,
                    view_index: closest_view(heading, elevation) as u8,
                    heading,
                    elevation,
                    distance: euclidean(from, to),
                });
            }
            candidates[start..].sort_by_key(|c| (c.view_index, c.viewpoint));
            offsets.push(candidates.len() as u32);
        }
        Self { offsets, candidates }
    }

    /// Candidates of a node.
    #[inline]
    pub fn of(&self, node: NodeId) -> &[Candidate] {
        &self.candidates[self.offsets[node as usize] as usize..self.offsets[node as usize + 1] as usize]
    }
}
