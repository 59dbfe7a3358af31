//! Subcommands of `vlngpt`, one file each, dispatched from [`Command`].

mod actor;
mod baseline;
mod compare;
mod data;
mod demo;
mod doctor;
mod encoder;
mod eval;
mod eval_preds;
mod export;
mod features;
mod learner;
mod local;
mod pretrain;
mod replay;
mod replay_inspect;
mod report;
mod security;
mod text;
mod viz;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use vlngpt_common::dataset::{DataSource, NavData};
use vlngpt_common::metrics::{EpisodeMetrics, Summary};

/// vlngpt: VLN-GPT agents for vision-and-language navigation, trained at scale.
#[derive(Debug, Parser)]
#[command(name = "vlngpt", version, about, long_about = None)]
pub struct Cli {
    /// Log filter (tracing syntax); RUST_LOG overrides it.
    #[arg(long, global = true, default_value = "info")]
    pub log_level: String,
    /// Log lines as text (coloured only on a terminal, never with NO_COLOR) or JSON (one
    /// object a line, for log pipelines).
    #[arg(long, global = true, value_enum, default_value_t, env = "VLNGPT_LOG_FORMAT")]
    pub log_format: vlngpt_replay::cli::LogFormat,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Generate the embedded environment and run the baseline agents on it, printing a
    /// metrics table.
    Demo(demo::DemoArgs),
    /// Data tools: check a data directory, generate the embedded environment.
    #[command(subcommand)]
    Data(data::DataCommand),
    /// Score an official-format prediction file against a split.
    EvalPreds(eval_preds::EvalPredsArgs),
    /// Run a baseline agent on a split; writes predictions and metrics.
    Baseline(baseline::BaselineArgs),
    /// Report the libtorch build, CUDA availability and a libtorch computation.
    Doctor(doctor::DoctorArgs),
    /// Text encoder tools.
    #[command(subcommand)]
    Text(text::TextCommand),
    /// Offline SAP pre-training of the policy on expert trajectories.
    Pretrain(pretrain::PretrainArgs),
    /// Greedy evaluation of a checkpoint on a split: metrics, predictions, table.
    Eval(eval::EvalArgs),
    /// Paired comparison of two evaluations on the same episodes: B − A per metric with
    /// a 95 % paired-bootstrap interval and a p-value.
    Compare(compare::CompareArgs),
    /// A Markdown report from local-mode run directories (one per seed): goal-blind
    /// metrics with intervals, the language-blind control, fine-tuned − pre-trained.
    Report(report::ReportArgs),
    /// Replay service: serve a shard; inspect one live or offline (info, ls, show, stats,
    /// dump, verify).
    #[command(subcommand)]
    Replay(replay::ReplayCommand),
    /// The learner process: online fine-tuning from replay, weight broadcast.
    Learner(learner::LearnerArgs),
    /// An actor process: explores with the newest weights, streams trajectories to replay.
    Actor(actor::ActorArgs),
    /// Everything on one machine over loopback gRPC: pre-training, replay shards, the
    /// learner and actors for online fine-tuning, then evaluation.
    Local(local::LocalArgs),
    /// Export a checkpoint's policy as a portable bundle (safetensors, config, tensor
    /// descriptions, a PyTorch forward pass).
    Export(export::ExportArgs),
    /// Draw episodes on the floor plan of their scan (PNG and SVG), from predictions or
    /// from replay, beside the expert's path or another run's.
    Viz(viz::VizArgs),
    /// Observation feature files for R2R from object, caption or geometry annotations.
    #[command(subcommand)]
    Features(features::FeaturesCommand),
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Demo(args) => demo::run(&args),
        Command::Data(command) => data::run(command),
        Command::EvalPreds(args) => eval_preds::run(&args),
        Command::Baseline(args) => baseline::run(&args),
        Command::Doctor(args) => doctor::run(&args),
        Command::Text(command) => text::run(command),
        Command::Pretrain(args) => pretrain::run(&args),
        Command::Eval(args) => eval::run(&args),
        Command::Compare(args) => compare::run(&args),
        Command::Report(args) => report::run(&args),
        Command::Features(command) => features::run(command),
        Command::Viz(args) => viz::run(&args),
        Command::Export(args) => export::run(&args),
        Command::Replay(command) => replay::run(command),
        Command::Learner(args) => learner::run(&args),
        Command::Actor(args) => actor::run(&args),
        Command::Local(args) => local::run(&args),
    }
}

