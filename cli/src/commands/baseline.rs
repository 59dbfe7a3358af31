//! `vlngpt baseline`: runs the stop, random or shortest agent on a split and writes the
//! official-format predictions and the metrics.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, ValueEnum};
use vlngpt_common::agents::{run_baseline, Baseline};
use vlngpt_common::metrics::{format_table, Summary};
use vlngpt_common::predictions::write_predictions;
use vlngpt_common::reward::RewardKind;
use vlngpt_common::sim::{SimConfig, DEFAULT_MAX_STEPS};

use super::{write_metrics, DataArgs};

/// Agent choice.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum AgentChoice {
    /// STOP at the start.
    Stop,
    /// Five random moves, then STOP.
    Random,
    /// The shortest path (expert).
    Shortest,
}

/// Reward choice.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum RewardChoice {
    /// EnvDrop's progress reward.
    Envdrop,
    /// HAMT's reward with nDTW shaping.
    Hamt,
}

impl From<RewardChoice> for RewardKind {
    fn from(r: RewardChoice) -> Self {
        match r {
            RewardChoice::Envdrop => RewardKind::EnvDrop,
            RewardChoice::Hamt => RewardKind::Hamt,
        }
    }
}

/// Arguments of `vlngpt baseline`.
#[derive(Debug, Args)]
pub struct BaselineArgs {
    /// Where the episodes come from.
    #[command(flatten)]
    pub data: DataArgs,
    /// The agent.
    #[arg(long, value_enum)]
    pub agent: AgentChoice,
    /// Split to run.
    #[arg(long, default_value = "val_unseen")]
    pub split: String,
    /// Output directory for `<split>_<agent>_preds.json` and `.metrics.json`.
    #[arg(long, default_value = "runs/baseline")]
    pub out: PathBuf,
    /// Seed of the random agent.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Maximum actions per episode.
    #[arg(long, default_value_t = DEFAULT_MAX_STEPS)]
    pub max_steps: usize,
    /// Reward function (reported as the mean return).
    #[arg(long, value_enum, default_value = "envdrop")]
    pub reward: RewardChoice,
    /// Episodes stepped together.
    #[arg(long, default_value_t = 64)]
    pub batch_size: usize,
}

/// Maps the CLI choice to the agent.
pub fn agent_of(choice: AgentChoice) -> Baseline {
    match choice {
        AgentChoice::Stop => Baseline::Stop,
        AgentChoice::Random => Baseline::Random,
        AgentChoice::Shortest => Baseline::Shortest,
    }
}

/// Runs the command.
pub fn run(args: &BaselineArgs) -> anyhow::Result<ExitCode> {
    let data = args.data.load()?;
    let episodes = data.episodes(&args.split)?;
    let agent = agent_of(args.agent);
    let sim = SimConfig { max_steps: args.max_steps, reward: args.reward.into() };
    let rollouts = run_baseline(&episodes, agent, sim, args.batch_size, args.seed, true)?;
    let name = format!("{agent:?}").to_lowercase();
    let preds_path = args.out.join(format!("{}_{name}_preds.json", args.split));
    write_predictions(&preds_path, &rollouts.predictions)?;
    println!("predictions written to {}", preds_path.display());
    if rollouts.metrics.is_empty() {
        println!("split {} has no ground truth; no metrics", args.split);
        return Ok(ExitCode::SUCCESS);
    }
    let summary = Summary::from_episodes(&rollouts.metrics);
    let mean_return =
        rollouts.returns.iter().map(|&r| f64::from(r)).sum::<f64>() / rollouts.returns.len().max(1) as f64;
    print!("{}", format_table(&[(format!("{name} / {}", args.split), summary.clone())]));
    println!("mean return ({:?} reward): {mean_return:.3}", sim.reward);
    let metrics_path = args.out.join(format!("{}_{name}_preds.metrics.json", args.split));
    write_metrics(
        &metrics_path,
        &args.split,
        &vlngpt_learner::pretrain::split_identity(&data, &args.split),
        &summary,
        &rollouts.metrics,
    )?;
    println!("metrics written to {}", metrics_path.display());
    Ok(ExitCode::SUCCESS)
}
