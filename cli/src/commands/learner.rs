//! `vlngpt learner`: online fine-tuning from replay, weight broadcast, checkpoints.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use vlngpt_common::metrics::format_table;
use vlngpt_common::returns::Relabel;
use vlngpt_learner::online::OnlineConfig;
use vlngpt_learner::server::{LearnerConfig, LearnerInputs};
use vlngpt_proto::pb;

use super::encoder::{DeviceChoice, EncoderArgs};
use super::security::SecurityArgs;
use super::{bind, embed_data, runtime_with_shutdown, DataArgs};

/// How the learner samples replay (recorded by name in a local run's `config.json`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SamplerChoice {
    /// Every trajectory equally likely.
    Uniform,
    /// Proportional to length (ODT).
    #[default]
    Length,
    /// Proportional to exp(return / temperature) (the shard's `priority_temperature`).
    Return,
}

impl SamplerChoice {
    /// The wire value.
    pub fn wire(self) -> pb::Sampler {
        match self {
            Self::Uniform => pb::Sampler::Uniform,
            Self::Length => pb::Sampler::LengthWeighted,
            Self::Return => pb::Sampler::PrioritizedReturn,
        }
    }
}

/// Online fine-tuning settings shared by `learner` and `local`.
#[derive(Debug, Clone, Args)]
pub struct OnlineArgs {
    /// Fine-tuning steps.
    #[arg(long = "online-iterations", default_value_t = OnlineConfig::default().iterations)]
    pub iterations: u64,
    /// Trajectories per step.
    #[arg(long = "online-batch-size", default_value_t = OnlineConfig::default().batch_size)]
    pub batch_size: usize,
    /// Peak learning rate.
    #[arg(long = "online-lr", default_value_t = OnlineConfig::default().lr)]
    pub lr: f64,
    /// Publish weights every N steps.
    #[arg(long, default_value_t = OnlineConfig::default().publish_every)]
    pub publish_every: u64,
    /// Largest policy lag trained on (versions).
    #[arg(long, default_value_t = 2)]
    pub max_policy_lag: u64,
    /// Target entropy as a fraction of ln(number of choices).
    #[arg(long, default_value_t = OnlineConfig::default().target_entropy_fraction)]
    pub target_entropy_fraction: f64,
    /// Exploration target return as a multiple of the evaluation target (ODT: 2; outcome
    /// returns are at most 1, so 1 by default).
    #[arg(long, default_value_t = OnlineConfig::default().exploration_multiplier)]
    pub exploration_multiplier: f32,
    /// How to sample replay.
    #[arg(long, value_enum, default_value_t)]
    pub sampler: SamplerChoice,
    /// Initial entropy temperature λ.
    #[arg(long, default_value_t = OnlineConfig::default().init_temperature)]
    pub init_temperature: f64,
    /// Adam learning rate of log λ.
    #[arg(long, default_value_t = OnlineConfig::default().temperature_lr)]
    pub temperature_lr: f64,
    /// Expert trajectories seeded into replay.
    #[arg(long, default_value_t = OnlineConfig::default().seed_trajectories)]
    pub seed_trajectories: usize,
    /// Publish f16 weights.
    #[arg(long)]
    pub half_weights: bool,
    /// Checkpoint every N steps.
    #[arg(long = "online-checkpoint-every", default_value_t = OnlineConfig::default().checkpoint_every)]
    pub checkpoint_every: u64,
    /// Checkpoints kept in the run directory: the newest K, with the best one by periodic
    /// validation SR (`checkpoints/best`) and the one `checkpoints/latest` names (at least
    /// 1; `vlngpt local` keeps as many of its pre-training's).
    #[arg(long, value_name = "K", default_value_t = OnlineConfig::default().keep_checkpoints, value_parser = super::parse_keep_checkpoints)]
    pub keep_checkpoints: usize,
    /// Evaluate every N steps on the first `--periodic-eval-episodes` of each validation
    /// split, and once before the first step (0: only the final evaluation).
    #[arg(long = "online-eval-every", default_value_t = OnlineConfig::default().eval_every)]
    pub eval_every: u64,
    /// Episodes per split of the final evaluation (all when omitted).
    #[arg(long)]
    pub eval_episodes: Option<usize>,
    /// Weight of the ODT objective (0: off, e.g. for teacher-relabelled imitation alone).
    #[arg(long, default_value_t = OnlineConfig::default().odt_weight)]
    pub odt_weight: f64,
    /// Weight of the teacher-relabelled imitation term on the actors' states (beyond the
    /// paper; 0: off).
    #[arg(long, default_value_t = OnlineConfig::default().teacher_weight)]
    pub teacher_weight: f64,
    /// Episodes per split of the periodic evaluations.
    #[arg(long, default_value_t = OnlineConfig::default().periodic_eval_episodes)]
    pub periodic_eval_episodes: usize,
    /// Share of each batch drawn from the train split's expert demonstrations (held by the
    /// learner); the rest is sampled from replay. In [0, 1).
    #[arg(long, default_value_t = OnlineConfig::default().demo_share)]
    pub demo_share: f64,
    /// What the actors' trajectories are relabelled with before training: `spl` (their
    /// SPL, 0 for a failure), `success` (1 for any success, however long its path) or
    /// `spl-to-go` (at every step the SPL of the rest of the episode from there).
    #[arg(long, default_value_t = OnlineConfig::default().relabel)]
    pub relabel: Relabel,
}

