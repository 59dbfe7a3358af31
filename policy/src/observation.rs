//! From simulator states to model inputs: a step record (where the agent stood, what it
//! did, what it got), expert trajectories from the shortest-path teacher, and collation of
//! step windows into a [`SequenceBatch`] with features looked up in the feature store.
//!
//! Action indices: 0 is STOP, `i + 1` is candidate `i` of the viewpoint (in the order of
//! [`vlngpt_common::candidates::CandidateTable`]).

use std::sync::Arc;

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use super::config::PolicyConfig;
use super::model::SequenceBatch;
use crate::error::{Error, Result};
use crate::trajectory::{EpisodeOutcome, UNREACHABLE_ERROR};
use vlngpt_common::features::FeatureStore;
use vlngpt_common::geometry::{view_angle_features, write_angle_feature, NUM_VIEWS};
use vlngpt_common::graph::NodeId;
use vlngpt_common::metrics::{score_episode, SplLength};
use vlngpt_common::r2r::NavEpisode;
use vlngpt_common::returns::{conditioning_returns, Relabel};
use vlngpt_common::scene::Scene;
use vlngpt_common::sim::{Action, EpisodeSim, SimConfig};

/// One step of a trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepRecord {
    /// Where the agent stood.
    pub viewpoint: NodeId,
    /// Its heading.
    pub heading: f64,
    /// Its elevation.
    pub elevation: f64,
    /// The action taken (0 = STOP, i + 1 = candidate i).
    pub action: i64,
    /// The reward received.
    pub reward: f32,
}

/// Model action index of a simulator action.
pub fn action_index(action: Action) -> i64 {
    match action {
        Action::Stop => 0,
        Action::Move(i) => i as i64 + 1,
    }
}

/// Simulator action of a model action index.
pub fn action_of_index(index: i64) -> Action {
    if index <= 0 {
        Action::Stop
    } else {
        Action::Move(index as usize - 1)
    }
}

/// A whole episode's steps.
#[derive(Debug, Clone)]
pub struct Trajectory {
    /// The episode.
    pub episode: Arc<NavEpisode>,
    /// Its steps, in order.
    pub steps: Vec<StepRecord>,
    /// The behaviour policy's log-probability of each action and its entropy (empty for
    /// expert trajectories).
    pub behaviour: Vec<Behaviour>,
}

/// What the behaviour policy knew when it acted.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Behaviour {
    /// Log-probability of the action taken.
    pub log_prob: f32,
    /// Entropy of the action distribution.
    pub entropy: f32,
}

impl Trajectory {
    /// The nodes the agent stood on, start first, ending where the last action led (a last
    /// move is taken to its candidate), without repeats of consecutive nodes.
    pub fn visited_nodes(&self) -> Vec<NodeId> {
        let scene = &self.episode.scene;
        let mut nodes: Vec<NodeId> = self.steps.iter().map(|s| s.viewpoint).collect();
        if let Some(last) = self.steps.last() {
            if let Action::Move(i) = action_of_index(last.action) {
                if let Some(c) = scene.candidates_at(last.viewpoint).get(i) {
                    nodes.push(c.viewpoint);
                }
            }
        }
        nodes.dedup();
        nodes
    }

    /// How the episode ended, measured on the graph against the episode's goal (a failure
    /// at an infinite-like distance for an episode without one).
    pub fn outcome(&self) -> EpisodeOutcome {
        let scene = &self.episode.scene;
        let nodes = self.visited_nodes();
        let total_return = self.total_return();
        let path_length = scene.paths.path_length(&nodes);
        match (nodes.last(), self.episode.goal()) {
            (Some(_), Some(_)) => {
                let m = score_episode(
                    &scene.paths,
                    &self.episode.episode.instr_id,
                    &nodes,
                    &self.episode.path,
                    SplLength::Shortest,
                );
                let nav_error = if m.nav_error.is_finite() { m.nav_error } else { UNREACHABLE_ERROR };
                EpisodeOutcome { success: m.success > 0.5, nav_error, path_length, total_return, spl: m.spl }
            }
            _ => EpisodeOutcome { success: false, nav_error: UNREACHABLE_ERROR, path_length, total_return, spl: 0.0 },
        }
    }

