//! `vlngpt pretrain`: offline SAP pre-training on the train split's expert trajectories,
//! with SAP accuracy on val_seen/val_unseen during training, then greedy rollouts on the
//! validation splits. Writes the run directory: `config.json`, `metrics.jsonl`,
//! `learning_curves.{png,svg}`, `checkpoints/`, predictions and metrics per split, and
//! `summary.json`.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use vlngpt_common::metrics::{format_table, Summary};
use vlngpt_common::predictions::write_predictions;
use vlngpt_learner::pretrain::{PretrainConfig, Pretrainer};
use vlngpt_policy::config::Preset;

use super::encoder::{DeviceChoice, EncoderArgs};
use super::{write_json, write_metrics, DataArgs};

/// What pre-training windows are drawn from, and the regularisation (shared by `pretrain`
/// and `local`).
#[derive(Debug, Clone, Args)]
pub struct WindowArgs {
    /// Where training windows start: `episode` (at the first step, the history a rollout
    /// sees) or `uniform` (anywhere, Decision-Transformer style).
    #[arg(long, default_value = "episode")]
    pub windows: vlngpt_learner::pretrain::WindowStart,
    /// Share of training windows from noisy-teacher rollouts, each conditioned on the
    /// outcome it achieved (0: expert trajectories only).
    #[arg(long, default_value_t = PretrainConfig::for_preset(Preset::Small).perturbed_fraction)]
    pub perturbed_fraction: f64,
    /// Probability of a random action at each step of a noisy-teacher rollout.
    #[arg(long, default_value_t = PretrainConfig::for_preset(Preset::Small).perturb_noise)]
    pub perturb_noise: f64,
    /// Noisy-teacher rollouts drawn per train episode (each with its own noise).
    #[arg(long, default_value_t = PretrainConfig::for_preset(Preset::Small).perturbed_rollouts)]
    pub perturbed_rollouts: usize,
    /// What the noisy-teacher rollouts are relabelled with: `spl` (their SPL at every
    /// step), `success` or `spl-to-go` (at every step the SPL of the rest of the rollout).
    #[arg(long, default_value_t = PretrainConfig::for_preset(Preset::Small).perturbed_relabel)]
    pub perturbed_relabel: vlngpt_common::returns::Relabel,
    /// What the noisy-teacher rollouts teach: `taken` (their actions, conditioned on what
    /// those achieved) or `teacher` (at every state they reach, the shortest-path teacher's
    /// action, conditioned on the expert's return: DART-style imitation, beyond the paper).
    #[arg(long, default_value_t = PretrainConfig::for_preset(Preset::Small).perturbed_labels)]
    pub perturbed_labels: vlngpt_learner::pretrain::PerturbedLabels,
    /// Dropout of the transformer (default: the preset's).
    #[arg(long)]
    pub dropout: Option<f64>,
    /// Environmental feature dropout in training: the share of view-feature channels
    /// dropped per window, the same in every view and candidate (default 0: off).
    #[arg(long)]
    pub feature_dropout: Option<f64>,
    /// What the instruction gates in `x ⊙ o^E`: `feature-angle` (a learned embedding of
    /// each view's feature with its angle features, the default) or `feature` (the view
    /// feature alone, as policies before it).
    #[arg(long)]
    pub observation_embedding: Option<vlngpt_policy::config::ObservationEmbedding>,
    /// Decay of a moving average of the weights that replaces them after the last step
    /// (Polyak averaging; 0: the last step's weights).
    #[arg(long)]
    pub weight_average: Option<f64>,
    /// Label smoothing of the SAP cross-entropy: the share of each step's target spread
    /// over its valid choices (0: plain cross-entropy, the paper's; the logged loss then
    /// includes the smoothing term).
    #[arg(long)]
    pub label_smoothing: Option<f64>,
    /// Weight of each episode's first step in the SAP loss, the other steps weighing 1
    /// (beyond the paper; 1: every step alike).
    #[arg(long, allow_negative_numbers = true)]
    pub first_step_weight: Option<f64>,
    /// Beyond the paper (opt-in): weight of an auxiliary loss in which a head on each state
    /// predicts how much of the way to the goal is done (the Self-Monitoring agent's progress
    /// monitor; a training signal only, never an input of the actions; 0: off). The logged
    /// loss then includes the weighted progress term.
    #[arg(long, allow_negative_numbers = true)]
    pub progress_weight: Option<f64>,
    /// Decoupled weight decay of pre-training (default: the preset's, 0.01).
    #[arg(long)]
    pub weight_decay: Option<f64>,
    /// Most parts of similar window length each training batch goes through the model in:
    /// the same loss and gradient (up to where dropout's draws fall) with less padding (1:
    /// the whole batch at once).
    #[arg(long, default_value_t = PretrainConfig::for_preset(Preset::Small).length_groups)]
    pub length_groups: usize,
    /// Beyond the paper (opt-in): each step's state output attends over the instruction's
    /// clause vectors, and the attended vector gates the candidates it scores as the whole
    /// instruction gates them (needs `--instruction-clauses N`).
    #[arg(long)]
    pub clause_attention: bool,
    /// Beyond the paper (opt-in): the policy sees the cosine of each of the instruction's
    /// clause vectors with every view and candidate feature (needs `--instruction-clauses N`
    /// and features that are text vectors of the same encoder: `objects*` or `captions`).
    #[arg(long)]
    pub clause_match: bool,
}

