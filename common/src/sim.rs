//! The panoramic R2R simulator for one episode, behaving like the Matterport3D simulator
//! in discretised mode as HAMT/EnvDrop drive it: the agent stands at a viewpoint with a
//! heading and elevation; each step moves to one navigable candidate (then faces that
//! candidate's view) or stops; an episode ends on STOP or after `max_steps` actions.
//!
//! The start heading is snapped to the nearest of the 12 discrete headings and the start
//! elevation is 0, as the simulator does in discretised mode.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::candidates::Candidate;
use crate::error::{Error, Result};
use crate::geometry::{view_elevation, view_heading, view_index};
use crate::graph::NodeId;
use crate::metrics::{score_episode, EpisodeMetrics, SplLength};
use crate::predictions::Prediction;
use crate::r2r::NavEpisode;
use crate::reward::{RewardKind, RewardTracker};
use crate::scene::Scene;

/// Default maximum number of actions per episode (HAMT's 15).
pub const DEFAULT_MAX_STEPS: usize = 15;

/// Simulator settings shared by all episodes of an environment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    /// Maximum number of actions (moves or STOP) per episode.
    pub max_steps: usize,
    /// Reward function.
    pub reward: RewardKind,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self { max_steps: DEFAULT_MAX_STEPS, reward: RewardKind::EnvDrop }
    }
}

/// An agent action: STOP, or move to the candidate with this index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Action {
    /// End the episode here.
    Stop,
    /// Move to `candidates()[i]`.
    Move(usize),
}

/// Where the agent is and where it looks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    /// Current viewpoint.
    pub viewpoint: NodeId,
    /// Heading, radians in `[0, 2*pi)`.
    pub heading: f64,
    /// Elevation, radians.
    pub elevation: f64,
}

impl AgentState {
    /// The view index (0..36) the agent faces.
    pub fn view_index(&self) -> usize {
        view_index(self.heading, self.elevation)
    }
}

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// Reward of the step.
    pub reward: f32,
    /// Whether the episode has ended.
    pub done: bool,
}

/// One running episode.
#[derive(Debug, Clone)]
pub struct EpisodeSim {
    episode: Arc<NavEpisode>,
    config: SimConfig,
    state: AgentState,
    trajectory: Vec<AgentState>,
    visited: Vec<NodeId>,
    actions: usize,
    stopped: bool,
    done: bool,
    total_reward: f32,
    reward: Option<RewardTracker>,
}

impl EpisodeSim {
    /// Starts an episode.
    pub fn new(episode: Arc<NavEpisode>, config: SimConfig) -> Self {
        let mut sim = Self {
            state: AgentState { viewpoint: episode.start(), heading: 0.0, elevation: 0.0 },
            episode: episode.clone(),
            config,
            trajectory: Vec::with_capacity(config.max_steps + 1),
            visited: Vec::with_capacity(config.max_steps + 1),
            actions: 0,
            stopped: false,
            done: false,
            total_reward: 0.0,
            reward: None,
        };
        sim.reset(episode);
        sim
    }

    /// Restarts this simulator on another episode, reusing its buffers.
    pub fn reset(&mut self, episode: Arc<NavEpisode>) {
        self.state = AgentState { viewpoint: episode.start(), heading: episode.start_heading(), elevation: 0.0 };
        self.trajectory.clear();
        self.trajectory.push(self.state);
        self.visited.clear();
        self.visited.push(self.state.viewpoint);
        self.actions = 0;
        self.stopped = false;
        self.done = self.config.max_steps == 0;
        self.total_reward = 0.0;
        self.reward = episode.goal().map(|goal| {
            RewardTracker::new(self.config.reward, &episode.scene.paths, episode.start(), goal, &episode.path)
        });
        self.episode = episode;
    }

    /// The episode.
    pub fn episode(&self) -> &Arc<NavEpisode> {
        &self.episode
    }

