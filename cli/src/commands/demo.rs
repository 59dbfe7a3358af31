//! `vlngpt demo`: generates the embedded environment, writes it in R2R's layout, checks
//! it, reports how guessable its goals are and how well its instructions identify them
//! (the instruction ceiling), and runs the baseline agents on val_seen and val_unseen with
//! a metrics table.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use vlngpt_common::agents::{run_baseline, Baseline};
use vlngpt_common::check::check_data_dir;
use vlngpt_common::dataset::NavData;
use vlngpt_common::embedded::{EmbeddedConfig, EmbeddedEnv};
use vlngpt_common::metrics::{format_table, Summary};
use vlngpt_common::predictions::write_predictions;
use vlngpt_common::sim::SimConfig;

use super::data::{diversity, print_diversity, print_report};
use super::{write_json, write_metrics};

/// Arguments of `vlngpt demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Run directory.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// Seed of the embedded environment and the random agent.
    #[arg(long, default_value_t = EmbeddedConfig::default().seed)]
    pub seed: u64,
}

/// Runs the command.
pub fn run(args: &DemoArgs) -> anyhow::Result<ExitCode> {
    let config = EmbeddedConfig { seed: args.seed, ..EmbeddedConfig::default() };
    let env = EmbeddedEnv::generate(&config)?;
    let data_dir = args.out.join("data");
    env.write(&data_dir)?;
    println!("embedded environment written to {}", data_dir.display());
    let report = check_data_dir(&data_dir);
    print_report(&report);
    if !report.ok() {
        anyhow::bail!("the generated environment failed its data check");
    }
    print_diversity(&diversity(&env)?);
    let mut ceilings = serde_json::Map::new();
    for split in ["val_seen", "val_unseen"] {
        let c = env.instruction_ceiling(split)?;
        println!(
            "instruction ceiling {split}: the goal is identified by {:.1}% of instructions; a privileged agent that \
             reads the structured description reaches SR {:.1} ({:.2} consistent goals per path)",
            c.identified, c.privileged_sr, c.mean_consistent_goals
        );
        ceilings.insert(split.to_string(), serde_json::to_value(&c)?);
    }
    write_json(&args.out.join("instruction_ceiling.json"), &ceilings)?;
    let data = NavData::from_embedded(&env)?;
    let mut rows = Vec::new();
    let mut all = serde_json::Map::new();
    for split in ["val_seen", "val_unseen"] {
        let episodes = data.episodes(split)?;
        for agent in [Baseline::Stop, Baseline::Random, Baseline::Shortest] {
            let rollouts = run_baseline(&episodes, agent, SimConfig::default(), 64, args.seed, true)?;
            let name = format!("{agent:?}").to_lowercase();
            write_predictions(&args.out.join(format!("{split}_{name}_preds.json")), &rollouts.predictions)?;
            let summary = Summary::from_episodes(&rollouts.metrics);
            write_metrics(
                &args.out.join(format!("{split}_{name}_preds.metrics.json")),
                split,
                &vlngpt_learner::pretrain::split_identity(&data, split),
                &summary,
                &rollouts.metrics,
            )?;
            all.insert(format!("{split}/{name}"), serde_json::to_value(&summary)?);
            rows.push((format!("{name} / {split}"), summary));
        }
    }
    println!();
    print!("{}", format_table(&rows));
    write_json(&args.out.join("summary.json"), &all)?;
    println!("run directory: {}", args.out.display());
    Ok(ExitCode::SUCCESS)
}