/// The clause count a setting `flag` that is `on` works with (0: off): the encoder's
/// `instruction_clauses`, which it needs (refused when 0, a single vector); `what` says what
/// the setting does with the clause vectors.
fn clauses_for(on: bool, flag: &str, what: &str, instruction_clauses: usize) -> anyhow::Result<usize> {
    match (on, instruction_clauses) {
        (false, _) => Ok(0),
        (true, 0) => anyhow::bail!("{flag} needs --instruction-clauses N (the clause vectors it {what})"),
        (true, k) => Ok(k),
    }
}

impl WindowArgs {
    /// The clauses `--clause-attention` attends over (0: off), from the encoder's clause count
    /// `instruction_clauses` (0 for a single vector), which it needs.
    pub fn clause_attention(&self, instruction_clauses: usize) -> anyhow::Result<usize> {
        clauses_for(self.clause_attention, "--clause-attention", "attends over", instruction_clauses)
    }

    /// The clauses `--clause-match` matches (0: off), from the encoder's clause count
    /// `instruction_clauses` (0 for a single vector), which it needs.
    pub fn clause_match(&self, instruction_clauses: usize) -> anyhow::Result<usize> {
        clauses_for(self.clause_match, "--clause-match", "matches", instruction_clauses)
    }

    /// Refuses `--clause-match` where the encoder (`encoder_identity`) and the view features of
    /// `data` cannot be compared, before the instructions are embedded
    /// ([`vlngpt_learner::pretrain::check_clause_match`]).
    pub fn check_clause_match(
        &self,
        instruction_clauses: usize,
        encoder_identity: &str,
        data: &vlngpt_common::dataset::NavData,
    ) -> anyhow::Result<()> {
        let k = self.clause_match(instruction_clauses)?;
        if let (true, Some(features)) = (k > 0, &data.features) {
            let features = vlngpt_learner::identity::feature_identity(features);
            vlngpt_learner::pretrain::check_clause_match(k, encoder_identity, &features).context("--clause-match")?;
        }
        Ok(())
    }

    /// Sets these choices in a pre-training configuration; `instruction_clauses` is the
    /// encoder's clause count ([`Self::clause_attention`]).
    pub fn apply(&self, config: &mut PretrainConfig, instruction_clauses: usize) -> anyhow::Result<()> {
        config.clause_attention = self.clause_attention(instruction_clauses)?;
        config.clause_match = self.clause_match(instruction_clauses)?;
        config.windows = self.windows;
        config.perturbed_fraction = self.perturbed_fraction;
        config.perturb_noise = self.perturb_noise;
        config.perturbed_rollouts = self.perturbed_rollouts;
        config.perturbed_relabel = self.perturbed_relabel;
        config.perturbed_labels = self.perturbed_labels;
        if self.dropout.is_some() {
            config.dropout = self.dropout;
        }
        if self.feature_dropout.is_some() {
            config.feature_dropout = self.feature_dropout;
        }
        if self.observation_embedding.is_some() {
            config.observation_embedding = self.observation_embedding;
        }
        if let Some(decay) = self.weight_average {
            config.weight_average = decay;
        }
        if let Some(epsilon) = self.label_smoothing {
            config.label_smoothing = epsilon;
        }
        if let Some(weight) = self.first_step_weight {
            vlngpt_learner::pretrain::check_first_step_weight(weight).context("--first-step-weight")?;
            config.first_step_weight = weight;
        }
        if let Some(weight) = self.progress_weight {
            vlngpt_learner::pretrain::check_progress_weight(weight).context("--progress-weight")?;
            config.progress_weight = weight;
        }
        if let Some(decay) = self.weight_decay {
            config.weight_decay = decay;
        }
        config.length_groups = self.length_groups;
        Ok(())
    }
}

