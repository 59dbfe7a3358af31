//! Policy rollouts over a set of episodes: a batched environment in `Once` order driven by
//! [`IncrementalPolicy`], conditioned on a target return held fixed for the whole episode
//! (see [`vlngpt_common::returns`]). Greedy for evaluation, sampled for exploration. Produces
//! official-format predictions, metrics and the trajectories.
//!
//! [`rollout_ensemble`] drives several policies over the same inputs and acts on the mean of
//! their action probabilities (an ensemble of independently trained policies); [`rollout`]
//! is the one-policy case.
//!
//! Goal-blind by construction: the policy's inputs at each decision are the instruction
//! embedding, the observations (view features at the viewpoints visited), the agent's own
//! previous actions and timesteps, and the constant target. The simulator's rewards and
//! metrics (computed from the goal) are recorded with the trajectory for training and
//! scoring only; nothing computed from them feeds back into a decision.

use std::collections::HashMap;
use std::sync::Arc;

use tch::{Device, Tensor};

use super::config::PolicyConfig;
use super::inference::{ActionDistribution, IncrementalPolicy};
use super::model::VlnGpt;
use super::observation::{action_of_index, collate, Behaviour, StepRecord, Trajectory, Window};
use crate::error::{Error, Result};
use vlngpt_common::batch_env::{BatchEnv, BatchEnvConfig, EpisodeOrder};
use vlngpt_common::features::FeatureStore;
use vlngpt_common::metrics::{EpisodeMetrics, SplLength};
use vlngpt_common::predictions::Prediction;
use vlngpt_common::progress::progress_bar;
use vlngpt_common::r2r::NavEpisode;
use vlngpt_common::sim::{Action, SimConfig};

/// How to roll out.
#[derive(Debug, Clone, Copy)]
pub struct RolloutConfig {
    /// Episodes stepped together.
    pub batch_size: usize,
    /// Return the policy is conditioned on, at every step of every episode.
    pub target_return: f32,
    /// Greedy (evaluation) or sampled (exploration) actions.
    pub greedy: bool,
    /// Simulator settings.
    pub sim: SimConfig,
    /// Replace every instruction embedding by zeros (ablation: is language used?).
    pub zero_text: bool,
    /// Show how many episodes are done (a bar on a terminal, log lines elsewhere).
    pub progress: bool,
}

/// What a rollout produced, in episode order.
#[derive(Debug, Clone, Default)]
pub struct RolloutResult {
    /// Official-format predictions.
    pub predictions: Vec<Prediction>,
    /// Metrics (episodes with a goal).
    pub metrics: Vec<EpisodeMetrics>,
    /// The trajectories taken.
    pub trajectories: Vec<Trajectory>,
}

/// Rolls `model` out once over every episode. `texts` maps instr_id to its embedding.
pub fn rollout(
    model: &VlnGpt,
    episodes: &[Arc<NavEpisode>],
    texts: &HashMap<String, Vec<f32>>,
    features: &FeatureStore,
    config: &RolloutConfig,
    device: Device,
) -> Result<RolloutResult> {
    rollout_ensemble(&[model], episodes, texts, features, config, device)
}

/// The first input setting in which `b` differs from `a` (what [`collate`] builds a step's
/// inputs from), or `None` when one batch of inputs serves both.
pub fn input_mismatch(a: &PolicyConfig, b: &PolicyConfig) -> Option<&'static str> {
    if a.text_dim != b.text_dim {
        Some("text_dim")
    } else if a.view_dim != b.view_dim {
        Some("view_dim")
    } else if a.angle_repeat != b.angle_repeat {
        Some("angle_repeat")
    } else {
        None
    }
}

/// The ensemble's log-probabilities `[B, C + 1]`: the log of the members' mean probability
/// of each choice, from their log-probabilities (each `[B, C + 1]`). With one member, its own.
pub fn mean_log_probs(members: &[Tensor]) -> Tensor {
    match members {
        [one] => one.shallow_clone(),
        _ => Tensor::stack(members, 0).logsumexp([0], false) - (members.len() as f64).ln(),
    }
}

