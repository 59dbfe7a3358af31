//! `vlngpt data ...`: `check` validates a data directory and reports its contents;
//! `gen-embedded` writes the embedded environment in R2R's file layout.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand};
use vlngpt_common::check::{check_data_dir_with, DataReport};
use vlngpt_common::embedded::{goal_diversity, EmbeddedConfig, EmbeddedEnv, GoalDiversity};

use super::write_json;

/// Data subcommands.
#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Validate a data directory: scans, viewpoints, edges, episodes per split, features,
    /// and anything missing or inconsistent (exit status 1 if there are problems).
    Check(CheckArgs),
    /// Write the embedded environment in R2R's layout (connectivity, tasks, features).
    GenEmbedded(GenArgs),
}

/// Arguments of `vlngpt data check`.
#[derive(Debug, Args)]
pub struct CheckArgs {
    /// The data directory.
    #[arg(long, env = "VLNGPT_DATA_DIR")]
    pub data_dir: PathBuf,
    /// Also write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Check this feature file (HAMT HDF5 or ours) against the data instead of the
    /// directory's own: its width, size in memory, and every viewpoint it lacks.
    #[arg(long)]
    pub features: Option<PathBuf>,
    /// Keep the first D columns of the feature file (as training would with --feature-dim).
    #[arg(long)]
    pub feature_dim: Option<usize>,
}

/// Arguments of `vlngpt data gen-embedded`.
#[derive(Debug, Args)]
pub struct GenArgs {
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Master seed.
    #[arg(long, default_value_t = EmbeddedConfig::default().seed)]
    pub seed: u64,
    /// Houses for train and val_seen.
    #[arg(long, default_value_t = EmbeddedConfig::default().train_houses)]
    pub train_houses: usize,
    /// Houses for val_unseen only.
    #[arg(long, default_value_t = EmbeddedConfig::default().unseen_houses)]
    pub unseen_houses: usize,
    /// Width of the view features.
    #[arg(long, default_value_t = EmbeddedConfig::default().feature_dim)]
    pub feature_dim: usize,
}

/// Runs a data subcommand.
pub fn run(command: DataCommand) -> anyhow::Result<ExitCode> {
    match command {
        DataCommand::Check(args) => check(&args),
        DataCommand::GenEmbedded(args) => generate(&args),
    }
}

fn check(args: &CheckArgs) -> anyhow::Result<ExitCode> {
    let supplied = args.features.as_ref().map(|path| {
        let loaded =
            vlngpt_common::features::FeatureStore::load_with_dim(path, args.feature_dim).map_err(|e| e.to_string());
        (path.clone(), loaded)
    });
    let report = check_data_dir_with(&args.data_dir, supplied);
    print_report(&report);
    if let Some(path) = &args.json {
        write_json(path, &report)?;
    }
    Ok(if report.ok() { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}

/// Prints a data report for people.
pub fn print_report(report: &DataReport) {
    println!("data directory: {}", report.root.display());
    println!("scans: {}  viewpoints: {}  edges: {}", report.scans, report.viewpoints, report.edges);
    for s in &report.splits {
        println!(
            "  {:<12} paths {:>6}  episodes {:>6}  scans {:>3}  with goal {:>6}",
            s.name, s.paths, s.episodes, s.scans, s.paths_with_goal
        );
    }
    match &report.features {
        Some((path, dim, n)) => println!("features: {} ({n} viewpoints x [36, {dim}])", path.display()),
        None => println!("features: none"),
    }
    for note in &report.notes {
        println!("note: {note}");
    }
    for problem in &report.problems {
        println!("PROBLEM: {problem}");
    }
    println!("{}", if report.ok() { "check passed" } else { "check FAILED" });
}

fn generate(args: &GenArgs) -> anyhow::Result<ExitCode> {
    let config = EmbeddedConfig {
        seed: args.seed,
        train_houses: args.train_houses,
        unseen_houses: args.unseen_houses,
        feature_dim: args.feature_dim,
        ..EmbeddedConfig::default()
    };
    let env = EmbeddedEnv::generate(&config).context("generating the embedded environment")?;
    env.write(&args.out).with_context(|| format!("writing {}", args.out.display()))?;
    let viewpoints: usize = env.houses.iter().map(|h| h.viewpoints.len()).sum();
    println!("wrote {} houses ({viewpoints} viewpoints) to {}", env.houses.len(), args.out.display());
    for (split, paths) in &env.splits {
        let episodes: usize = paths.iter().map(|p| p.instructions.len()).sum();
        println!("  {split:<12} {} paths, {episodes} episodes", paths.len());
    }
    let stats = diversity(&env)?;
    print_diversity(&stats);
    write_json(&args.out.join("goal_diversity.json"), &stats)?;
    Ok(ExitCode::SUCCESS)
}

/// Goal statistics of train, with the start-only guess scored on val_seen.
pub fn diversity(env: &EmbeddedEnv) -> anyhow::Result<GoalDiversity> {
    let world = env.world()?;
    let empty = Vec::new();
    let train = env.splits.get("train").unwrap_or(&empty);
    let val_seen = env.splits.get("val_seen").unwrap_or(&empty);
    Ok(goal_diversity(&world, train, val_seen)?)
}

/// Prints goal statistics.
pub fn print_diversity(stats: &GoalDiversity) {
    println!(
        "goal diversity (train): {} starts, {:.2} distinct goals per start, {:.1}% of starts with several goals",
        stats.starts, stats.mean_goals_per_start, stats.starts_with_several_goals
    );
    println!(
        "start-only guess (most frequent train goal of the start) on val_seen: SR {:.1}% over {} paths",
        stats.start_only_guess_sr, stats.guess_paths
    );
}
