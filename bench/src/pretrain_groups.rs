//! Pre-training steps per second with the batch sent through the model whole (padded to
//! its longest window) and in parts of similar window length (`length_groups`), on the
//! embedded environment's default houses with expert windows only and with a share of
//! DART-labelled noisy-teacher windows, which are longer. Rounds alternate between the
//! settings so each sees the same machine conditions; medians over the rounds.

use std::time::Instant;

use serde_json::{json, Value};
use tch::Device;
use vlngpt_common::dataset::NavData;
use vlngpt_common::embedded::{EmbeddedConfig, EmbeddedEnv};
use vlngpt_learner::pretrain::{PerturbedLabels, PretrainConfig, Pretrainer};
use vlngpt_policy::config::Preset;
use vlngpt_policy::text::hash::HashEncoder;
use vlngpt_policy::text::TextEncoder;

use crate::median;

/// Length groups compared against the whole batch (1).
pub const GROUPS: [usize; 3] = [1, 2, 4];

/// Runs the comparison: `rounds` alternating rounds of `steps` timed steps per setting.
pub fn run(rounds: usize, steps: usize) -> anyhow::Result<Value> {
    let env = EmbeddedEnv::generate(&EmbeddedConfig::default())?;
    let data = NavData::from_embedded(&env)?;
    let encoder = HashEncoder::new(384);
    let episodes = data.instruction_episodes(|_| true)?;
    let texts = vlngpt_policy::text::cache::embed_episodes(&encoder, &episodes.iter().collect::<Vec<_>>(), None)?;
    let mut results = serde_json::Map::new();
    for (name, fraction) in [("experts", 0.0), ("dart-0.3", 0.3)] {
        let mut trainers = GROUPS
            .iter()
            .map(|&groups| {
                let mut config = PretrainConfig::for_preset(Preset::Small);
                config.perturbed_fraction = fraction;
                config.perturbed_labels = PerturbedLabels::Teacher;
                config.length_groups = groups;
                Pretrainer::new(&data, texts.clone(), &encoder.identity(), config, Default::default(), Device::Cpu)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut rates = vec![Vec::new(); GROUPS.len()];
        for _ in 0..rounds {
            for (trainer, rate) in trainers.iter_mut().zip(&mut rates) {
                trainer.train_step()?;
                let start = Instant::now();
                for _ in 0..steps {
                    trainer.train_step()?;
                }
                rate.push(steps as f64 / start.elapsed().as_secs_f64());
            }
        }
        let medians: Vec<f64> = rates.iter().map(|r| median(r.clone())).collect();
        let mut row = serde_json::Map::new();
        for (i, &groups) in GROUPS.iter().enumerate() {
            let ratio = medians[i] / medians[0];
            println!(
                "pre-training, {name} windows, length groups {groups}: {:.2} steps/s ({ratio:.2}x the whole batch)",
                medians[i]
            );
            row.insert(
                groups.to_string(),
                json!({"steps_per_second": medians[i], "ratio_to_whole_batch": ratio, "rounds": rates[i]}),
            );
        }
        results.insert(name.to_string(), Value::Object(row));
    }
    Ok(json!({
        "data": "embedded default houses",
        "preset": "small",
        "batch_size": PretrainConfig::for_preset(Preset::Small).batch_size,
        "rounds": rounds,
        "steps_per_round": steps,
        "threads": tch::get_num_threads(),
        "results": results,
    }))
}