/// Arguments of `vlngpt pretrain`.
#[derive(Debug, Args)]
pub struct PretrainArgs {
    /// Where the episodes come from.
    #[command(flatten)]
    pub data: DataArgs,
    /// The instruction encoder.
    #[command(flatten)]
    pub encoder: EncoderArgs,
    /// Model preset: paper, small or tiny.
    #[arg(long, default_value = "small")]
    pub preset: Preset,
    /// Optimizer steps (default: the preset's).
    #[arg(long)]
    pub iterations: Option<i64>,
    /// Windows per batch.
    #[arg(long, default_value_t = PretrainConfig::for_preset(Preset::Small).batch_size)]
    pub batch_size: usize,
    /// Peak learning rate (default: the preset's).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Seed of initialisation, batch sampling and dropout.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// What the training windows are drawn from.
    #[command(flatten)]
    pub windows: WindowArgs,
    /// Steps between SAP evaluations (default: a fifth of the run).
    #[arg(long)]
    pub eval_every: Option<i64>,
    /// Steps between checkpoints (0: only at the end).
    #[arg(long, default_value_t = 0)]
    pub checkpoint_every: i64,
    /// Checkpoints kept in the run directory: the newest K, with the best one by
    /// validation SR (`checkpoints/best`, measured at the end) and the one
    /// `checkpoints/latest` names (at least 1).
    #[arg(long, value_name = "K", default_value_t = vlngpt_learner::checkpoint::DEFAULT_KEPT_CHECKPOINTS, value_parser = super::parse_keep_checkpoints)]
    pub keep_checkpoints: usize,
    /// Run directory.
    #[arg(long, default_value = "runs/pretrain")]
    pub run_dir: PathBuf,
    /// Resume from this checkpoint directory.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Where instruction embeddings are cached.
    #[arg(long, default_value = "runs/cache")]
    pub cache_dir: PathBuf,
    /// Training device.
    #[arg(long, value_enum, default_value = "auto")]
    pub device: DeviceChoice,
    /// Evaluate rollouts on at most this many episodes per split (default: all).
    #[arg(long)]
    pub eval_episodes: Option<usize>,
    /// Initialise the transformer blocks from an HF GPT-2 `model.safetensors`.
    #[arg(long)]
    pub init_gpt2: Option<PathBuf>,
    /// Do nothing when the run directory holds a finished pre-training, resume it when it
    /// holds an interrupted one (for a cluster's init container, which may run again).
    #[arg(long, conflicts_with = "resume")]
    pub if_missing: bool,
}

impl PretrainArgs {
    /// The pre-training configuration these arguments ask for.
    pub fn config(&self) -> anyhow::Result<PretrainConfig> {
        let mut config = PretrainConfig::for_preset(self.preset);
        if let Some(n) = self.iterations {
            config = config.with_iterations(n);
        }
        self.windows.apply(&mut config, self.encoder.instruction_clauses)?;
        if let Some(lr) = self.lr {
            config.lr = lr;
        }
        if let Some(e) = self.eval_every {
            config.eval_every = e;
        }
        config.batch_size = self.batch_size;
        config.seed = self.seed;
        config.checkpoint_every = self.checkpoint_every;
        config.init_gpt2 = self.init_gpt2.clone();
        Ok(config)
    }

    /// The arguments of `vlngpt pretrain --preset PRESET` and nothing else.
    pub fn with_no_flags(preset: Preset) -> anyhow::Result<Self> {
        no_flags(&["--preset", preset.name()])
    }
}

/// The arguments `T` of a command given only `flags` (clap's defaults for the rest).
pub fn no_flags<T: clap::Args + clap::FromArgMatches>(flags: &[&str]) -> anyhow::Result<T> {
    let command = T::augment_args(clap::Command::new("vlngpt"));
    let matches = command.try_get_matches_from(std::iter::once("vlngpt").chain(flags.iter().copied()))?;
    Ok(T::from_arg_matches(&matches)?)
}

/// Says which settings of the command line (`asked`, against what it gives with no flags:
/// `defaults`) a pre-training resumed or reused from `checkpoint` does not take (its own,
/// `kept`, are kept).
pub fn warn_settings_not_taken(
    checkpoint: &std::path::Path,
    asked: &PretrainConfig,
    defaults: &PretrainConfig,
    kept: &PretrainConfig,
) {
    let ignored = asked.settings_not_taken(defaults, kept);
    if !ignored.is_empty() {
        println!(
            "warning: {} keeps its own settings; the command line's are not taken: {}",
            checkpoint.display(),
            ignored.join(", ")
        );
    }
}