/// Where a command reads navigation data from.
#[derive(Debug, Clone, Args)]
pub struct DataArgs {
    /// Data directory in R2R's layout (connectivity/, tasks/); without it the embedded
    /// environment is generated in memory.
    #[arg(long, env = "VLNGPT_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    /// Seed of the embedded environment (used without --data-dir).
    #[arg(long, default_value_t = vlngpt_common::embedded::EmbeddedConfig::default().seed)]
    pub env_seed: u64,
    /// Train houses of the embedded environment (used without --data-dir; val_seen uses
    /// the same houses).
    #[arg(long, default_value_t = vlngpt_common::embedded::EmbeddedConfig::default().train_houses)]
    pub env_train_houses: usize,
    /// Instructions kept per train path of the embedded environment (of the 3 generated;
    /// the validation splits are the same whatever it is).
    #[arg(long, default_value_t = vlngpt_common::embedded::EmbeddedConfig::default().train_instructions_per_path)]
    pub env_train_instructions: usize,
    /// View features `[36, D]` per viewpoint: HAMT HDF5 (`.h5`/`.hdf5`) or our safetensors
    /// (default: the data directory's `features/views.safetensors`, or the embedded ones).
    #[arg(long)]
    pub features: Option<PathBuf>,
    /// Keep the first D columns of every view feature (HAMT's `[36, 1768]` files hold 768
    /// features then logits: `--feature-dim 768`); the file's width is reported.
    #[arg(long)]
    pub feature_dim: Option<usize>,
}

impl DataArgs {
    /// Loads the data source.
    pub fn load(&self) -> anyhow::Result<NavData> {
        let source = match &self.data_dir {
            Some(dir) => DataSource::Dir(dir.clone()),
            None => DataSource::Embedded(vlngpt_common::embedded::EmbeddedConfig {
                seed: self.env_seed,
                train_houses: self.env_train_houses,
                train_instructions_per_path: self.env_train_instructions,
                ..vlngpt_common::embedded::EmbeddedConfig::default()
            }),
        };
        let mut data = NavData::load(&source).with_context(|| match &self.data_dir {
            Some(dir) => format!("loading data directory {}", dir.display()),
            None => "generating the embedded environment".to_string(),
        })?;
        if let Some(path) = &self.features {
            data.features = Some(
                vlngpt_common::features::FeatureStore::load_with_dim(path, self.feature_dim)
                    .with_context(|| format!("loading features {}", path.display()))?,
            );
        } else if let Some(dim) = self.feature_dim {
            if let Some(f) = data.features.as_mut() {
                f.truncate_columns(dim).map_err(anyhow::Error::msg)?;
            }
        }
        Ok(data)
    }
}

/// Parses `--keep-checkpoints K`: a whole number of at least 1 (the newest checkpoint is
/// what a resume starts from).
pub fn parse_keep_checkpoints(value: &str) -> Result<usize, String> {
    match value.trim().parse::<usize>() {
        Ok(0) => Err("must be at least 1: the newest checkpoint is what a resume starts from".into()),
        Ok(k) => Ok(k),
        Err(_) => Err(format!("expected a whole number of checkpoints (at least 1), not '{value}'")),
    }
}

/// Writes a metrics JSON file: split, summary and per-episode metrics.
pub fn write_metrics(
    path: &Path,
    split: &str,
    data: &str,
    summary: &Summary,
    episodes: &[EpisodeMetrics],
) -> anyhow::Result<()> {
    let file = vlngpt_common::metrics::MetricsFile {
        split: split.to_string(),
        data: data.to_string(),
        summary: summary.clone(),
        episodes: episodes.to_vec(),
    };
    Ok(file.write(path)?)
}

/// Writes pretty JSON, creating parent directories.
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> anyhow::Result<()> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    let bytes = serde_json::to_vec_pretty(value)?;
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// Embeds the instructions of every split but `test` (cached on disk).
pub fn embed_data(
    data: &NavData,
    encoder: &dyn vlngpt_policy::text::TextEncoder,
    cache_dir: &Path,
) -> anyhow::Result<std::collections::HashMap<String, Vec<f32>>> {
    let episodes = data.instruction_episodes(|s| s != "test")?;
    let refs: Vec<&vlngpt_common::r2r::Episode> = episodes.iter().collect();
    tracing::info!(count = refs.len(), encoder = %encoder.identity(), "embedding instructions");
    vlngpt_policy::text::cache::embed_episodes(encoder, &refs, Some(cache_dir)).context("embedding instructions")
}

/// A multi-threaded runtime and a cancellation token that Ctrl-C (or SIGTERM) fires.
pub fn runtime_with_shutdown() -> anyhow::Result<(tokio::runtime::Runtime, tokio_util::sync::CancellationToken)> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("starting the async runtime")?;
    let cancel = {
        let _guard = rt.enter();
        vlngpt_proto::transport::cancel_on_shutdown_signal()
    };
    Ok((rt, cancel))
}

/// Binds a listener, naming the address on failure.
pub async fn bind(addr: &str) -> anyhow::Result<tokio::net::TcpListener> {
    let mapped = vlngpt_proto::transport::mapped_address(addr);
    tokio::net::TcpListener::bind(&mapped).await.with_context(|| {
        if mapped == addr {
            format!("binding {addr}")
        } else {
            format!("binding {addr} (mapped to {mapped})")
        }
    })
}
