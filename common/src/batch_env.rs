//! A batched environment: a fixed number of slots, each running one episode, stepped
//! together. Episodes are dealt to slots in a seeded shuffled order, so a run is
//! deterministic given its seed and its actions. In [`EpisodeOrder::Once`] each episode
//! runs exactly once (evaluation); in [`EpisodeOrder::Cycle`] the order is reshuffled
//! every epoch and slots never run dry (training and acting).

use std::sync::Arc;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::r2r::NavEpisode;
use crate::sim::{Action, EpisodeSim, SimConfig, StepOutcome};

/// How episodes are dealt to slots.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeOrder {
    /// Every episode once; slots go idle when none are left.
    Once,
    /// Endless, reshuffled each epoch.
    #[default]
    Cycle,
}

/// Settings of a batched environment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BatchEnvConfig {
    /// Number of slots.
    pub batch_size: usize,
    /// Simulator settings.
    pub sim: SimConfig,
    /// Episode order.
    pub order: EpisodeOrder,
    /// Whether to shuffle episodes (with `seed`); otherwise they run in the given order.
    pub shuffle: bool,
    /// Seed of the episode order.
    pub seed: u64,
}

impl Default for BatchEnvConfig {
    fn default() -> Self {
        Self { batch_size: 8, sim: SimConfig::default(), order: EpisodeOrder::Cycle, shuffle: true, seed: 0 }
    }
}

/// Many episodes stepped together.
#[derive(Debug)]
pub struct BatchEnv {
    episodes: Vec<Arc<NavEpisode>>,
    config: BatchEnvConfig,
    order: Vec<usize>,
    cursor: usize,
    rng: Pcg64Mcg,
    slots: Vec<Option<EpisodeSim>>,
    outcomes: Vec<Option<StepOutcome>>,
    finished: u64,
}

impl BatchEnv {
    /// Creates the environment and deals the first episodes.
    pub fn new(episodes: Vec<Arc<NavEpisode>>, config: BatchEnvConfig) -> Result<Self> {
        if episodes.is_empty() {
            return Err(Error::InvalidAction("a batched environment needs at least one episode".into()));
        }
        if config.batch_size == 0 {
            return Err(Error::InvalidAction("batch_size must be at least 1".into()));
        }
        let mut env = Self {
            order: (0..episodes.len()).collect(),
            episodes,
            config,
            cursor: 0,
            rng: Pcg64Mcg::seed_from_u64(config.seed),
            slots: Vec::with_capacity(config.batch_size),
            outcomes: vec![None; config.batch_size],
            finished: 0,
        };
        if config.shuffle {
            env.order.shuffle(&mut env.rng);
        }
        for _ in 0..config.batch_size {
            let slot = env.next_episode().map(|e| EpisodeSim::new(e, config.sim));
            env.slots.push(slot);
        }
        Ok(env)
    }

    fn next_episode(&mut self) -> Option<Arc<NavEpisode>> {
        if self.cursor == self.order.len() {
            match self.config.order {
                EpisodeOrder::Once => return None,
                EpisodeOrder::Cycle => {
                    if self.config.shuffle {
                        self.order.shuffle(&mut self.rng);
                    }
                    self.cursor = 0;
                }
            }
        }
        let episode = self.episodes[self.order[self.cursor]].clone();
        self.cursor += 1;
        // Read the episode after next now, so its cache line is on its way by the time it is
        // dealt (episodes are dealt in shuffled order, so each one is a cold miss otherwise).
        const LOOKAHEAD: usize = 2;
        if let Some(&ahead) = self.order.get(self.cursor + LOOKAHEAD) {
            std::hint::black_box(self.episodes[ahead].start());
        }
        Some(episode)
    }

    /// The slots (`None` once an [`EpisodeOrder::Once`] environment has no more episodes).
    pub fn slots(&self) -> &[Option<EpisodeSim>] {
        &self.slots
    }

    /// Number of slots.
    pub fn batch_size(&self) -> usize {
        self.slots.len()
    }

    /// Episodes finished so far.
    pub fn episodes_finished(&self) -> u64 {
        self.finished
    }

    /// Whether every slot is idle (only in [`EpisodeOrder::Once`]).
    pub fn is_exhausted(&self) -> bool {
        self.slots.iter().all(Option::is_none)
    }

    /// Applies one action per slot (ignored for idle slots). A slot whose episode ends is
    /// handed to `on_finished` and then refilled with the next episode, so the returned
    /// outcomes describe the step just taken while the slots already show what comes next.
    pub fn step(
        &mut self,
        actions: &[Action],
        mut on_finished: impl FnMut(usize, &EpisodeSim),
    ) -> Result<&[Option<StepOutcome>]> {
        if actions.len() != self.slots.len() {
            return Err(Error::InvalidAction(format!("{} actions for {} slots", actions.len(), self.slots.len())));
        }
        for (i, &action) in actions.iter().enumerate() {
            let Some(sim) = self.slots[i].as_mut() else {
                self.outcomes[i] = None;
                continue;
            };
            let outcome = sim.step(action)?;
            self.outcomes[i] = Some(outcome);
            if outcome.done {
                self.finished += 1;
                on_finished(i, sim);
                match self.next_episode() {
                    Some(next) => {
                        if let Some(sim) = self.slots[i].as_mut() {
                            sim.reset(next);
                        }
                    }
                    None => self.slots[i] = None,
                }
            }
        }
        Ok(&self.outcomes)
    }
}