    /// The return every step is conditioned on (the outcome, see [`vlngpt_common::returns`]).
    pub fn conditioning_return(&self) -> f32 {
        self.outcome().conditioning_return()
    }

    /// Return-to-go at every step: the episode's outcome return, held fixed.
    pub fn returns_to_go(&self) -> Vec<f32> {
        conditioning_returns(self.steps.len(), self.conditioning_return())
    }

    /// Returns-to-go of every step in hindsight under `relabel`, from the outcome measured
    /// against the episode's goal ([`Relabel::SplToGo`]: per step, [`spl_to_go_returns`]; 0
    /// everywhere for an episode without a goal).
    pub fn relabelled_returns(&self, relabel: Relabel) -> Vec<f32> {
        let outcome = self.outcome();
        match (relabel.held_fixed(), self.episode.goal()) {
            (true, _) => conditioning_returns(self.steps.len(), relabel.episode_return(outcome.success, outcome.spl)),
            (false, Some(goal)) => spl_to_go_returns(&self.episode.scene, &self.steps, goal, outcome.success),
            (false, None) => vec![0.0; self.steps.len()],
        }
    }

    /// Sum of rewards.
    pub fn total_return(&self) -> f32 {
        self.steps.iter().map(|s| s.reward).sum()
    }
}

/// Returns-to-go of an episode's `steps` in `scene` under the `spl-to-go` relabelling
/// ([`vlngpt_common::returns::spl_to_go`]): at every step the SPL of the rest of the
/// episode towards `goal`, from the scene's shortest distances and the moves the agent made
/// (a last step that moves, at the step limit, is taken to its candidate).
pub fn spl_to_go_returns(scene: &Scene, steps: &[StepRecord], goal: NodeId, success: bool) -> Vec<f32> {
    let to_goal: Vec<f64> = steps.iter().map(|s| scene.paths.distance(s.viewpoint, goal)).collect();
    let last_move = |s: &StepRecord| match action_of_index(s.action) {
        Action::Move(i) => scene.candidates_at(s.viewpoint).get(i).map(|c| c.viewpoint),
        Action::Stop => None,
    };
    let moved: Vec<f64> = steps
        .iter()
        .zip(steps.iter().skip(1).map(|b| Some(b.viewpoint)).chain([None]))
        .map(|(a, b)| b.or_else(|| last_move(a)).map_or(0.0, |b| scene.paths.distance(a.viewpoint, b)))
        .collect();
    vlngpt_common::returns::spl_to_go(success, &to_goal, &moved)
}

/// Rolls the shortest-path teacher through an episode.
pub fn expert_trajectory(episode: &Arc<NavEpisode>, sim: SimConfig) -> Result<Trajectory> {
    Ok(teacher_rollout(episode, sim, |expert, _| expert)?.0)
}

/// Rolls the teacher through an episode, taking at each step the action `choose` makes of
/// the teacher's action and the number of candidates; also returns the teacher's action
/// (as an index) at every step.
fn teacher_rollout(
    episode: &Arc<NavEpisode>,
    sim: SimConfig,
    mut choose: impl FnMut(Action, usize) -> Action,
) -> Result<(Trajectory, Vec<i64>)> {
    let mut env = EpisodeSim::new(episode.clone(), sim);
    let mut steps = Vec::new();
    let mut teacher = Vec::new();
    while !env.is_done() {
        let state = env.state();
        let expert = env.expert_action().ok_or_else(|| {
            Error::invalid_action(format!(
                "{}: no expert action (no goal, or goal unreachable)",
                episode.episode.instr_id
            ))
        })?;
        let action = choose(expert, env.candidates().len());
        teacher.push(action_index(expert));
        let outcome = env.step(action)?;
        steps.push(StepRecord {
            viewpoint: state.viewpoint,
            heading: state.heading,
            elevation: state.elevation,
            action: action_index(action),
            reward: outcome.reward,
        });
    }
    Ok((Trajectory { episode: episode.clone(), steps, behaviour: Vec::new() }, teacher))
}

