//! `vlngpt features build`: writes a feature file (safetensors, `[36, D]` per viewpoint) for
//! the R2R viewpoints from the REVERIE object boxes, the BLIP-2 captions, or navigability
//! geometry alone.

use std::collections::HashSet;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand};
use vlngpt_common::scene::World;
use vlngpt_policy::semantic_features::{build_features, FeatureSource};

use super::encoder::EncoderArgs;

/// Feature subcommands.
#[derive(Debug, Subcommand)]
pub enum FeaturesCommand {
    /// Build a feature file from annotations.
    Build(BuildArgs),
}

/// Arguments of `vlngpt features build`.
#[derive(Debug, Args)]
pub struct BuildArgs {
    /// R2R data directory (with `connectivity/` and `semantics/`).
    #[arg(long, env = "VLNGPT_DATA_DIR")]
    pub data_dir: PathBuf,
    /// objects, objects-ahead (objects plus what each navigable neighbour holds, in the
    /// view that sees it), objects-visible (the same from every viewpoint in line of sight
    /// within 10 m), captions or geometry.
    #[arg(long)]
    pub source: FeatureSource,
    /// Output file (`.safetensors`).
    #[arg(long)]
    pub out: PathBuf,
    /// Only these scans (comma separated).
    #[arg(long, value_delimiter = ',')]
    pub scans: Vec<String>,
    /// Text encoder for object names and captions.
    #[command(flatten)]
    pub encoder: EncoderArgs,
}

/// Runs a features subcommand.
pub fn run(command: FeaturesCommand) -> anyhow::Result<ExitCode> {
    let FeaturesCommand::Build(args) = command;
    let world = World::load(&args.data_dir).with_context(|| format!("loading {}", args.data_dir.display()))?;
    let encoder = match args.source {
        FeatureSource::Geometry => None,
        _ => Some(args.encoder.build()?),
    };
    let scans: Option<HashSet<String>> = (!args.scans.is_empty()).then(|| args.scans.iter().cloned().collect());
    let store = build_features(&args.data_dir, &world, args.source, encoder.as_deref(), scans.as_ref(), true)?;
    store.save_safetensors(&args.out)?;
    println!("wrote {} viewpoints x [36, {}] to {}", store.len(), store.dim(), args.out.display());
    Ok(ExitCode::SUCCESS)
}
