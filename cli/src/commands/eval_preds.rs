//! `vlngpt eval-preds`: scores any official-format prediction file for a data source and
//! split, like the official R2R evaluation script; prints a table and writes JSON.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, ValueEnum};
use vlngpt_common::metrics::{format_table, SplLength, Summary};
use vlngpt_common::predictions::{read_predictions, score_predictions};

use super::{write_metrics, DataArgs};

/// Which SPL variant to report.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum SplChoice {
    /// Official: shortest start-goal distance.
    Shortest,
    /// HAMT: reference path length, max(TL, L, 0.01).
    Reference,
}

/// Arguments of `vlngpt eval-preds`.
#[derive(Debug, Args)]
pub struct EvalPredsArgs {
    /// Where the episodes come from.
    #[command(flatten)]
    pub data: DataArgs,
    /// Split to score against.
    #[arg(long)]
    pub split: String,
    /// Prediction file (official JSON format).
    #[arg(long)]
    pub preds: PathBuf,
    /// Where to write the metrics JSON (default: next to the predictions, `.metrics.json`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// SPL variant.
    #[arg(long, value_enum, default_value = "shortest")]
    pub spl: SplChoice,
}

/// Runs the command.
pub fn run(args: &EvalPredsArgs) -> anyhow::Result<ExitCode> {
    let data = args.data.load()?;
    let episodes = data.episodes(&args.split)?;
    let predictions = read_predictions(&args.preds)?;
    let spl = match args.spl {
        SplChoice::Shortest => SplLength::Shortest,
        SplChoice::Reference => SplLength::Reference,
    };
    let (metrics, report) = score_predictions(&episodes, &predictions, spl, &args.preds)
        .with_context(|| format!("scoring {} against split {}", args.preds.display(), args.split))?;
    if report.ignored_unknown > 0 || report.ignored_duplicates > 0 {
        tracing::warn!(
            unknown = report.ignored_unknown,
            duplicates = report.ignored_duplicates,
            "ignored predictions outside the split or repeated"
        );
    }
    let summary = Summary::from_episodes(&metrics);
    print!("{}", format_table(&[(args.split.clone(), summary.clone())]));
    let out = args.out.clone().unwrap_or_else(|| args.preds.with_extension("metrics.json"));
    write_metrics(
        &out,
        &args.split,
        &vlngpt_learner::pretrain::split_identity(&data, &args.split),
        &summary,
        &metrics,
    )?;
    println!("metrics written to {}", out.display());
    Ok(ExitCode::SUCCESS)
}
