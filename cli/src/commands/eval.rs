//! `vlngpt eval`: greedy rollouts of a checkpoint on a split, conditioned on the
//! checkpoint's evaluation target return; prints the metrics table and writes the
//! official-format predictions and the metrics.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::Args;
use vlngpt_common::metrics::{format_table, Summary};
use vlngpt_common::predictions::write_predictions;
use vlngpt_common::r2r::Episode;
use vlngpt_learner::checkpoint::load_policy;
use vlngpt_learner::pretrain::{data_identity, feature_identity};
use vlngpt_policy::rollout::{rollout, RolloutConfig};
use vlngpt_policy::text::cache::embed_episodes;

use super::encoder::{DeviceChoice, EncoderArgs};
use super::{write_metrics, DataArgs};

/// Arguments of `vlngpt eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Where the episodes come from.
    #[command(flatten)]
    pub data: DataArgs,
    /// Checkpoint directory (or a run directory: its latest checkpoint).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Split to evaluate.
    #[arg(long, default_value = "val_unseen")]
    pub split: String,
    /// Output directory (default: the checkpoint directory).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// sentence-transformers model directory, when the checkpoint used `minilm`.
    #[arg(long, env = "VLNGPT_MINILM_DIR")]
    pub model_dir: Option<PathBuf>,
    /// Vector file, when the checkpoint used `precomputed`.
    #[arg(long)]
    pub vectors: Option<PathBuf>,
    /// Override the target return.
    #[arg(long)]
    pub target_return: Option<f32>,
    /// Where instruction embeddings are cached.
    #[arg(long, default_value = "runs/cache")]
    pub cache_dir: PathBuf,
    /// Device.
    #[arg(long, value_enum, default_value = "auto")]
    pub device: DeviceChoice,
}

/// Runs the command.
pub fn run(args: &EvalArgs) -> anyhow::Result<ExitCode> {
    let device = args.device.device()?;
    let dir = vlngpt_learner::pretrain::latest_checkpoint(&args.checkpoint).unwrap_or_else(|| args.checkpoint.clone());
    let (state, _vs, model) = load_policy(&dir, device).with_context(|| format!("loading {}", dir.display()))?;
    let data = args.data.load()?;
    let features = data.features.clone().context("the data source has no view features (use --features)")?;
    if !vlngpt_learner::pretrain::features_match(&state.identity.features, &feature_identity(&features)) {
        bail!(
            "features differ from the checkpoint's: '{}' vs '{}'",
            feature_identity(&features),
            state.identity.features
        );
    }
    if data_identity(&data) != state.identity.data {
        tracing::warn!(checkpoint = %state.identity.data, now = %data_identity(&data), "evaluating on a different data source than trained on");
    }
    let encoder = EncoderArgs::from_identity(&state.identity.encoder, args.model_dir.clone(), args.vectors.clone())?;
    let episodes = data.episodes(&args.split)?;
    let refs: Vec<&Episode> = episodes.iter().map(|e| &e.episode).collect();
    let texts = embed_episodes(encoder.as_ref(), &refs, Some(&args.cache_dir))?;
    let config = RolloutConfig {
        batch_size: 64,
        target_return: args.target_return.unwrap_or(state.target_return),
        greedy: true,
        sim: state.sim,
        zero_text: false,
    };
    let result = rollout(&model, &episodes, &texts, &features, &config, device)?;
    let out = args.out.clone().unwrap_or_else(|| dir.clone());
    let preds = out.join(format!("{}_preds.json", args.split));
    write_predictions(&preds, &result.predictions)?;
    println!("predictions written to {}", preds.display());
    if result.metrics.is_empty() {
        println!("split {} has no ground truth; no metrics", args.split);
        return Ok(ExitCode::SUCCESS);
    }
    let summary = Summary::from_episodes(&result.metrics);
    print!("{}", format_table(&[(format!("{} (step {})", args.split, state.step), summary.clone())]));
    write_metrics(
        &out.join(format!("{}_preds.metrics.json", args.split)),
        &args.split,
        &vlngpt_learner::pretrain::split_identity(&data, &args.split),
        &summary,
        &result.metrics,
    )?;
    Ok(ExitCode::SUCCESS)
}
