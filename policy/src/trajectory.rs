//! Trajectory records and the simulator: a rollout's [`Trajectory`] becomes a
//! [`TrajectoryRecord`] (the plain model of `vlngpt-proto`, re-exported here), and a record
//! is resolved back against its scene for training.

pub use vlngpt_proto::trajectory::{episode_id, EpisodeOutcome, RecordedStep, TrajectoryRecord, UNREACHABLE_ERROR};

use crate::observation::{StepRecord, Trajectory};
use vlngpt_common::scene::Scene;

/// Identity of a record for [`RecordExt::from_trajectory`].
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

/// What the simulator side adds to a [`TrajectoryRecord`].
pub trait RecordExt: Sized {
    /// Records a simulator trajectory: candidate ids from the scene, the behaviour
    /// log-probs and entropies when present, and the outcome measured on the graph (the
    /// last action moves to its candidate unless it is STOP).
    fn from_trajectory(t: &Trajectory, key: RecordKey) -> Self;

    /// Resolves the steps against the scene's graph, checking each stored candidate set
    /// against the scene's (a record from a different graph is refused).
    fn step_records(&self, scene: &Scene) -> Result<Vec<StepRecord>, String>;
}

impl RecordExt for TrajectoryRecord {
    fn from_trajectory(t: &Trajectory, key: RecordKey) -> Self {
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

    fn step_records(&self, scene: &Scene) -> Result<Vec<StepRecord>, String> {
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
