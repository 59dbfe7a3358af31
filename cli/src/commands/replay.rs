//! `vlngpt replay`: serve one replay shard, or look inside one ([`super::replay_inspect`]).

use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
pub use vlngpt_replay::cli::ServeArgs;

use super::replay_inspect;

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
    vlngpt_replay::cli::serve(args).context("replay shard")?;
    Ok(ExitCode::SUCCESS)
}
