//! Pre-training settings, apart from the trainer so the checkpoint state (which records
//! them) and the trainer (which writes checkpoints) both depend on this and not on each
//! other.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use vlngpt_policy::config::{ObservationEmbedding, Preset};

/// Pre-training settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PretrainConfig {
    /// Model preset.
    pub preset: Preset,
    /// Optimizer steps.
    pub iterations: i64,
    /// Windows per batch (paper: 64).
    pub batch_size: usize,
    /// Peak learning rate (paper: 5e-5 for GPT-2 base; smaller presets train faster
    /// with larger rates).
    pub lr: f64,
    /// Warm-up steps.
    pub warmup: i64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
    /// Gradient-norm clip.
    pub grad_clip: f64,
    /// Steps between SAP-accuracy evaluations (0: only at the end).
    pub eval_every: i64,
    /// Steps between checkpoints (0: only at the end).
    pub checkpoint_every: i64,
    /// Seed of batch sampling, initialisation and dropout.
    pub seed: u64,
    /// Context length K in steps.
    pub context_steps: i64,
    /// Dropout override (the preset's when `None`).
    #[serde(default)]
    pub dropout: Option<f64>,
    /// Environmental feature dropout (`PolicyConfig::feature_dropout`; 0 when `None`).
    #[serde(default)]
    pub feature_dropout: Option<f64>,
    /// Observation embedding override (the preset's when `None`).
    #[serde(default)]
    pub observation_embedding: Option<ObservationEmbedding>,
    /// Initialise the transformer blocks from an HF GPT-2 safetensors file (the paper's
    /// language-pretraining ablation; widths and depth must match the preset).
    #[serde(default)]
    pub init_gpt2: Option<PathBuf>,
    /// Where training windows start.
    #[serde(default)]
    pub windows: WindowStart,
    /// Share of training windows drawn from noisy-teacher rollouts of the train split
    /// instead of expert trajectories (0: experts only). Each is conditioned on the outcome
    /// it achieved, so the return token means something before online fine-tuning.
    #[serde(default)]
    pub perturbed_fraction: f64,
    /// Probability of a random action at each step of a noisy-teacher rollout.
    #[serde(default = "default_perturb_noise")]
    pub perturb_noise: f64,
    /// Noisy-teacher rollouts drawn per train episode (each from its own draws of the
    /// noise; 1, as before this setting existed), so the perturbed share covers more of
    /// the states a noisy teacher reaches.
    #[serde(default = "default_perturbed_rollouts")]
    pub perturbed_rollouts: usize,
    /// What the noisy-teacher rollouts are relabelled with in hindsight: their SPL held
    /// fixed (the default, as before this setting existed), or at every step the SPL of
    /// the rest of the rollout (`spl-to-go`), so the teacher's way back after a random
    /// action is conditioned on the expert's target. Expert trajectories are 1 either way.
    #[serde(
        default = "crate::online::relabel_before_the_setting",
        serialize_with = "crate::online::relabel_name",
        deserialize_with = "crate::online::relabel_from_name"
    )]
    pub perturbed_relabel: vlngpt_common::returns::Relabel,
    /// What the noisy-teacher rollouts teach: the actions they took, conditioned on what
    /// those achieved (the default, as before this setting existed), or at every state
    /// they visited the shortest-path teacher's action, conditioned on the expert's return
    /// (`teacher`, DART-style: the noise only chooses the states).
    #[serde(default)]
    pub perturbed_labels: PerturbedLabels,
    /// Decay of a moving average of the weights that replaces them after the last step
    /// (Polyak averaging; 0: the last step's weights, as before this setting existed).
    #[serde(default)]
    pub weight_average: f64,
    /// Most parts of similar window length a training batch goes through the model in (1:
    /// the whole batch at once, padded to its longest window, as before this setting
    /// existed). The loss and gradient are the batch's either way (up to where dropout's
    /// draws fall); more parts pad less.
    #[serde(default = "default_length_groups")]
    pub length_groups: usize,
    /// Beyond the paper (opt-in): the number of clause vectors the instruction embedding
    /// holds, which each step's state attends over (`PolicyConfig::clause_attention`; 0,
    /// the default and for runs saved before the setting existed: off).
    #[serde(default)]
    pub clause_attention: usize,
    /// Beyond the paper (opt-in): the number of clause vectors whose cosines with the view
    /// and candidate features the policy sees (`PolicyConfig::clause_match`; 0, the default
    /// and for runs saved before the setting existed: off).
    #[serde(default)]
    pub clause_match: usize,
    /// Label smoothing of the SAP cross-entropy: this share of each step's target is spread
    /// evenly over the step's valid choices (0: the paper's plain cross-entropy, as before
    /// this setting existed).
    #[serde(default)]
    pub label_smoothing: f64,
    /// Beyond the paper (opt-in): the weight of each episode's first step in the SAP loss
    /// (the first move, chosen from the start panorama and the instruction alone), the
    /// other steps weighing 1 (1: every step alike, the default and for runs saved before
    /// the setting existed).
    #[serde(default = "default_first_step_weight")]
    pub first_step_weight: f64,
    /// Beyond the paper (opt-in): the weight of an auxiliary progress loss (the Self-Monitoring
    /// agent's progress monitor): a head on each state output predicts how much of the way
    /// from the start to the goal is done where the agent stands, `1 − d(here, goal) /
    /// d(start, goal)` clamped to [0, 1], trained by squared error beside the SAP loss
    /// (`PolicyConfig::progress_head`). The goal enters the target only; the head never feeds
    /// the policy's actions. 0 (the default and for runs saved before the setting existed):
    /// off, no head.
    #[serde(default)]
    pub progress_weight: f64,
}