    /// The scene.
    pub fn scene(&self) -> &Scene {
        &self.episode.scene
    }

    /// The agent's state.
    pub fn state(&self) -> AgentState {
        self.state
    }

    /// Navigable candidates at the current viewpoint.
    #[inline]
    pub fn candidates(&self) -> &[Candidate] {
        self.episode.scene.candidates_at(self.state.viewpoint)
    }

    /// Whether the episode has ended.
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// Whether the agent chose STOP (rather than running out of steps).
    pub fn stopped(&self) -> bool {
        self.stopped
    }

    /// Actions taken so far.
    pub fn actions_taken(&self) -> usize {
        self.actions
    }

    /// Sum of the rewards so far.
    pub fn total_reward(&self) -> f32 {
        self.total_reward
    }

    /// The trajectory so far, start first.
    pub fn trajectory(&self) -> &[AgentState] {
        &self.trajectory
    }

    /// Visited nodes, start first.
    pub fn visited(&self) -> &[NodeId] {
        &self.visited
    }

    /// Shortest-path distance from the agent to the goal.
    pub fn distance_to_goal(&self) -> Option<f64> {
        self.episode.goal().map(|g| self.episode.scene.paths.distance(self.state.viewpoint, g))
    }

    /// The expert's action: the shortest-path next hop, STOP at the goal; `None` for an
    /// episode without a goal or one whose goal is unreachable.
    pub fn expert_action(&self) -> Option<Action> {
        self.episode.scene.teacher_action(self.state.viewpoint, self.episode.goal()?)
    }

    /// Takes an action.
    pub fn step(&mut self, action: Action) -> Result<StepOutcome> {
        if self.done {
            return Err(Error::InvalidAction(format!("episode {} has ended", self.episode.episode.instr_id)));
        }
        let reward = match action {
            Action::Stop => {
                self.stopped = true;
                self.done = true;
                match self.reward.as_mut() {
                    Some(tracker) => tracker.on_stop(&self.episode.scene.paths, &self.visited, &self.episode.path),
                    None => 0.0,
                }
            }
            Action::Move(index) => {
                let candidates = self.episode.scene.candidates_at(self.state.viewpoint);
                let Some(candidate) = candidates.get(index) else {
                    return Err(Error::InvalidAction(format!(
                        "candidate {index} of {} at viewpoint {}",
                        candidates.len(),
                        self.episode.scene.graph.id(self.state.viewpoint)
                    )));
                };
                let view = candidate.view_index as usize;
                self.state = AgentState {
                    viewpoint: candidate.viewpoint,
                    heading: view_heading(view),
                    elevation: view_elevation(view),
                };
                self.trajectory.push(self.state);
                self.visited.push(self.state.viewpoint);
                match self.reward.as_mut() {
                    Some(tracker) => tracker.on_move(&self.episode.scene.paths, &self.visited, &self.episode.path),
                    None => 0.0,
                }
            }
        };
        self.actions += 1;
        if self.actions >= self.config.max_steps {
            self.done = true;
        }
        self.total_reward += reward;
        Ok(StepOutcome { reward, done: self.done })
    }

    /// The trajectory in the official prediction format.
    pub fn prediction(&self) -> Prediction {
        let graph = &self.episode.scene.graph;
        Prediction {
            instr_id: self.episode.episode.instr_id.clone(),
            trajectory: self
                .trajectory
                .iter()
                .map(|s| (graph.id(s.viewpoint).to_string(), s.heading, s.elevation))
                .collect(),
        }
    }

    /// Metrics of the trajectory so far; `None` without a goal.
    pub fn metrics(&self, spl_length: SplLength) -> Option<EpisodeMetrics> {
        self.episode.goal()?;
        Some(score_episode(
            &self.episode.scene.paths,
            &self.episode.episode.instr_id,
            &self.visited,
            &self.episode.path,
            spl_length,
        ))
    }
}
