//! Rewards of the strongest R2R fine-tuning recipes, per step of an episode.
//!
//! - EnvDrop (default): a move earns +1 or -1 by the sign of the change in shortest-path
//!   distance to the goal (0 if unchanged, where EnvDrop raises); STOP earns +2 within
//!   3 m of the goal, else -2.
//! - HAMT: as EnvDrop plus nDTW shaping — a move adds the change in nDTW of the path so
//!   far, a successful STOP adds 2 x nDTW, and a move away from the goal when within 1 m
//!   of it costs 2 x (1 - distance).

use serde::{Deserialize, Serialize};

use crate::graph::NodeId;
use crate::metrics::{ndtw, SUCCESS_RADIUS};
use crate::shortest_paths::ShortestPaths;

/// Which reward function an environment uses.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardKind {
    /// EnvDrop's progress reward.
    #[default]
    EnvDrop,
    /// HAMT's reward with nDTW shaping.
    Hamt,
}

impl std::str::FromStr for RewardKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "envdrop" | "env_drop" => Ok(Self::EnvDrop),
            "hamt" => Ok(Self::Hamt),
            other => Err(format!("unknown reward '{other}' (expected envdrop or hamt)")),
        }
    }
}

/// Per-episode reward state (the previous distance to goal and nDTW).
#[derive(Debug, Clone)]
pub struct RewardTracker {
    kind: RewardKind,
    goal: NodeId,
    last_distance: f64,
    last_ndtw: f64,
}

impl RewardTracker {
    /// Starts tracking an episode at `start` towards `goal` with reference path `reference`.
    pub fn new(kind: RewardKind, paths: &ShortestPaths, start: NodeId, goal: NodeId, reference: &[NodeId]) -> Self {
        let last_ndtw = match kind {
            RewardKind::EnvDrop => 0.0,
            RewardKind::Hamt => ndtw(paths, &[start], reference),
        };
        Self { kind, goal, last_distance: paths.distance(goal, start), last_ndtw }
    }

    /// Reward of a move; `path` is the visited nodes including the one just reached.
    pub fn on_move(&mut self, paths: &ShortestPaths, path: &[NodeId], reference: &[NodeId]) -> f32 {
        let goal = self.goal;
        let Some(&at) = path.last() else { return 0.0 };
        // Graphs are undirected, so d(at, goal) = d(goal, at): reading the goal's row keeps
        // an episode's lookups within one contiguous row.
        let distance = paths.distance(goal, at);
        let progress = self.last_distance - distance;
        let sign = if progress > 0.0 {
            1.0
        } else if progress < 0.0 {
            -1.0
        } else {
            0.0
        };
        let reward = match self.kind {
            RewardKind::EnvDrop => sign,
            RewardKind::Hamt => {
                let current = ndtw(paths, path, reference);
                let mut r = sign + (current - self.last_ndtw);
                if self.last_distance <= 1.0 && distance - self.last_distance > 0.0 {
                    r -= (1.0 - self.last_distance) * 2.0;
                }
                self.last_ndtw = current;
                r
            }
        };
        self.last_distance = distance;
        reward as f32
    }

    /// Reward of STOP at the end of `path`.
    pub fn on_stop(&mut self, paths: &ShortestPaths, path: &[NodeId], reference: &[NodeId]) -> f32 {
        let goal = self.goal;
        let Some(&at) = path.last() else { return 0.0 };
        let success = paths.distance(goal, at) < SUCCESS_RADIUS;
        let reward = match (self.kind, success) {
            (_, false) => -2.0,
            (RewardKind::EnvDrop, true) => 2.0,
            (RewardKind::Hamt, true) => 2.0 + 2.0 * ndtw(paths, path, reference),
        };
        reward as f32
    }
}
