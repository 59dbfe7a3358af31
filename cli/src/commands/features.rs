//! `vlngpt features build`: writes a feature file (safetensors, `[36, D]` per viewpoint) for
//! the R2R viewpoints from the REVERIE object boxes, the BLIP-2 captions, or navigability
//! geometry alone.

use std::collections::HashSet;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand};
use vlngpt_common::scene::World;
use vlngpt_policy::semantic_features::{build_features, BoxWeight, FeatureSource, ObjectWeights};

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
    /// What each object box weighs in its view's sum (objects sources): `area` (its area
    /// over the image's) or `presence` (1 for every object seen).
    #[arg(long, default_value_t = ObjectWeights::default().boxes)]
    pub box_weight: BoxWeight,
    /// Weight of what the neighbours hold (objects-ahead, objects-visible).
    #[arg(long, default_value_t = ObjectWeights::default().ahead)]
    pub ahead_weight: f32,
    /// How many steps along the navigation graph objects-ahead looks (1: the navigable
    /// neighbours; 2: also their neighbours, through the neighbours' own objects-ahead rows).
    #[arg(long, default_value_t = ObjectWeights::default().hops)]
    pub ahead_hops: u32,
    /// Weight of the kinds of room read from each viewpoint's objects (objects-ahead; 0
    /// adds none): the mean of a viewpoint's object names is matched against Matterport3D's
    /// room categories, and the mix of their text vectors is added to every view of the
    /// viewpoint and to the view of each neighbour that leads to it.
    #[arg(long, default_value_t = ObjectWeights::default().rooms, allow_negative_numbers = true)]
    pub room_weight: f32,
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
    if !(args.ahead_weight.is_finite() && args.ahead_weight >= 0.0) {
        anyhow::bail!("--ahead-weight must be a finite number >= 0, got {}", args.ahead_weight);
    }
    if args.ahead_hops == 0 {
        anyhow::bail!("--ahead-hops must be at least 1, not 0");
    }
    if args.ahead_hops != ObjectWeights::default().hops && args.source != FeatureSource::ObjectsAhead {
        anyhow::bail!("--ahead-hops applies to objects-ahead only, not to {}", args.source);
    }
    if !(args.room_weight.is_finite() && args.room_weight >= 0.0) {
        anyhow::bail!("--room-weight must be a finite number >= 0, got {}", args.room_weight);
    }
    if args.room_weight != ObjectWeights::default().rooms && args.source != FeatureSource::ObjectsAhead {
        anyhow::bail!("--room-weight applies to objects-ahead only, not to {}", args.source);
    }
    let weights = ObjectWeights {
        boxes: args.box_weight,
        ahead: args.ahead_weight,
        hops: args.ahead_hops,
        rooms: args.room_weight,
    };
    let adds_neighbours = matches!(args.source, FeatureSource::ObjectsAhead | FeatureSource::ObjectsVisible);
    if weights.boxes != ObjectWeights::default().boxes && !(adds_neighbours || args.source == FeatureSource::Objects) {
        anyhow::bail!("--box-weight applies to the objects sources only, not to {}", args.source);
    }
    if weights.ahead != ObjectWeights::default().ahead && !adds_neighbours {
        anyhow::bail!("--ahead-weight applies to objects-ahead and objects-visible only, not to {}", args.source);
    }
    let store = build_features(&args.data_dir, &world, args.source, weights, encoder.as_deref(), scans.as_ref(), true)?;
    store.save_safetensors(&args.out)?;
    println!("wrote {} viewpoints x [36, {}] to {}", store.len(), store.dim(), args.out.display());
    Ok(ExitCode::SUCCESS)
}
