//! Baseline agents and the loop that runs any agent over a split: `stop` (stays at the
//! start), `random` (a fixed number of uniformly random moves, then STOP, as the random
//! baseline of the R2R paper), and `shortest` (the expert: the shortest path to the goal).

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use crate::batch_env::{BatchEnv, BatchEnvConfig, EpisodeOrder};
use crate::error::Result;
use crate::fingerprint::Fnv1a;
use crate::metrics::{EpisodeMetrics, SplLength};
use crate::predictions::Prediction;
use crate::progress::progress_bar;
use crate::r2r::NavEpisode;
use crate::sim::{Action, EpisodeSim, SimConfig};

/// The baseline agents.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Baseline {
    /// STOP at once.
    Stop,
    /// Random moves, then STOP.
    Random,
    /// Follow the shortest path (needs ground truth).
    Shortest,
}

impl std::str::FromStr for Baseline {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "stop" => Ok(Self::Stop),
            "random" => Ok(Self::Random),
            "shortest" => Ok(Self::Shortest),
            other => Err(format!("unknown agent '{other}' (expected stop, random or shortest)")),
        }
    }
}

/// Moves the random agent makes before stopping (the R2R paper's random baseline walks
/// five steps).
pub const RANDOM_MOVES: usize = 5;

/// What running an agent over a split produced.
#[derive(Debug, Clone)]
pub struct Rollouts {
    /// Official-format predictions, in episode order.
    pub predictions: Vec<Prediction>,
    /// Per-episode metrics (empty for splits without ground truth).
    pub metrics: Vec<EpisodeMetrics>,
    /// Sum of rewards per episode.
    pub returns: Vec<f32>,
}

/// Runs a baseline over episodes, each exactly once, `batch_size` at a time.
pub fn run_baseline(
    episodes: &[Arc<NavEpisode>],
    agent: Baseline,
    sim: SimConfig,
    batch_size: usize,
    seed: u64,
    progress: bool,
) -> Result<Rollouts> {
    let config = BatchEnvConfig { batch_size, sim, order: EpisodeOrder::Once, shuffle: false, seed };
    let mut env = BatchEnv::new(episodes.to_vec(), config)?;
    let index_of: std::collections::HashMap<&str, usize> =
        episodes.iter().enumerate().map(|(i, e)| (e.episode.instr_id.as_str(), i)).collect();
    let mut predictions: Vec<Option<Prediction>> = vec![None; episodes.len()];
    let mut metrics: Vec<Option<EpisodeMetrics>> = vec![None; episodes.len()];
    let mut returns = vec![0f32; episodes.len()];
    let bar = progress_bar(episodes.len() as u64, &format!("{agent:?}").to_lowercase(), " episodes", progress);
    let mut actions = vec![Action::Stop; env.batch_size()];
    while !env.is_exhausted() {
        for (slot, sim) in env.slots().iter().enumerate() {
            actions[slot] = match sim {
                Some(sim) => act(agent, sim, seed),
                None => Action::Stop,
            };
        }
        env.step(&actions, |_, sim| {
            let i = index_of[sim.episode().episode.instr_id.as_str()];
            predictions[i] = Some(sim.prediction());
            metrics[i] = sim.metrics(SplLength::Shortest);
            returns[i] = sim.total_reward();
            bar.inc(1);
        })?;
    }
    bar.finish_and_clear();
    Ok(Rollouts {
        predictions: predictions.into_iter().flatten().collect(),
        metrics: metrics.into_iter().flatten().collect(),
        returns,
    })
}

/// The baseline's action in the current state. The random agent draws from a generator
/// seeded by the run seed, the episode and the step, so it does not depend on batching.
pub fn act(agent: Baseline, sim: &EpisodeSim, seed: u64) -> Action {
    match agent {
        Baseline::Stop => Action::Stop,
        Baseline::Shortest => sim.expert_action().unwrap_or(Action::Stop),
        Baseline::Random => {
            let n = sim.candidates().len();
            if sim.actions_taken() >= RANDOM_MOVES || n == 0 {
                return Action::Stop;
            }
            let h = Fnv1a::seeded(seed)
                .field(sim.episode().episode.instr_id.as_bytes())
                .update(&sim.actions_taken().to_le_bytes())
                .finish();
            let mut rng = Pcg64Mcg::seed_from_u64(h);
            Action::Move(rng.random_range(0..n))
        }
    }
}
