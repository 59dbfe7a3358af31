//! `vlngpt eval`: greedy rollouts of a checkpoint on a split, conditioned on the
//! checkpoint's evaluation target return; prints the metrics table and writes the
//! official-format predictions and the metrics. Several checkpoints (`--checkpoint A B C`)
//! are evaluated as one ensemble: each step's action from the mean of their action
//! probabilities. They must share the features, the text encoder, the simulator settings
//! and the target return; the output directory must be given and gets `ensemble.json`,
//! the members.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::Args;
use serde::Serialize;
use tch::nn::VarStore;
use vlngpt_common::metrics::{format_table, Summary};
use vlngpt_common::predictions::write_predictions;
use vlngpt_common::r2r::Episode;
use vlngpt_learner::checkpoint::{load_policy, CheckpointState};
use vlngpt_learner::pretrain::{data_identity, feature_identity};
use vlngpt_policy::model::VlnGpt;
use vlngpt_policy::rollout::{input_mismatch, rollout_ensemble, RolloutConfig};
use vlngpt_policy::text::cache::embed_episodes;

use super::encoder::{DeviceChoice, EncoderArgs};
use super::{write_json, write_metrics, DataArgs};

/// Arguments of `vlngpt eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Where the episodes come from.
    #[command(flatten)]
    pub data: DataArgs,
    /// Checkpoint directory (or a run directory: its latest checkpoint); several are
    /// evaluated as one ensemble (the mean of their action probabilities).
    #[arg(long, num_args = 1.., required = true)]
    pub checkpoint: Vec<PathBuf>,
    /// Split to evaluate.
    #[arg(long, default_value = "val_unseen")]
    pub split: String,
    /// Output directory (default: the checkpoint directory; required for an ensemble).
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

/// One member of an ensemble in `ensemble.json`.
#[derive(Debug, Serialize)]
struct Member {
    checkpoint: PathBuf,
    step: i64,
}

/// Runs the command.
pub fn run(args: &EvalArgs) -> anyhow::Result<ExitCode> {
    let device = args.device.device()?;
    let out = match (&args.out, args.checkpoint.as_slice()) {
        (Some(out), _) => Some(out.clone()),
        (None, [_]) => None,
        (None, _) => {
            bail!("an ensemble of {} checkpoints needs --out (where its evaluation goes)", args.checkpoint.len())
        }
    };
    let data = args.data.load()?;
    let features = data.features.clone().context("the data source has no view features (use --features)")?;
    let mut members: Vec<(PathBuf, CheckpointState, VarStore, VlnGpt)> = Vec::with_capacity(args.checkpoint.len());
    for path in &args.checkpoint {
        let dir = vlngpt_learner::pretrain::latest_checkpoint(path).unwrap_or_else(|| path.clone());
        let (state, vs, model) = load_policy(&dir, device).with_context(|| format!("loading {}", dir.display()))?;
        if !vlngpt_learner::pretrain::features_match(&state.identity.features, &feature_identity(&features)) {
            bail!(
                "{}: features differ from the checkpoint's: '{}' vs '{}'",
                dir.display(),
                feature_identity(&features),
                state.identity.features
            );
        }
        if data_identity(&data) != state.identity.data {
            tracing::warn!(checkpoint = %dir.display(), trained_on = %state.identity.data, now = %data_identity(&data), "evaluating on a different data source than trained on");
        }
        if let Some((first, first_state, _, first_model)) = members.first() {
            let differs = |what: &str, a: &dyn std::fmt::Debug, b: &dyn std::fmt::Debug| {
                anyhow::anyhow!(
                    "{} and {} cannot be one ensemble: their {what} differ ({a:?} vs {b:?})",
                    first.display(),
                    dir.display()
                )
            };
            if state.identity.encoder != first_state.identity.encoder {
                return Err(differs("text encoders", &first_state.identity.encoder, &state.identity.encoder));
            }
            if state.sim != first_state.sim {
                return Err(differs("simulator settings", &first_state.sim, &state.sim));
            }
            if args.target_return.is_none() && state.target_return != first_state.target_return {
                bail!(
                    "{} and {} cannot be one ensemble: their target returns differ ({} vs {}); give --target-return \
                     to condition every member on one",
                    first.display(),
                    dir.display(),
                    first_state.target_return,
                    state.target_return
                );
            }
            if let Some(field) = input_mismatch(first_model.config(), model.config()) {
                bail!(
                    "{} and {} cannot be one ensemble: their policies take other inputs ({field} differs)",
                    first.display(),
                    dir.display()
                );
            }
        }
        members.push((dir, state, vs, model));
    }
    let (dir, state) = (&members[0].0, &members[0].1);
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
        progress: true,
    };
    let models: Vec<&VlnGpt> = members.iter().map(|m| &m.3).collect();
    let result = rollout_ensemble(&models, &episodes, &texts, &features, &config, device)?;
    let out = out.unwrap_or_else(|| dir.clone());
    let listing = out.join("ensemble.json");
    if members.len() > 1 {
        let listed: Vec<Member> = members.iter().map(|m| Member { checkpoint: m.0.clone(), step: m.1.step }).collect();
        write_json(&listing, &listed)?;
    } else if listing.exists() {
        // an earlier ensemble's listing would mislabel this evaluation
        std::fs::remove_file(&listing).with_context(|| format!("removing {}", listing.display()))?;
    }
    let preds = out.join(format!("{}_preds.json", args.split));
    write_predictions(&preds, &result.predictions)?;
    println!("predictions written to {}", preds.display());
    if result.metrics.is_empty() {
        println!("split {} has no ground truth; no metrics", args.split);
        return Ok(ExitCode::SUCCESS);
    }
    let summary = Summary::from_episodes(&result.metrics);
    let label = match members.as_slice() {
        [one] => format!("{} (step {})", args.split, one.1.step),
        _ => format!("{} (ensemble of {})", args.split, members.len()),
    };
    print!("{}", format_table(&[(label, summary.clone())]));
    write_metrics(
        &out.join(format!("{}_preds.metrics.json", args.split)),
        &args.split,
        &vlngpt_learner::pretrain::split_identity(&data, &args.split),
        &summary,
        &result.metrics,
    )?;
    Ok(ExitCode::SUCCESS)
}