impl OnlineArgs {
    /// The configuration.
    pub fn config(&self) -> OnlineConfig {
        OnlineConfig {
            iterations: self.iterations,
            batch_size: self.batch_size,
            lr: self.lr,
            warmup: OnlineConfig::warmup_for(self.iterations),
            publish_every: self.publish_every,
            max_policy_lag: Some(self.max_policy_lag),
            target_entropy_fraction: self.target_entropy_fraction,
            init_temperature: self.init_temperature,
            exploration_multiplier: self.exploration_multiplier,
            temperature_lr: self.temperature_lr,
            seed_trajectories: self.seed_trajectories,
            half_weights: self.half_weights,
            checkpoint_every: self.checkpoint_every,
            keep_checkpoints: self.keep_checkpoints,
            eval_every: self.eval_every,
            periodic_eval_episodes: self.periodic_eval_episodes,
            odt_weight: self.odt_weight,
            teacher_weight: self.teacher_weight,
            demo_share: self.demo_share,
            eval_episodes: self.eval_episodes,
            relabel: self.relabel,
            ..OnlineConfig::default()
        }
    }
}

/// Arguments of `vlngpt learner`.
#[derive(Debug, Args)]
pub struct LearnerArgs {
    /// Where the episodes come from.
    #[command(flatten)]
    pub data: DataArgs,
    /// Instruction encoder (must match the checkpoint's).
    #[command(flatten)]
    pub encoder: EncoderArgs,
    /// Fine-tuning settings.
    #[command(flatten)]
    pub online: OnlineArgs,
    /// gRPC listen address (weight stream).
    #[arg(long, default_value = "127.0.0.1:50061")]
    pub listen: String,
    /// `/metrics` and `/healthz` listen address.
    #[arg(long)]
    pub metrics_listen: Option<String>,
    /// Replay shard endpoints, comma separated (`http://host:port`).
    #[arg(long, value_delimiter = ',', required = true)]
    pub replay: Vec<String>,
    /// Pre-training checkpoint to start from (a run directory takes its latest).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Run directory; an existing one is resumed.
    #[arg(long, default_value = "runs/learner")]
    pub run_dir: PathBuf,
    /// Where instruction embeddings are cached.
    #[arg(long, default_value = "runs/cache")]
    pub cache_dir: PathBuf,
    /// Device.
    #[arg(long, value_enum, default_value = "auto")]
    pub device: DeviceChoice,
    /// After the last step, keep serving the final weights until stopped (for clusters).
    #[arg(long)]
    pub linger: bool,
    /// TLS and token.
    #[command(flatten)]
    pub security: SecurityArgs,
}

/// Runs the learner.
pub fn run(args: &LearnerArgs) -> anyhow::Result<ExitCode> {
    let device = args.device.device()?;
    let data = args.data.load()?;
    let encoder = args.encoder.build()?;
    let texts = embed_data(&data, encoder.as_ref(), &args.cache_dir)?;
    let init = args.init.as_ref().map(|p| vlngpt_learner::pretrain::latest_checkpoint(p).unwrap_or_else(|| p.clone()));
    let config = LearnerConfig {
        online: args.online.config(),
        replay: args.replay.clone(),
        run_dir: args.run_dir.clone(),
        init,
        sampler: args.online.sampler.wire(),
        sample_wait: Duration::from_secs(1),
        rpc_timeout: Duration::from_secs(10),
        progress: true,
        device,
        security: args.security.settings().map_err(anyhow::Error::msg)?,
        linger: args.linger,
    };
    let inputs = LearnerInputs { data, texts, encoder_identity: encoder.identity() };
    let (rt, cancel) = runtime_with_shutdown()?;
    let outcome = rt.block_on(async {
        let listener = bind(&args.listen).await?;
        let metrics = match &args.metrics_listen {
            Some(a) => Some(bind(a).await?),
            None => None,
        };
        println!("learner listening on {}", listener.local_addr()?);
        vlngpt_learner::server::run(config, inputs, listener, metrics, cancel).await.context("learner")
    })?;
    println!(
        "learner {} at step {} (version {}), mean policy lag {:.2}; checkpoint {}",
        if outcome.interrupted { "stopped" } else { "finished" },
        outcome.steps,
        outcome.version,
        outcome.mean_policy_lag,
        outcome.checkpoint.display()
    );
    if !outcome.summaries.is_empty() {
        print!("{}", format_table(&outcome.summaries));
    }
    Ok(ExitCode::SUCCESS)
}
