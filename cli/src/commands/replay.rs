//! `vlngpt replay`: serve one replay shard, or look inside one ([`super::replay_inspect`]).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand};
use vlngpt_replay::config::ShardConfig;
use vlngpt_replay::rate_limiter::RateLimiterConfig;
use vlngpt_replay::wal::SyncPolicy;

use super::replay_inspect;
use super::security::SecurityArgs;
use super::{bind, runtime_with_shutdown};

/// Replay subcommands.
#[derive(Debug, Subcommand)]
pub enum ReplayCommand {
    /// Serve a replay shard (gRPC, health, /metrics).
    Serve(ServeArgs),
    /// Counts, bytes, compression ratio, counters and policy versions of a shard.
    Info(replay_inspect::InfoArgs),
    /// List stored trajectories (filters: version range, outcome, return range, instr_id).
    Ls(replay_inspect::LsArgs),
    /// One trajectory step by step: candidates, actions, rewards, returns-to-go, log-probs.
    Show(replay_inspect::ShowArgs),
    /// Histograms of return, length, policy lag and success, as text and PNG/SVG.
    Stats(replay_inspect::StatsArgs),
    /// Export trajectories as JSON lines.
    Dump(replay_inspect::DumpArgs),
    /// Check every segment's integrity without modifying anything; exit 1 on damage.
    Verify(replay_inspect::VerifyArgs),
}

/// Arguments of `vlngpt replay serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// gRPC listen address.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: String,
    /// `/metrics` and `/healthz` listen address.
    #[arg(long)]
    pub metrics_listen: Option<String>,
    /// Shard name (in info and metrics).
    #[arg(long, default_value = "replay-0")]
    pub name: String,
    /// Segment directory (durable); omit for an in-memory shard.
    #[arg(long)]
    pub dir: Option<PathBuf>,
    /// Most trajectories held (FIFO eviction).
    #[arg(long, default_value_t = 100_000)]
    pub capacity: u64,
    /// Most compressed bytes held.
    #[arg(long, default_value_t = 1 << 30)]
    pub capacity_bytes: u64,
    /// Segment size in bytes.
    #[arg(long, default_value_t = 64 << 20)]
    pub segment_bytes: u64,
    /// When to fsync: always, never, or an interval such as 100ms.
    #[arg(long, default_value = "always")]
    pub sync: SyncPolicy,
    /// Trajectories needed before sampling.
    #[arg(long, default_value_t = 1)]
    pub min_size: u64,
    /// Target samples per insert (free when omitted).
    #[arg(long)]
    pub samples_per_insert: Option<f64>,
    /// Allowed deviation from the ratio, in samples.
    #[arg(long, default_value_t = 64.0)]
    pub error_buffer: f64,
    /// Most inserts per second accepted from one actor (its stream is slowed down beyond).
    #[arg(long, default_value_t = 2000.0)]
    pub max_inserts_per_actor: f64,
    /// Most insert streams open at once (further ones are refused).
    #[arg(long, default_value_t = ShardConfig::default().max_insert_streams)]
    pub max_insert_streams: usize,
    /// Insert streams that send nothing for this long are closed, freeing their slot.
    #[arg(long, default_value_t = ShardConfig::default().insert_idle_timeout_ms)]
    pub insert_idle_timeout_ms: u64,
    /// Most actors whose idempotency watermarks are kept (the least recently heard from are
    /// forgotten beyond it).
    #[arg(long, default_value_t = ShardConfig::default().max_watermarks)]
    pub max_watermarks: usize,
    /// TLS and token.
    #[command(flatten)]
    pub security: SecurityArgs,
}

/// Runs a replay subcommand.
pub fn run(command: ReplayCommand) -> anyhow::Result<ExitCode> {
    match command {
        ReplayCommand::Serve(args) => serve(&args),
        ReplayCommand::Info(args) => replay_inspect::info(&args),
        ReplayCommand::Ls(args) => replay_inspect::ls(&args),
        ReplayCommand::Show(args) => replay_inspect::show(&args),
        ReplayCommand::Stats(args) => replay_inspect::stats(&args),
        ReplayCommand::Dump(args) => replay_inspect::dump(&args),
        ReplayCommand::Verify(args) => replay_inspect::verify(&args),
    }
}

fn serve(args: &ServeArgs) -> anyhow::Result<ExitCode> {
    let config = ShardConfig {
        name: args.name.clone(),
        dir: args.dir.clone(),
        capacity: args.capacity,
        capacity_bytes: args.capacity_bytes,
        segment_bytes: args.segment_bytes,
        sync: args.sync,
        rate: RateLimiterConfig {
            min_size: args.min_size,
            samples_per_insert: args.samples_per_insert,
            error_buffer: args.error_buffer,
        },
        max_inserts_per_actor: Some(args.max_inserts_per_actor),
        max_insert_streams: args.max_insert_streams,
        insert_idle_timeout_ms: args.insert_idle_timeout_ms,
        max_watermarks: args.max_watermarks,
        ..ShardConfig::default()
    };
    let security = args.security.settings()?;
    config.validate().map_err(anyhow::Error::msg).context("replay settings")?;
    let (rt, cancel) = runtime_with_shutdown()?;
    rt.block_on(async {
        let listener = bind(&args.listen).await?;
        let metrics = match &args.metrics_listen {
            Some(a) => Some(bind(a).await?),
            None => None,
        };
        println!("replay shard {} listening on {}", args.name, listener.local_addr()?);
        vlngpt_replay::server::run(config, security, listener, metrics, cancel).await.context("replay shard")
    })?;
    Ok(ExitCode::SUCCESS)
}