/// Rolls a noisy teacher through an episode: at each step the shortest-path teacher's
/// action with probability `1 - noise`, else an action drawn uniformly among STOP and the
/// candidates. The trajectory records the actions taken (its outcome return is what they
/// achieved: see [`vlngpt_common::returns`]), so pre-training sees the failures and detours that
/// online exploration will produce.
pub fn noisy_expert_trajectory(
    episode: &Arc<NavEpisode>,
    sim: SimConfig,
    noise: f64,
    rng: &mut impl rand::Rng,
) -> Result<Trajectory> {
    Ok(noisy_expert_rollout(episode, sim, noise, rng)?.0)
}

/// [`noisy_expert_trajectory`], with the shortest-path teacher's action (as an index) at
/// every state it visited: the labels of DART-style imitation (Laskey et al. 2017), where the
/// noise only chooses which states are seen and the teacher says what to do in each.
pub fn noisy_expert_rollout(
    episode: &Arc<NavEpisode>,
    sim: SimConfig,
    noise: f64,
    rng: &mut impl rand::Rng,
) -> Result<(Trajectory, Vec<i64>)> {
    teacher_rollout(episode, sim, |expert, candidates| {
        if rng.random_bool(noise.clamp(0.0, 1.0)) {
            action_of_index(rng.random_range(0..=candidates) as i64)
        } else {
            expert
        }
    })
}

/// Where a training window of K steps starts in a trajectory.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WindowStart {
    /// At the episode's first step when the episode fits in K steps (it always does for
    /// R2R's 15-step limit and the default K of 16), else uniformly among the starts that
    /// keep a full window: training sees the same history as a rollout.
    #[default]
    Episode,
    /// Uniformly at any step (Decision-Transformer style; windows may lack the history
    /// a rollout has at that step).
    Uniform,
}

impl std::str::FromStr for WindowStart {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "episode" => Ok(Self::Episode),
            "uniform" => Ok(Self::Uniform),
            other => Err(format!("unknown window start '{other}' (expected episode or uniform)")),
        }
    }
}

impl WindowStart {
    /// The first step of a window of `k` steps in a trajectory of `len` steps (`len > 0`).
    pub fn pick(self, len: usize, k: usize, rng: &mut impl rand::Rng) -> usize {
        match self {
            WindowStart::Episode if len <= k => 0,
            WindowStart::Episode => rng.random_range(0..=len - k),
            WindowStart::Uniform => rng.random_range(0..len.max(1)),
        }
    }
}

/// A window of consecutive steps of one trajectory, with its instruction embedding.
#[derive(Debug, Clone, Copy)]
pub struct Window<'a> {
    /// Instruction embedding.
    pub text: &'a [f32],
    /// The scene.
    pub scene: &'a Scene,
    /// Scan id (for features).
    pub scan: &'a str,
    /// The steps.
    pub steps: &'a [StepRecord],
    /// Return-to-go of each step.
    pub returns: &'a [f32],
    /// Timestep of the first step.
    pub first_timestep: i64,
}

impl<'a> Window<'a> {
    /// The window of at most `len` steps from `start` of a trajectory's `steps` and their
    /// `returns` (the one way pre-training and fine-tuning cut windows).
    pub fn cut(
        text: &'a [f32],
        scene: &'a Scene,
        scan: &'a str,
        steps: &'a [StepRecord],
        returns: &'a [f32],
        start: usize,
        len: usize,
    ) -> Self {
        let end = (start + len).min(steps.len());
        Self {
            text,
            scene,
            scan,
            steps: &steps[start..end],
            returns: &returns[start..end],
            first_timestep: start as i64,
        }
    }
}