fn default_first_step_weight() -> f64 {
    1.0
}

/// What the noisy-teacher rollouts of pre-training are trained to predict
/// ([`PretrainConfig::perturbed_labels`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PerturbedLabels {
    /// The actions taken, random ones included, each conditioned on its hindsight return.
    #[default]
    Taken,
    /// The shortest-path teacher's action at every visited state (the taken actions stay in
    /// the history), conditioned on the expert's return: imitation on the states a
    /// noisy teacher reaches (DART), which a greedy rollout off the expert's path also
    /// reaches.
    Teacher,
}

impl PerturbedLabels {
    const ALL: [Self; 2] = [Self::Taken, Self::Teacher];

    /// Its name on the command line and in configuration files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Taken => "taken",
            Self::Teacher => "teacher",
        }
    }
}

impl std::str::FromStr for PerturbedLabels {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|l| l.name() == s)
            .ok_or_else(|| format!("unknown perturbed labels '{s}' (expected taken or teacher)"))
    }
}

impl std::fmt::Display for PerturbedLabels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

fn default_perturb_noise() -> f64 {
    0.3
}

fn default_perturbed_rollouts() -> usize {
    1
}

fn default_length_groups() -> usize {
    1
}

pub use vlngpt_policy::observation::WindowStart;

impl PretrainConfig {
    /// What a command line asked of a pre-training (`self`) that a resumed or reused
    /// checkpoint does not take: each setting that `self` holds away from what the same
    /// command gives with no flags (`defaults`) and that differs from the checkpoint's
    /// (`kept`), as `name kept (asked: value)`, by name. Empty when the command line
    /// agrees with the checkpoint or asks nothing of its own.
    /// `warmup` and `eval_every` at the values [`PretrainConfig::with_iterations`] derives
    /// from the asked `iterations` count as not asked for (they follow the step count).
    pub fn settings_not_taken(&self, defaults: &PretrainConfig, kept: &PretrainConfig) -> Vec<String> {
        let value = |c: &PretrainConfig| serde_json::to_value(c).unwrap_or_default();
        let derived = value(&PretrainConfig::for_preset(self.preset).with_iterations(self.iterations));
        let (asked, defaults, kept) = (value(self), value(defaults), value(kept));
        let Some(fields) = asked.as_object() else { return Vec::new() };
        fields
            .iter()
            .filter(|(name, v)| defaults.get(name.as_str()) != Some(v) && kept.get(name.as_str()) != Some(v))
            .filter(|(name, v)| {
                !(["warmup", "eval_every"].contains(&name.as_str()) && derived.get(name.as_str()) == Some(v))
            })
            .map(|(name, v)| {
                format!("{name} {} (asked: {v})", kept.get(name.as_str()).unwrap_or(&serde_json::Value::Null))
            })
            .collect()
    }

    /// Defaults for a preset.
    pub fn for_preset(preset: Preset) -> Self {
        let (iterations, lr) = match preset {
            Preset::Paper => (50_000, 5e-5),
            Preset::Small => (1500, 1e-3),
            Preset::Tiny => (300, 2e-3),
        };
        Self {
            preset,
            iterations: 0,
            batch_size: 64,
            lr,
            warmup: 0,
            weight_decay: 0.01,
            grad_clip: 1.0,
            eval_every: 0,
            checkpoint_every: 0,
            seed: 0,
            context_steps: 16,
            dropout: None,
            feature_dropout: None,
            observation_embedding: None,
            init_gpt2: None,
            windows: WindowStart::default(),
            perturbed_fraction: 0.0,
            perturb_noise: default_perturb_noise(),
            perturbed_rollouts: default_perturbed_rollouts(),
            perturbed_relabel: vlngpt_common::returns::Relabel::Spl,
            perturbed_labels: PerturbedLabels::Taken,
            weight_average: 0.0,
            label_smoothing: 0.0,
            first_step_weight: default_first_step_weight(),
            progress_weight: 0.0,
            length_groups: default_length_groups(),
            clause_attention: 0,
            clause_match: 0,
        }
        .with_iterations(iterations)
    }

    /// Sets the length of the run and what scales with it: a warm-up of a twentieth (at
    /// most 1,000 steps) and SAP evaluations every fifth.
    pub fn with_iterations(mut self, iterations: i64) -> Self {
        self.iterations = iterations;
        self.warmup = (iterations / 20).clamp(1, 1000);
        self.eval_every = (iterations / 5).max(1);
        self
    }
}