/// Records the rollouts at the end of a pre-training (`rows`, per split) as the validation
/// SR of its final checkpoint (the one `checkpoints/latest` in `run_dir` names, of `step`),
/// which becomes `checkpoints/best` when it beats the recorded one, and writes their SR,
/// SPL, NE, OSR and nDTW to TensorBoard under `pretrain_eval/<split>/`.
pub fn record_final_evaluation(run_dir: &std::path::Path, step: i64, rows: &[(String, Summary)]) -> anyhow::Result<()> {
    for (split, s) in rows {
        let metrics = serde_json::json!({ "sr": s.sr, "spl": s.spl, "ne": s.ne, "osr": s.osr, "ndtw": s.ndtw });
        vlngpt_learner::tensorboard::mirror(
            run_dir,
            "pretrain_eval",
            &serde_json::json!({ "step": step, split: metrics }),
        );
    }
    let checkpoint = vlngpt_learner::pretrain::latest_checkpoint(run_dir)
        .with_context(|| format!("pre-training left no checkpoint in {}", run_dir.display()))?;
    vlngpt_learner::checkpoint::record_evaluation(run_dir, &checkpoint, step, rows)
        .with_context(|| format!("recording the evaluation of {}", checkpoint.display()))?;
    Ok(())
}

/// Runs the command.
pub fn run(args: &PretrainArgs) -> anyhow::Result<ExitCode> {
    let started = Instant::now();
    if args.if_missing && args.run_dir.join("summary.json").exists() {
        println!("pre-training already finished in {}: nothing to do", args.run_dir.display());
        return Ok(ExitCode::SUCCESS);
    }
    let resume = match &args.resume {
        Some(dir) => Some(dir.clone()),
        None if args.if_missing => vlngpt_learner::pretrain::latest_checkpoint(&args.run_dir),
        None => None,
    };
    let device = args.device.device()?;
    // refused before the data are loaded and embedded
    args.windows.clause_attention(args.encoder.instruction_clauses)?;
    args.windows.clause_match(args.encoder.instruction_clauses)?;
    let data = args.data.load()?;
    let encoder = args.encoder.build()?;
    if resume.is_none() {
        args.windows.check_clause_match(args.encoder.instruction_clauses, &encoder.identity(), &data)?;
    }
    let texts = super::embed_data(&data, encoder.as_ref(), &args.cache_dir)?;
    let config = args.config()?;
    let mut run = match &resume {
        Some(dir) => {
            let run = Pretrainer::resume(dir, &data, texts, &encoder.identity(), device)?;
            let defaults = PretrainArgs::with_no_flags(args.preset)?.config()?;
            warn_settings_not_taken(dir, &config, &defaults, &run.config);
            run
        }
        None => Pretrainer::new(
            &data,
            texts,
            &encoder.identity(),
            config,
            vlngpt_common::sim::SimConfig::default(),
            device,
        )?,
    };
    write_json(
        &args.run_dir.join("config.json"),
        &serde_json::json!({
            "train": run.config, "sim": run.sim, "policy": run.policy, "identity": run.identity(), "device": format!("{device:?}"),
            "train_paths": data.splits.get("train").map(Vec::len),
        }),
    )?;
    println!(
        "pre-training {:?} preset ({} layers, {} wide) on {} for {} steps, device {device:?}",
        run.config.preset, run.policy.n_layer, run.policy.n_embd, data.name, run.config.iterations
    );
    run.keep_checkpoints = args.keep_checkpoints;
    let record = run.run(&args.run_dir, true)?;
    let train_seconds = started.elapsed().as_secs_f64();
    let mut rows = Vec::new();
    let mut summary = serde_json::Map::new();
    for split in ["val_seen", "val_unseen"] {
        let result = run.rollouts(split, args.eval_episodes, false)?;
        if result.metrics.is_empty() {
            continue;
        }
        let s = Summary::from_episodes(&result.metrics);
        write_predictions(&args.run_dir.join(format!("{split}_preds.json")), &result.predictions)?;
        write_metrics(
            &args.run_dir.join(format!("{split}_preds.metrics.json")),
            split,
            &vlngpt_learner::pretrain::split_identity(&data, split),
            &s,
            &result.metrics,
        )?;
        summary.insert(
            split.to_string(),
            serde_json::json!({ "sap_accuracy": record.sap_accuracy.get(split), "rollouts": s }),
        );
        rows.push((split.to_string(), s));
    }
    println!();
    for (split, acc) in &record.sap_accuracy {
        println!("SAP accuracy {split}: {acc:.2}%");
    }
    print!("{}", format_table(&rows));
    record_final_evaluation(&args.run_dir, run.step(), &rows)?;
    summary.insert("train_seconds".into(), serde_json::json!(train_seconds));
    summary.insert("step".into(), serde_json::json!(run.step()));
    write_json(&args.run_dir.join("summary.json"), &summary)?;
    println!("run directory: {} ({train_seconds:.0} s)", args.run_dir.display());
    Ok(ExitCode::SUCCESS)
}