/// Collates windows into a left-padded batch on `device`.
pub fn collate(
    windows: &[Window<'_>],
    features: &FeatureStore,
    config: &PolicyConfig,
    device: Device,
) -> Result<SequenceBatch> {
    let b = windows.len();
    let t = windows.iter().map(|w| w.steps.len()).max().unwrap_or(1).max(1);
    let v = config.view_dim as usize;
    let a = config.angle_dim() as usize;
    let repeat = config.angle_repeat as usize;
    let td = config.text_dim as usize;
    if features.dim() != v {
        return Err(Error::features(
            "<feature store>",
            format!("features are {} wide, the policy expects {v}", features.dim()),
        ));
    }
    let c = windows
        .iter()
        .flat_map(|w| w.steps.iter().map(move |s| w.scene.candidates_at(s.viewpoint).len()))
        .max()
        .unwrap_or(0)
        .max(1);
    let mut text = vec![0f32; b * td];
    let mut views = vec![0f32; b * t * NUM_VIEWS * v];
    let mut view_angles = vec![0f32; b * t * NUM_VIEWS * a];
    let mut cand_feats = vec![0f32; b * t * c * v];
    let mut cand_angles = vec![0f32; b * t * c * a];
    let mut cand_mask = vec![false; b * t * (c + 1)];
    let mut actions = vec![0i64; b * t];
    let mut returns = vec![0f32; b * t];
    let mut timesteps = vec![0i64; b * t];
    let mut step_mask = vec![false; b * t];
    for (i, w) in windows.iter().enumerate() {
        if w.text.len() != td {
            return Err(Error::invalid(
                "<text embeddings>",
                format!("embedding of width {}, the policy expects {td}", w.text.len()),
            ));
        }
        text[i * td..(i + 1) * td].copy_from_slice(w.text);
        let pad = t - w.steps.len();
        for (k, s) in w.steps.iter().enumerate() {
            let slot = i * t + pad + k;
            let viewpoint = w.scene.graph.id(s.viewpoint);
            let f = features
                .get(w.scan, viewpoint)?
                .ok_or_else(|| Error::features("<feature store>", format!("no features for {}_{viewpoint}", w.scan)))?;
            views[slot * NUM_VIEWS * v..(slot + 1) * NUM_VIEWS * v].copy_from_slice(&f);
            view_angles[slot * NUM_VIEWS * a..(slot + 1) * NUM_VIEWS * a]
                .copy_from_slice(&view_angle_features(s.heading, repeat));
            let candidates = w.scene.candidates_at(s.viewpoint);
            cand_mask[slot * (c + 1)] = true;
            for (j, cand) in candidates.iter().enumerate() {
                let view = cand.view_index as usize;
                let dst = (slot * c + j) * v;
                cand_feats[dst..dst + v].copy_from_slice(&f[view * v..(view + 1) * v]);
                let dst = (slot * c + j) * a;
                write_angle_feature(
                    cand.relative_heading(s.heading),
                    cand.elevation,
                    repeat,
                    &mut cand_angles[dst..dst + a],
                );
                cand_mask[slot * (c + 1) + j + 1] = true;
            }
            actions[slot] = s.action;
            returns[slot] = w.returns[k];
            timesteps[slot] = w.first_timestep + k as i64;
            step_mask[slot] = true;
        }
    }
    let (b, t, c, v, a) = (b as i64, t as i64, c as i64, v as i64, a as i64);
    let f = |data: &[f32], shape: &[i64]| Tensor::from_slice(data).view(shape).to_device(device);
    Ok(SequenceBatch {
        text: f(&text, &[b, td as i64]),
        views: f(&views, &[b, t, NUM_VIEWS as i64, v]),
        view_angles: f(&view_angles, &[b, t, NUM_VIEWS as i64, a]),
        cand_feats: f(&cand_feats, &[b, t, c, v]),
        cand_angles: f(&cand_angles, &[b, t, c, a]),
        cand_mask: Tensor::from_slice(&cand_mask).view([b, t, c + 1]).to_device(device),
        actions: Tensor::from_slice(&actions).view([b, t]).to_device(device),
        returns: f(&returns, &[b, t]),
        timesteps: Tensor::from_slice(&timesteps).view([b, t]).to_device(device),
        step_mask: Tensor::from_slice(&step_mask).view([b, t]).to_device(device),
    })
}
