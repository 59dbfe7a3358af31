//! Trajectory records: what an actor sends to replay for one finished episode and what
//! the learner trains on. Observations are references (scan, viewpoint, heading and the
//! candidate viewpoint ids); view features are looked up in the feature store, never
//! shipped. Every record carries the version of the policy that produced it.

use crate::policy::observation::{StepRecord, Trajectory};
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
    /// Success weighted by path length (0 for a failure; see [`crate::returns`]).
    pub spl: f64,
}

impl EpisodeOutcome {
    /// The return every step of the episode is conditioned on (see [`crate::returns`]).
    pub fn conditioning_return(&self) -> f32 {
        crate::returns::episode_return(self.success, self.spl)
    }
}

/// Navigation error recorded for an episode whose end cannot reach its goal (or that has
/// none): finite, so it crosses the wire, and far beyond any success radius.
pub const UNREACHABLE_ERROR: f64 = 1e6;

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

/// Identity of a record for [`TrajectoryRecord::from_trajectory`].
#[derive(Debug, Clone)]
pub struct RecordKey {
    /// Producer.
    pub actor_id: String,
    /// Its sequence number.
    pub sequence: u64,
    /// Weight version that acted.
    pub policy_version: u64,
    /// Return-to-go of the first step.
    pub target_return: f32,
    /// Demonstration rather than policy data.
    pub offline: bool,
}

impl TrajectoryRecord {
    /// Records a simulator trajectory: candidate ids from the scene, the behaviour
    /// log-probs and entropies when present, and the outcome measured on the graph (the
    /// last action moves to its candidate unless it is STOP).
    pub fn from_trajectory(t: &Trajectory, key: RecordKey) -> Self {
        let scene = &t.episode.scene;
        let graph = &scene.graph;
        let steps: Vec<RecordedStep> = t
            .steps
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let b = t.behaviour.get(i).copied().unwrap_or_default();
                RecordedStep {
                    viewpoint: graph.id(s.viewpoint).to_string(),
                    heading: s.heading,
                    elevation: s.elevation,
                    candidates: scene
                        .candidates_at(s.viewpoint)
                        .iter()
                        .map(|c| graph.id(c.viewpoint).to_string())
                        .collect(),
                    action: s.action.max(0) as u32,
                    reward: s.reward,
                    log_prob: b.log_prob,
                    entropy: b.entropy,
                }
            })
            .collect();
        let episode = &t.episode.episode;
        Self {
            episode_id: episode_id(&key.actor_id, key.sequence),
            actor_id: key.actor_id,
            sequence: key.sequence,
            policy_version: key.policy_version,
            instr_id: episode.instr_id.clone(),
            scan: episode.scan.clone(),
            target_return: key.target_return,
            outcome: t.outcome(),
            steps,
            offline: key.offline,
        }
    }

    /// The return the policy is conditioned on, from the stored outcome (hindsight
    /// relabelling with what the episode achieved; see [`crate::returns`]).
    pub fn conditioning_return(&self) -> f32 {
        self.outcome.conditioning_return()
    }

    /// Returns-to-go of every step: the outcome return, held fixed.
    pub fn returns_to_go(&self) -> Vec<f32> {
        crate::returns::conditioning_returns(self.steps.len(), self.conditioning_return())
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

/// The episode id of an actor's `sequence`-th trajectory (FNV-1a of both; stable across
/// retries, so a resent trajectory routes to the same shard).
pub fn episode_id(actor_id: &str, sequence: u64) -> u64 {
    let mut h = crate::fingerprint::Fnv1a::new();
    h.field(actor_id.as_bytes());
    h.field(&sequence.to_le_bytes());
    h.finish()
}
