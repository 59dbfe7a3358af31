//! Trajectory records: what an actor sends to replay for one finished episode and what
//! the learner trains on. Observations are references (scan, viewpoint, heading and the
//! candidate viewpoint ids); view features are looked up in the feature store, never
//! shipped. Every record carries the version of the policy that produced it.

use crate::policy::observation::StepRecord;
use crate::scene::Scene;

/// One decision of an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedStep {
    /// Viewpoint id where the agent stood.
    pub viewpoint: String,
    /// Heading (radians).
    pub heading: f64,
    /// Elevation (radians).
    pub elevation: f64,
    /// Navigable candidates (viewpoint ids, simulator order).
    pub candidates: Vec<String>,
    /// Action taken: 0 = STOP, i + 1 = candidate i.
    pub action: u32,
    /// Reward received.
    pub reward: f32,
    /// Behaviour log-probability of the action.
    pub log_prob: f32,
    /// Entropy of the behaviour distribution.
    pub entropy: f32,
}

/// How the episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EpisodeOutcome {
    /// Stopped within the success radius.
    pub success: bool,
    /// Distance to the goal at the end (metres).
    pub nav_error: f64,
    /// Path length (metres).
    pub path_length: f64,
    /// Sum of rewards.
    pub total_return: f32,
}

/// A finished episode.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryRecord {
    /// Unique id (routing key of the replay shards).
    pub episode_id: u64,
    /// Producer.
    pub actor_id: String,
    /// Per-actor sequence number (idempotency key with `actor_id`).
    pub sequence: u64,
    /// Weight version that chose the actions.
    pub policy_version: u64,
    /// Instruction id.
    pub instr_id: String,
    /// Scan id.
    pub scan: String,
    /// Return-to-go conditioning the first step.
    pub target_return: f32,
    /// The steps.
    pub steps: Vec<RecordedStep>,
    /// The end.
    pub outcome: EpisodeOutcome,
    /// A demonstration from the offline dataset rather than policy data.
    pub offline: bool,
}

impl TrajectoryRecord {
    /// Returns-to-go recomputed from the stored rewards (hindsight relabelling).
    pub fn returns_to_go(&self) -> Vec<f32> {
        let mut out = vec![0f32; self.steps.len()];
        let mut acc = 0f32;
        for (i, s) in self.steps.iter().enumerate().rev() {
            acc += s.reward;
            out[i] = acc;
        }
        out
    }

    /// Resolves the steps against the scene's graph, checking each stored candidate set
    /// against the scene's (a record from a different graph is refused).
    pub fn step_records(&self, scene: &Scene) -> Result<Vec<StepRecord>, String> {
        self.steps
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let node = scene
                    .graph
                    .try_node(&s.viewpoint)
                    .ok_or_else(|| format!("step {i}: viewpoint {} is not in scan {}", s.viewpoint, self.scan))?;
                let here = scene.candidates_at(node);
                if here.len() != s.candidates.len()
                    || here.iter().zip(&s.candidates).any(|(c, id)| scene.graph.id(c.viewpoint) != id)
                {
                    return Err(format!("step {i}: candidates at {} differ from the scene's", s.viewpoint));
                }
                if s.action as usize > here.len() {
                    return Err(format!("step {i}: action {} with {} candidates", s.action, here.len()));
                }
                Ok(StepRecord {
                    viewpoint: node,
                    heading: s.heading,
                    elevation: s.elevation,
                    action: i64::from(s.action),
                    reward: s.reward,
                })
            })
            .collect()
    }
}