/// Rolls the ensemble `models` out once over every episode: at every step each member sees
/// the same inputs (its own history of them) and the action is chosen from the mean of their
/// probabilities ([`mean_log_probs`]). The members must take the same inputs
/// ([`input_mismatch`]); with one member this is [`rollout`].
pub fn rollout_ensemble(
    models: &[&VlnGpt],
    episodes: &[Arc<NavEpisode>],
    texts: &HashMap<String, Vec<f32>>,
    features: &FeatureStore,
    config: &RolloutConfig,
    device: Device,
) -> Result<RolloutResult> {
    let Some(model) = models.first() else {
        return Err(Error::invalid("<policies>", "an ensemble needs at least one policy"));
    };
    for (i, other) in models.iter().enumerate().skip(1) {
        if let Some(field) = input_mismatch(model.config(), other.config()) {
            return Err(Error::invalid(
                "<policies>",
                format!("policy {i} of the ensemble takes other inputs than policy 0: {field} differs"),
            ));
        }
    }
    if episodes.is_empty() {
        return Ok(RolloutResult::default());
    }
    let batch = config.batch_size.min(episodes.len()).max(1);
    let env_config =
        BatchEnvConfig { batch_size: batch, sim: config.sim, order: EpisodeOrder::Once, shuffle: false, seed: 0 };
    let mut env = BatchEnv::new(episodes.to_vec(), env_config)?;
    let index_of: HashMap<&str, usize> =
        episodes.iter().enumerate().map(|(i, e)| (e.episode.instr_id.as_str(), i)).collect();
    let zeros = vec![0f32; model.config().text_dim as usize];
    let mut policies: Vec<IncrementalPolicy> =
        models.iter().map(|m| IncrementalPolicy::new(m, batch, device)).collect();
    // The conditioning return: constant, the same for every slot and step.
    let returns = vec![[config.target_return]; batch];
    let mut timestep = vec![0i64; batch];
    let mut prev = vec![0i64; batch];
    let mut steps: Vec<Vec<StepRecord>> = vec![Vec::new(); batch];
    let mut behaviour: Vec<Vec<Behaviour>> = vec![Vec::new(); batch];
    let mut predictions: Vec<Option<Prediction>> = vec![None; episodes.len()];
    let mut metrics: Vec<Option<EpisodeMetrics>> = vec![None; episodes.len()];
    let mut trajectories: Vec<Option<Trajectory>> = vec![None; episodes.len()];
    let mut actions = vec![Action::Stop; batch];
    let bar = progress_bar(episodes.len() as u64, "episodes", "", config.progress);
    while !env.is_exhausted() {
        let stand_in = env.slots().iter().flatten().next().ok_or_else(|| Error::invalid_action("no active slot"))?;
        let mut records = Vec::with_capacity(batch);
        let mut windows = Vec::with_capacity(batch);
        for sim in env.slots() {
            let s = sim.as_ref().unwrap_or(stand_in).state();
            records.push(StepRecord {
                viewpoint: s.viewpoint,
                heading: s.heading,
                elevation: s.elevation,
                action: 0,
                reward: 0.0,
            });
        }
        for (slot, sim) in env.slots().iter().enumerate() {
            let sim = sim.as_ref().unwrap_or(stand_in);
            let episode = &sim.episode().episode;
            let text = if config.zero_text {
                zeros.as_slice()
            } else {
                texts.get(&episode.instr_id).map(Vec::as_slice).ok_or_else(|| {
                    Error::invalid("<text embeddings>", format!("no instruction embedding for {}", episode.instr_id))
                })?
            };
            windows.push(Window {
                text,
                scene: sim.scene(),
                scan: &episode.scan,
                steps: std::slice::from_ref(&records[slot]),
                returns: &returns[slot],
                first_timestep: timestep[slot],
            });
        }
        let inputs = collate(&windows, features, model.config(), device)?;
        let prev_t = Tensor::from_slice(&prev).to_device(device);
        let members: Vec<Tensor> =
            policies.iter_mut().map(|p| ActionDistribution::from_logits(&p.step(&inputs, &prev_t)).log_probs).collect();
        let dist = ActionDistribution { log_probs: mean_log_probs(&members) };
        let chosen = if config.greedy { dist.greedy() } else { dist.sample() };
        let log_probs = Vec::<f32>::try_from(dist.log_prob(&chosen).to_device(Device::Cpu))?;
        let entropies = Vec::<f32>::try_from(dist.entropy().to_device(Device::Cpu))?;
        let chosen = Vec::<i64>::try_from(chosen.to_device(Device::Cpu))?;
        for (slot, &a) in chosen.iter().enumerate() {
            actions[slot] = action_of_index(a);
            let mut record = records[slot];
            record.action = a;
            steps[slot].push(record);
            behaviour[slot].push(Behaviour { log_prob: log_probs[slot], entropy: entropies[slot] });
        }
        let mut finished = Vec::new();
        let outcomes: Vec<_> = env
            .step(&actions, |slot, sim| {
                let i = index_of[sim.episode().episode.instr_id.as_str()];
                predictions[i] = Some(sim.prediction());
                metrics[i] = sim.metrics(SplLength::Shortest);
                finished.push((slot, i, sim.episode().clone()));
            })?
            .to_vec();
        for (slot, outcome) in outcomes.iter().enumerate() {
            if let Some(o) = outcome {
                if let Some(last) = steps[slot].last_mut() {
                    last.reward = o.reward;
                }
                timestep[slot] += 1;
                prev[slot] = chosen[slot];
            }
        }
        // Idle slots (no episodes left) restart every step, so their stand-in inputs
        // never grow a history that would slide the window.
        let mut resets: Vec<usize> =
            env.slots().iter().enumerate().filter(|(_, s)| s.is_none()).map(|(i, _)| i).collect();
        bar.inc(finished.len() as u64);
        for (slot, i, episode) in finished {
            trajectories[i] = Some(Trajectory {
                episode,
                steps: std::mem::take(&mut steps[slot]),
                behaviour: std::mem::take(&mut behaviour[slot]),
            });
            timestep[slot] = 0;
            resets.push(slot);
        }
        for policy in &mut policies {
            policy.reset_rows(&resets);
        }
    }
    bar.finish_and_clear();
    Ok(RolloutResult {
        predictions: predictions.into_iter().flatten().collect(),
        metrics: metrics.into_iter().flatten().collect(),
        trajectories: trajectories.into_iter().flatten().collect(),
    })
}

#[cfg(test)]
mod tests {
    use tch::{Kind, Tensor};

    use super::mean_log_probs;

    #[test]
    fn the_ensemble_takes_the_mean_of_its_members_probabilities() {
        let a = Tensor::from_slice(&[0.5f32, 0.5, 0.2, 0.8]).view([2, 2]).log();
        let b = Tensor::from_slice(&[0.9f32, 0.1, 0.6, 0.4]).view([2, 2]).log();
        let mean = Vec::<f32>::try_from(mean_log_probs(&[a.shallow_clone(), b]).exp().view([-1])).expect("floats");
        for (got, want) in mean.iter().zip([0.7f32, 0.3, 0.4, 0.6]) {
            assert!((got - want).abs() < 1e-6, "{mean:?}");
        }
        // one member: its own log-probabilities, unchanged
        let alone = mean_log_probs(std::slice::from_ref(&a));
        assert_eq!((&alone - &a).abs().sum(Kind::Float).double_value(&[]), 0.0);
    }
}
