//! `vlngpt actor`: explores with the learner's newest weights and streams trajectories to
//! replay.

use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use vlngpt_actor::runner::{ActorConfig, ActorInputs};

use super::encoder::EncoderArgs;
use super::security::SecurityArgs;
use super::{bind, embed_data, runtime_with_shutdown, DataArgs};

/// Arguments of `vlngpt actor`.
#[derive(Debug, Args)]
pub struct ActorArgs {
    /// Where the episodes come from.
    #[command(flatten)]
    pub data: DataArgs,
    /// Instruction encoder (the learner's).
    #[command(flatten)]
    pub encoder: EncoderArgs,
    /// Actor name (defaults to the host name, so each pod has its own).
    #[arg(long, env = "HOSTNAME", default_value = "actor")]
    pub name: String,
    /// Learner endpoint.
    #[arg(long, default_value = "http://127.0.0.1:50061")]
    pub learner: String,
    /// Replay shard endpoints, comma separated.
    #[arg(long, value_delimiter = ',', required = true)]
    pub replay: Vec<String>,
    /// Environment slots stepped together.
    #[arg(long, default_value_t = 16)]
    pub slots: usize,
    /// Trajectories buffered per shard before the actor waits.
    #[arg(long, default_value_t = 256)]
    pub queue: usize,
    /// Split to explore.
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Stop after this many episodes.
    #[arg(long)]
    pub max_episodes: Option<u64>,
    /// libtorch threads of this actor.
    #[arg(long, default_value_t = 1)]
    pub threads: i32,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// `/metrics` and `/healthz` listen address.
    #[arg(long)]
    pub metrics_listen: Option<String>,
    /// Where instruction embeddings are cached.
    #[arg(long, default_value = "runs/cache")]
    pub cache_dir: std::path::PathBuf,
    /// Append `<actor id> <sequence> <shard>` here for every trajectory replay
    /// acknowledged as stored (an audit trail: all of it must be in replay).
    #[arg(long)]
    pub ack_log: Option<std::path::PathBuf>,
    /// TLS and token.
    #[command(flatten)]
    pub security: SecurityArgs,
}

/// Runs the actor.
pub fn run(args: &ActorArgs) -> anyhow::Result<ExitCode> {
    tch::set_num_threads(args.threads.max(1));
    let data = args.data.load()?;
    let encoder = args.encoder.build()?;
    let texts = embed_data(&data, encoder.as_ref(), &args.cache_dir)?;
    let features = data.features.clone().context("the data source has no view features (use --features)")?;
    let config = ActorConfig {
        name: args.name.clone(),
        learner: args.learner.clone(),
        replay: args.replay.clone(),
        slots: args.slots,
        queue: args.queue,
        rpc_timeout: Duration::from_secs(10),
        stats_every: Duration::from_secs(5),
        seed: args.seed,
        max_episodes: args.max_episodes,
        security: args.security.settings().map_err(anyhow::Error::msg)?,
        ack_log: args.ack_log.clone(),
    };
    let inputs = ActorInputs { episodes: data.episodes(&args.split)?, texts, features };
    let (rt, cancel) = runtime_with_shutdown()?;
    let outcome = rt.block_on(async {
        let metrics = match &args.metrics_listen {
            Some(a) => Some(bind(a).await?),
            None => None,
        };
        vlngpt_actor::runner::run(config, inputs, metrics, cancel).await.context("actor")
    })?;
    println!(
        "actor {}: {} episodes, {} steps, {} successes, {} acknowledged by replay, versions {:?}",
        outcome.actor_id,
        outcome.episodes,
        outcome.env_steps,
        outcome.successes,
        outcome.acknowledged,
        outcome.versions_used
    );
    Ok(ExitCode::SUCCESS)
}
